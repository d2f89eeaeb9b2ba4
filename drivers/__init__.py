"""Device drivers: bytes from hardware in, typed messages out. No recording or publishing here."""

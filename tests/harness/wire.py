"""An operator's zenoh session that keeps every JSON sample under some keys, in arrival order.

The daemon end-to-end tests read what went out on the wire from here: `of(suffix)` gives the samples
whose key ends with `suffix` as (monotonic time, key, payload)."""

from __future__ import annotations

import json
import threading
import time


class Wire:
    def __init__(self, endpoint: str, keys: tuple[str, ...]):
        from slopemap.daemon.monitor import ClientSettings

        self.samples: list[tuple[float, str, dict]] = []
        self.lock = threading.Lock()
        self.session = ClientSettings((endpoint,)).open()
        self.subs = [self.session.declare_subscriber(k, self._on) for k in keys]

    def _on(self, sample) -> None:
        try:
            obj = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self.lock:
            self.samples.append((time.monotonic(), str(sample.key_expr), obj))

    def of(self, suffix: str) -> list[tuple[float, str, dict]]:
        with self.lock:
            return [s for s in self.samples if s[1].endswith(suffix)]

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()

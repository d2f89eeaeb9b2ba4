"""Exception types shared by the drivers."""


class SlopemapError(Exception):
    """Base of every error slopemap raises on purpose."""


class ProtocolError(SlopemapError):
    """Bytes that do not follow the protocol they claim to."""


class DeviceError(SlopemapError):
    """A device that cannot be opened or read."""

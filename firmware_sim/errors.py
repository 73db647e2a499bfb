"""The vimu error family. Each error also inherits the matching built-in, as python-can's do."""
from __future__ import annotations


class VimuError(Exception):
    """Base of every error vimu raises on purpose."""


class ConfigError(VimuError, ValueError):
    """A configuration value that is unknown, malformed or out of range."""


class StoreError(VimuError, OSError):
    """The non-volatile store could not be read or written."""


class StoreLockedError(StoreError):
    """Another process holds the non-volatile store."""


class ProtocolError(VimuError):
    """A 0x0E5 exchange failed."""


class NackError(ProtocolError):
    """The node answered a request with a NACK."""

    def __init__(self, command: str, code: int, reason: str) -> None:
        super().__init__(f"node refused {command}: NACK {code} ({reason})")
        self.command = command
        self.code = code
        self.reason = reason


class ResponseTimeoutError(ProtocolError, TimeoutError):
    """No response from the node within the timeout."""


class BusSelectionError(VimuError, OSError):
    """No CAN bus could be opened with the selected interface and channel."""


class TelemetryError(VimuError, ValueError):
    """A telemetry file that cannot be read."""

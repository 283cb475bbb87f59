"""The byte transport under the controller protocol: one small interface, its errors.

A transport moves bytes between the host and a controller and knows nothing of their meaning.
``device.usb.UsbTransport`` is the pyusb implementation; a serial line, a TCP bridge or a
recording could implement the same four methods, and nothing above ``device.controller`` (the
capture, the live sources, the trackers) sees which one is in use.

Errors: ``TransportTimeout`` (nothing arrived or could be sent in time: the link is up),
``TransportDisconnected`` (the device is gone: unplugged, reset, powered off); both derive from
``TransportError`` (an ``OSError``).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

__all__ = ["Transport", "TransportDisconnected", "TransportError", "TransportTimeout"]


class TransportError(OSError):
    """A transport failure."""


class TransportTimeout(TransportError):
    """No data within the timeout (the device may still be there)."""


class TransportDisconnected(TransportError):
    """The device went away; ``reopen`` may bring it back."""


@runtime_checkable
class Transport(Protocol):
    """Bytes to and from a controller. Timeouts in seconds."""

    description: str

    def write(self, data: bytes, timeout_s: float) -> None:
        """Send all of ``data`` or raise."""

    def read(self, max_bytes: int, timeout_s: float) -> bytes:
        """Up to ``max_bytes`` bytes (at least one), or raise ``TransportTimeout``."""

    def reopen(self, timeout_s: float) -> None:
        """Find the device again after a disconnection (waiting up to ``timeout_s``)."""

    def close(self) -> None:
        """Release the device (idempotent)."""

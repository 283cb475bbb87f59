"""USB transport on pyusb: find the controller, claim its interface, bulk I/O, reconnect.

The controller is a vendor-class USB device with one interface and two bulk endpoints (OUT for
commands, IN for replies and frames; docs/controller_protocol.md). ``UsbTransport`` finds it by
vendor and product id (and optionally serial number), sets its configuration, detaches a kernel
driver if one holds the interface, claims it, and moves bytes with ``Device.write`` /
``Device.read``. pyusb errors are mapped to the transport's: a timeout to ``TransportTimeout``,
"no such device", "pipe", "I/O" and the like to ``TransportDisconnected``; ``reopen`` disposes of
the old handle and searches again until the device is back or the deadline passes.

The pyusb backend is always passed explicitly: ``backend=None`` means pyusb's libusb-1.0 backend
(the real hardware); the simulated controller passes its own ``usb.backend.IBackend``
(``hiball_graph.simulate.controller``), so tests run this very code against it.
"""

from __future__ import annotations

import errno
import time

import usb.core
import usb.util

from hiball_graph.device.transport import (
    TransportDisconnected,
    TransportError,
    TransportTimeout,
)

__all__ = ["DEFAULT_PID", "DEFAULT_VID", "UsbTransport", "list_controllers"]

# pid.codes is the open-hardware vendor id; 0x0001 is one of its test product ids. A real
# controller built to docs/controller_protocol.md gets its own product id: pass --device
# usb:VID:PID.
DEFAULT_VID = 0x1209
DEFAULT_PID = 0x0001
_GONE = {errno.ENODEV, errno.EPIPE, errno.EIO, errno.ENOENT, errno.ESHUTDOWN, errno.ENXIO}


def _libusb_backend():
    import usb.backend.libusb1

    backend = usb.backend.libusb1.get_backend()
    if backend is None:
        raise TransportError(
            "libusb-1.0 is not available (install the Debian package libusb-1.0-0)"
        )
    return backend


def list_controllers(vid: int = DEFAULT_VID, pid: int = DEFAULT_PID, backend=None) -> list[dict]:
    """Controllers on the bus: [{'bus', 'address', 'serial', 'product'}] (strings may be None
    when the process lacks permission to read them)."""
    backend = backend or _libusb_backend()
    out = []
    for dev in usb.core.find(find_all=True, idVendor=vid, idProduct=pid, backend=backend):
        try:
            serial, product = dev.serial_number, dev.product
        except (usb.core.USBError, ValueError):
            serial = product = None
        out.append({"bus": dev.bus, "address": dev.address, "serial": serial, "product": product})
        usb.util.dispose_resources(dev)
    return out


class UsbTransport:
    """Bulk-endpoint transport to one controller (module docstring)."""

    def __init__(
        self,
        vid: int = DEFAULT_VID,
        pid: int = DEFAULT_PID,
        serial: str | None = None,
        backend=None,
        interface: int = 0,
    ) -> None:
        self.vid, self.pid, self.serial = vid, pid, serial
        self.interface = interface
        self._backend = backend if backend is not None else _libusb_backend()
        self._dev = None
        self._ep_out = self._ep_in = None
        self._packet = 64
        self.reconnects = 0
        self.description = f"usb {vid:04x}:{pid:04x}" + (f" serial {serial}" if serial else "")
        self._open()

    # -- connection ------------------------------------------------------------------------
    def _find(self):
        match = None
        if self.serial is not None:

            def match(d):
                try:
                    return d.serial_number == self.serial
                except (usb.core.USBError, ValueError):
                    return False

        return usb.core.find(
            idVendor=self.vid, idProduct=self.pid, custom_match=match, backend=self._backend
        )

    def _open(self) -> None:
        dev = self._find()
        if dev is None:
            raise TransportDisconnected(f"no controller found ({self.description})")
        try:
            try:
                if dev.is_kernel_driver_active(self.interface):
                    dev.detach_kernel_driver(self.interface)
            except NotImplementedError:  # backends without kernel drivers
                pass
            dev.set_configuration()
            cfg = dev.get_active_configuration()
            intf = cfg[(self.interface, 0)]
            usb.util.claim_interface(dev, intf)
            out_ep = usb.util.find_descriptor(
                intf,
                custom_match=lambda e: (
                    usb.util.endpoint_direction(e.bEndpointAddress) == usb.util.ENDPOINT_OUT
                    and usb.util.endpoint_type(e.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK
                ),
            )
            in_ep = usb.util.find_descriptor(
                intf,
                custom_match=lambda e: (
                    usb.util.endpoint_direction(e.bEndpointAddress) == usb.util.ENDPOINT_IN
                    and usb.util.endpoint_type(e.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK
                ),
            )
            if out_ep is None or in_ep is None:
                raise TransportError(f"{self.description}: interface has no bulk IN/OUT pair")
        except usb.core.USBError as exc:
            usb.util.dispose_resources(dev)
            raise self._translate(exc, "open") from exc
        self._dev, self._ep_out, self._ep_in = dev, out_ep, in_ep
        self._packet = int(in_ep.wMaxPacketSize)
        try:
            self.product = dev.product
            self.serial_number = dev.serial_number
        except (usb.core.USBError, ValueError):
            self.product = self.serial_number = None

    def _translate(self, exc: usb.core.USBError, what: str) -> TransportError:
        if isinstance(exc, usb.core.USBTimeoutError) or exc.errno == errno.ETIMEDOUT:
            return TransportTimeout(f"{self.description}: {what} timed out")
        if exc.errno in _GONE:
            return TransportDisconnected(f"{self.description}: {what}: {exc}")
        return TransportError(f"{self.description}: {what}: {exc}")

    def reopen(self, timeout_s: float) -> None:
        """Dispose of the old handle and find the device again (polling every 50 ms)."""
        self._dispose()
        deadline = time.monotonic() + timeout_s
        last: Exception | None = None
        while True:
            try:
                self._open()
                self.reconnects += 1
                return
            except TransportError as exc:
                last = exc
            if time.monotonic() >= deadline:
                raise TransportDisconnected(
                    f"{self.description}: not back after {timeout_s:g} s ({last})"
                )
            time.sleep(0.05)

    def _dispose(self) -> None:
        if self._dev is not None:
            try:
                usb.util.release_interface(self._dev, self.interface)
            except (usb.core.USBError, ValueError):
                pass
            usb.util.dispose_resources(self._dev)
        self._dev = None

    def close(self) -> None:
        self._dispose()

    # -- I/O -------------------------------------------------------------------------------
    def write(self, data: bytes, timeout_s: float) -> None:
        if self._dev is None:
            raise TransportDisconnected(f"{self.description}: not open")
        try:
            n = self._dev.write(self._ep_out, data, max(1, round(timeout_s * 1000)))
        except usb.core.USBError as exc:
            raise self._translate(exc, "write") from exc
        if n != len(data):
            raise TransportError(f"{self.description}: wrote {n} of {len(data)} bytes")

    def read(self, max_bytes: int, timeout_s: float) -> bytes:
        if self._dev is None:
            raise TransportDisconnected(f"{self.description}: not open")
        # Bulk reads should be whole packets long; round up.
        size = -(-max_bytes // self._packet) * self._packet
        try:
            data = self._dev.read(self._ep_in, size, max(1, round(timeout_s * 1000)))
        except usb.core.USBError as exc:
            raise self._translate(exc, "read") from exc
        if len(data) == 0:
            raise TransportTimeout(f"{self.description}: read returned no data")
        return data.tobytes()

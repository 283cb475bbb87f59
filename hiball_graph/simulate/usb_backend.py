"""A pyusb backend (``usb.backend.IBackend``) that is a simulated controller on a simulated bus.

Passed explicitly to ``usb.core.find(backend=...)``, it makes pyusb run its real code (device,
configuration, interface and endpoint objects built from descriptors; string descriptors over
control transfers; claim and release; bulk transfers with timeouts; error translation) against
``simulate.controller.SimController``. The descriptors carry every field pyusb copies
(``port_numbers``, ``speed``, ``extra_descriptors``, ...).

The device: vendor-specific class, one configuration (value 1), one interface (0) with a bulk
OUT endpoint 0x01 and a bulk IN endpoint 0x81 of 512 bytes (high speed); strings 1
manufacturer, 2 product, 3 serial number (language 0x0409).

Unplugging (a fault of the plan, or ``unplug(duration_s)``): the device vanishes from
``enumerate_devices``, every call on an old handle fails with ``USBError`` errno ENODEV (as
libusb's LIBUSB_ERROR_NO_DEVICE), and after ``duration_s`` it is back, freshly powered, under a
new handle. Timeouts raise ``USBTimeoutError`` (errno ETIMEDOUT), as pyusb's libusb backend does.
"""

from __future__ import annotations

import errno
import threading
import time

import usb.backend
import usb.core
import usb.util

__all__ = ["SimUsbBackend"]


class _Desc:
    def __init__(self, **fields) -> None:
        self.__dict__.update(fields)


def _device_descriptor(vid: int, pid: int) -> _Desc:
    return _Desc(
        bLength=18,
        bDescriptorType=usb.util.DESC_TYPE_DEVICE,
        bcdUSB=0x0200,
        bDeviceClass=0x00,
        bDeviceSubClass=0x00,
        bDeviceProtocol=0x00,
        bMaxPacketSize0=64,
        idVendor=vid,
        idProduct=pid,
        bcdDevice=0x0100,
        iManufacturer=1,
        iProduct=2,
        iSerialNumber=3,
        bNumConfigurations=1,
        address=7,
        bus=1,
        port_number=2,
        port_numbers=(2,),
        speed=usb.util.SPEED_HIGH,
    )


_CONFIG = _Desc(
    bLength=9,
    bDescriptorType=usb.util.DESC_TYPE_CONFIG,
    wTotalLength=9 + 9 + 7 + 7,
    bNumInterfaces=1,
    bConfigurationValue=1,
    iConfiguration=0,
    bmAttributes=0x80,
    bMaxPower=50,
    extra_descriptors=[],
)
_INTERFACE = _Desc(
    bLength=9,
    bDescriptorType=usb.util.DESC_TYPE_INTERFACE,
    bInterfaceNumber=0,
    bAlternateSetting=0,
    bNumEndpoints=2,
    bInterfaceClass=0xFF,
    bInterfaceSubClass=0x00,
    bInterfaceProtocol=0x00,
    iInterface=0,
    extra_descriptors=[],
)
EP_OUT, EP_IN = 0x01, 0x81
_ENDPOINTS = [
    _Desc(
        bLength=7,
        bDescriptorType=usb.util.DESC_TYPE_ENDPOINT,
        bEndpointAddress=addr,
        bmAttributes=usb.util.ENDPOINT_TYPE_BULK,
        wMaxPacketSize=512,
        bInterval=0,
        bRefresh=0,
        bSynchAddress=0,
        extra_descriptors=[],
    )
    for addr in (EP_OUT, EP_IN)
]


class _Handle:
    def __init__(self, generation: int) -> None:
        self.generation = generation
        self.claimed: set[int] = set()
        self.configuration = 0


def _gone() -> usb.core.USBError:
    return usb.core.USBError("No such device (it may have been disconnected)", -4, errno.ENODEV)


class SimUsbBackend(usb.backend.IBackend):
    """The simulated bus with one controller (module docstring)."""

    def __init__(
        self,
        firmware,
        vid: int,
        pid: int,
        manufacturer: str = "hiball-graph",
        product: str = "HBCP controller (simulated)",
    ) -> None:
        super().__init__()
        self.firmware = firmware
        self.vid, self.pid = vid, pid
        self.strings = {1: manufacturer, 2: product, 3: firmware.info.serial}
        self.generation = 0
        self.unplugged_until = 0.0
        self.lock = threading.Lock()
        self.claimed_by: _Handle | None = None
        self.log: list[tuple[float, str]] = []

    # -- bus state ---------------------------------------------------------------------------
    def unplug(self, duration_s: float) -> None:
        """Pull the cable for ``duration_s`` seconds."""
        with self.lock:
            self._unplugged_at = time.monotonic()
            self.unplugged_until = self._unplugged_at + duration_s
            self.generation += 1
            self.claimed_by = None
            self.log.append((time.monotonic(), f"unplugged for {duration_s:g} s"))

    def _plugged(self) -> bool:
        if self.unplugged_until and time.monotonic() >= self.unplugged_until:
            self.firmware.power_on(off_s=time.monotonic() - self._unplugged_at)
            self.unplugged_until = 0.0
            self.log.append((time.monotonic(), "plugged in"))
        return not self.unplugged_until

    def _check(self, handle: _Handle) -> None:
        if not self._plugged() or handle.generation != self.generation:
            raise _gone()

    # -- enumeration and descriptors -----------------------------------------------------------------
    def enumerate_devices(self):
        return [self.generation] if self._plugged() else []

    def get_parent(self, dev):
        return None

    def get_device_descriptor(self, dev):
        return _device_descriptor(self.vid, self.pid)

    def get_configuration_descriptor(self, dev, config):
        if config != 0:
            raise IndexError("configuration index out of range")
        return _CONFIG

    def get_interface_descriptor(self, dev, intf, alt, config):
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError("interface index out of range")
        return _INTERFACE

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        if (intf, alt, config) != (0, 0, 0) or not 0 <= ep < len(_ENDPOINTS):
            raise IndexError("endpoint index out of range")
        return _ENDPOINTS[ep]

    # -- handles -----------------------------------------------------------------------------------
    def open_device(self, dev):
        if not self._plugged() or dev != self.generation:
            raise _gone()
        return _Handle(self.generation)

    def close_device(self, dev_handle):
        if self.claimed_by is dev_handle:
            self.claimed_by = None

    def set_configuration(self, dev_handle, config_value):
        self._check(dev_handle)
        if config_value not in (0, 1):
            raise usb.core.USBError("Invalid parameter", -2, errno.EINVAL)
        dev_handle.configuration = config_value

    def get_configuration(self, dev_handle):
        self._check(dev_handle)
        return dev_handle.configuration

    def set_interface_altsetting(self, dev_handle, intf, altsetting):
        self._check(dev_handle)
        if (intf, altsetting) != (0, 0):
            raise usb.core.USBError("Invalid parameter", -2, errno.EINVAL)

    def claim_interface(self, dev_handle, intf):
        self._check(dev_handle)
        if intf != 0:
            raise usb.core.USBError("Entity not found", -5, errno.ENOENT)
        if self.claimed_by is not None and self.claimed_by is not dev_handle:
            raise usb.core.USBError("Resource busy", -6, errno.EBUSY)
        self.claimed_by = dev_handle
        dev_handle.claimed.add(intf)

    def release_interface(self, dev_handle, intf):
        self._check(dev_handle)
        dev_handle.claimed.discard(intf)
        if self.claimed_by is dev_handle:
            self.claimed_by = None

    def is_kernel_driver_active(self, dev_handle, intf):
        self._check(dev_handle)
        return False

    def detach_kernel_driver(self, dev_handle, intf):
        self._check(dev_handle)

    def attach_kernel_driver(self, dev_handle, intf):
        self._check(dev_handle)

    def clear_halt(self, dev_handle, ep):
        self._check(dev_handle)

    def reset_device(self, dev_handle):
        self._check(dev_handle)
        self.firmware.power_on()

    # -- transfers -------------------------------------------------------------------------------
    def _claimed(self, dev_handle, intf) -> None:
        self._check(dev_handle)
        if intf not in dev_handle.claimed:
            raise usb.core.USBError("Resource busy (interface not claimed)", -6, errno.EBUSY)

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        self._claimed(dev_handle, intf)
        if ep != EP_OUT:
            raise usb.core.USBError("Pipe error", -9, errno.EPIPE)
        self.firmware.receive(data.tobytes())
        return len(data) * data.itemsize

    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        self._claimed(dev_handle, intf)
        if ep != EP_IN:
            raise usb.core.USBError("Pipe error", -9, errno.EPIPE)
        data = self.firmware.transmit(len(buff) * buff.itemsize, timeout / 1000.0)
        if self.firmware.unplug_request is not None:
            duration = self.firmware.unplug_request
            self.firmware.unplug_request = None
            self.unplug(duration)
            raise _gone()
        if data is None:
            raise usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)
        n = len(data)
        buff[:n] = type(buff)(buff.typecode, data)
        return n

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        self._check(dev_handle)
        get_descriptor = bmRequestType == 0x80 and bRequest == 0x06
        if get_descriptor and wValue >> 8 == usb.util.DESC_TYPE_STRING:
            index = wValue & 0xFF
            if index == 0:
                body = (0x0409).to_bytes(2, "little")
            elif index in self.strings:
                body = self.strings[index].encode("utf-16-le")
            else:
                raise usb.core.USBError("Pipe error", -9, errno.EPIPE)
            desc = bytes([2 + len(body), usb.util.DESC_TYPE_STRING]) + body
            n = min(len(desc), len(data))
            data[:n] = type(data)(data.typecode, desc[:n])
            return n
        raise usb.core.USBError("Pipe error (request not supported)", -9, errno.EPIPE)

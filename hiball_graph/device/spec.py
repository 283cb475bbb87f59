"""``--device`` values: which controller to talk to.

- ``usb`` or ``usb:VID:PID`` or ``usb:VID:PID:SERIAL`` (hexadecimal ids): a controller on the USB
  bus (default ids ``device.usb.DEFAULT_VID`` / ``DEFAULT_PID``);
- ``sim`` or ``sim:SEED``: the simulated controller of ``hiball_graph.simulate.rig`` on a
  simulated USB bus (seed 1 by default), reached through the same pyusb code path.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from hiball_graph.device.usb import DEFAULT_PID, DEFAULT_VID

__all__ = ["DeviceSpec", "parse_device_spec"]

_HEX = re.compile(r"(0x)?[0-9a-fA-F]{1,4}")


@dataclass(frozen=True)
class DeviceSpec:
    kind: str  # "usb" or "sim"
    vid: int = DEFAULT_VID
    pid: int = DEFAULT_PID
    serial: str | None = None
    seed: int = 1

    def __str__(self) -> str:
        if self.kind == "sim":
            return f"sim:{self.seed}"
        return f"usb:{self.vid:04x}:{self.pid:04x}" + (f":{self.serial}" if self.serial else "")


def parse_device_spec(text: str) -> DeviceSpec:
    """Parse a ``--device`` value (module docstring); ValueError names what is wrong."""
    parts = text.strip().split(":")
    kind = parts[0].lower()
    if kind == "sim":
        if len(parts) == 1:
            return DeviceSpec("sim")
        if len(parts) == 2 and re.fullmatch(r"[0-9]+", parts[1]):
            return DeviceSpec("sim", seed=int(parts[1]))
        raise ValueError(
            f"--device {text!r}: expected sim or sim:SEED (SEED a non-negative integer)"
        )
    if kind == "usb":
        if len(parts) == 1:
            return DeviceSpec("usb")
        if len(parts) in (3, 4) and _HEX.fullmatch(parts[1]) and _HEX.fullmatch(parts[2]):
            serial = parts[3] if len(parts) == 4 and parts[3] else None
            return DeviceSpec("usb", int(parts[1], 16), int(parts[2], 16), serial)
        raise ValueError(
            f"--device {text!r}: expected usb, usb:VID:PID or usb:VID:PID:SERIAL (hex ids)"
        )
    raise ValueError(f"--device {text!r}: expected usb[:VID:PID[:SERIAL]] or sim[:SEED]")

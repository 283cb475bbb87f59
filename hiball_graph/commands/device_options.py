"""Shared ``--device`` options of the commands that talk to a controller (not a subcommand).

``--device usb[:VID:PID[:SERIAL]]`` opens real hardware through pyusb's libusb backend;
``--device sim[:SEED]`` builds a simulated rig (``hiball_graph.simulate.rig``) and opens its
controller through the very same ``UsbTransport`` and pyusb code, with the rig's backend passed
explicitly; ``--scene SIM_OUT`` puts the rig under the true ceiling and head of an earlier
simulation (read by ``simulate.scene.load_scene``, as ``hiball simulate --scene``).
"""

from __future__ import annotations

import argparse

from hiball_graph.device.controller import Controller
from hiball_graph.device.spec import DeviceSpec, parse_device_spec
from hiball_graph.device.usb import UsbTransport

__all__ = ["add_device_arguments", "connect", "device_layout", "device_spec"]


def add_device_arguments(parser: argparse.ArgumentParser, required: bool = True) -> None:
    g = parser.add_argument_group("device")
    g.add_argument(
        "--device",
        required=required,
        metavar="DEVICE",
        help="controller: usb[:VID:PID[:SERIAL]] (hex ids; usb alone: 1209:0001) or sim[:SEED], "
        "a simulated rig reached through the same pyusb code (default: unused)",
    )
    g.add_argument(
        "--timeout", type=float, default=0.5, help="seconds without data before a timeout"
    )
    g.add_argument(
        "--reconnect",
        type=float,
        default=10.0,
        help="seconds to wait for an unplugged controller to come back",
    )
    g.add_argument(
        "--sim-faults",
        metavar="LIST",
        help="simulated rig only: faults to inject, kind@packet[:seconds],... with kinds "
        "corrupt, truncate, drop, duplicate, reorder, stall, unplug, saturate (default: none)",
    )
    g.add_argument(
        "--scene",
        metavar="SIM_OUT",
        help="simulated rig only: run it under the true ceiling and true head of an earlier "
        "`hiball simulate` output (read from SIM_OUT/truth; its layout and head model too), "
        "e.g. datasets/demo (default: a ceiling and head drawn from the rig's seed)",
    )


def device_spec(args: argparse.Namespace) -> DeviceSpec:
    return parse_device_spec(args.device)


def sim_faults(args: argparse.Namespace):
    if not getattr(args, "sim_faults", None):
        return None
    from hiball_graph.simulate.faults import FaultPlan

    return FaultPlan.parse(args.sim_faults)


def device_layout(args: argparse.Namespace, spec: DeviceSpec):
    """(layout, scene or None) of a device session: ``--scene`` (simulated rig only) fixes the
    layout; otherwise --rows/--strips (default 35 x 10)."""
    from hiball_graph.commands.common import layout_and_scene

    if getattr(args, "scene", None) and spec.kind != "sim":
        raise ValueError("--scene applies to --device sim only")
    return layout_and_scene(args)


def connect(args: argparse.Namespace, spec: DeviceSpec, rig=None) -> Controller:
    """Open the transport (the rig's backend for sim) and do the handshake."""
    if spec.kind == "sim":
        transport = UsbTransport(rig.vid, rig.pid, backend=rig.backend)
    else:
        if getattr(args, "sim_faults", None):
            raise ValueError("--sim-faults applies to --device sim only")
        transport = UsbTransport(spec.vid, spec.pid, spec.serial)
    controller = Controller(transport, timeout_s=args.timeout, reconnect_s=args.reconnect)
    controller.connect()
    return controller

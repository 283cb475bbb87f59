"""The pyusb path against the simulated controller: enumeration, descriptors, strings, claim,
bulk transfers, timeouts, unplug and reconnect, handshake, and every fault class on a stream of
readings (no frame lost without a gap record, none delivered twice)."""

from __future__ import annotations

import numpy as np
import pytest
import usb.core
import usb.util

from hiball_graph.ceiling import CeilingLayout
from hiball_graph.device import protocol as P
from hiball_graph.device.controller import Controller, ControllerError
from hiball_graph.device.transport import (
    TransportDisconnected,
    TransportError,
    TransportTimeout,
)
from hiball_graph.device.usb import UsbTransport, list_controllers
from hiball_graph.simulate.faults import KINDS, Fault, FaultPlan
from hiball_graph.simulate.rig import motion_rig

LAYOUT = CeilingLayout(n_rows=24, strips_per_row=7)


@pytest.fixture(scope="module")
def rig_factory():
    def make(faults=None, seed=1):
        return motion_rig(seed, LAYOUT, realtime=False, faults=faults, hold_s=100.0)

    return make


def test_pyusb_sees_the_simulated_controller(rig_factory):
    rig = rig_factory()
    dev = usb.core.find(idVendor=rig.vid, idProduct=rig.pid, backend=rig.backend)
    assert dev is not None and dev.speed == usb.util.SPEED_HIGH and dev.port_numbers == (2,)
    assert (dev.manufacturer, dev.product, dev.serial_number) == (
        "hiball-graph",
        "HBCP controller (simulated)",
        "SIM-1",
    )
    cfg = dev[0]
    intf = cfg[(0, 0)]
    assert intf.bInterfaceClass == 0xFF and intf.bNumEndpoints == 2
    addrs = sorted(e.bEndpointAddress for e in intf)
    assert addrs == [0x01, 0x81]
    assert usb.core.find(idVendor=0x1234, backend=rig.backend) is None
    assert list_controllers(rig.vid, rig.pid, rig.backend)[0]["serial"] == "SIM-1"
    usb.util.dispose_resources(dev)


def test_claim_timeouts_and_unplug(rig_factory):
    rig = rig_factory()
    t = UsbTransport(rig.vid, rig.pid, backend=rig.backend)
    with pytest.raises(TransportError, match="busy"):  # a second host cannot claim it
        UsbTransport(rig.vid, rig.pid, backend=rig.backend)
    with pytest.raises(TransportTimeout):  # nothing queued: the bulk read times out
        t.read(64, 0.01)
    with pytest.raises(TransportDisconnected, match="no controller"):
        UsbTransport(rig.vid, rig.pid, serial="OTHER", backend=rig.backend)
    rig.backend.unplug(0.15)
    with pytest.raises(TransportDisconnected):
        t.write(b"x", 0.1)
    assert usb.core.find(idVendor=rig.vid, backend=rig.backend) is None
    t.reopen(2.0)  # back after 0.15 s, freshly powered
    assert t.reconnects == 1
    c = Controller(t)
    info = c.connect()
    assert info.n_leds == LAYOUT.n_leds and info.serial == "SIM-1"
    c.close()


def test_handshake_refuses_another_protocol_major(rig_factory):
    rig = rig_factory()
    t = UsbTransport(rig.vid, rig.pid, backend=rig.backend)
    real = P.PROTOCOL_MAJOR
    try:
        P.PROTOCOL_MAJOR = 2  # this host now speaks HBCP/2: its packets are not HBCP/1
        with pytest.raises(ControllerError, match="HBCP"):
            Controller(t, timeout_s=0.05).connect(attempts=1)
    finally:
        P.PROTOCOL_MAJOR = real
    assert Controller(t).connect().major == 1


def _stream(rig, n=3000, timeout_s=0.25):
    c = Controller(UsbTransport(rig.vid, rig.pid, backend=rig.backend), timeout_s=timeout_s)
    c.connect()
    e = c.new_entries(n)
    e["led"] = np.arange(n) % LAYOUT.n_leds
    e["sensor_mask"] = 1
    e["repeat"] = 1
    e["integration_us"], e["current_ma10"] = 200, 1000
    c.submit(e)
    tags, gaps, done = [], [], []
    while c.pending:
        r = c.poll(0.05)
        tags += r.frames.data["tag"].tolist()
        gaps += r.gaps
        done += r.done
    r = c.drain()
    tags += r.frames.data["tag"].tolist()
    gaps += r.gaps
    done += r.done
    return c, tags, gaps, done


@pytest.mark.parametrize("kind", [k for k in KINDS if k != "saturate"])
def test_every_transport_fault_is_detected_and_accounted_for(rig_factory, kind):
    """A fault at a random packet of a 3,000-reading stream: every request ends complete or with
    its missing frames counted, no frame is delivered twice, and the fault is a gap record."""
    at = int(np.random.default_rng(sum(map(ord, kind))).integers(200, 2500))
    rig = rig_factory(FaultPlan((Fault(kind, at, 0.4 if kind == "stall" else 0.2),)))
    c, tags, gaps, done = _stream(rig)
    assert len(tags) == len(set(tags))  # no duplicates
    missing = sum(d.missing for d in done)
    assert len(done) == 3000 and len(tags) + missing == 3000
    causes = {g.cause for g in gaps}
    expected = {
        "corrupt": "corrupt",
        "truncate": "corrupt",
        "drop": "lost",
        "duplicate": "duplicate",
        "reorder": "reordered",
        "stall": "timeout",
        "unplug": "disconnected",
    }[kind]
    assert expected in causes
    lost_in_gaps = sum(g.lost for g in gaps)
    assert lost_in_gaps == missing
    if kind in ("corrupt", "truncate", "drop"):
        assert missing == 1
        (g,) = [g for g in gaps if g.lost]
        assert np.isfinite(g.t_start_s) and g.t_end_s > g.t_start_s
    if kind in ("duplicate", "reorder"):
        assert missing == 0
    c.close()


def test_saturation_is_seen_in_the_raw_counts(rig_factory):
    rig = rig_factory(FaultPlan((Fault("saturate", 777),)))
    c, _tags, _gaps, _done = _stream(rig, 1000)
    assert rig.firmware.stats["faults"] == [("saturate", 777)]
    c.close()

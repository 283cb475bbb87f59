"""Live tracking through the simulated controller: acquisition with no prior, the OSC stream read
by a separate subscriber process on loopback, faults at random points of a live track (no
sighting lost or duplicated, every fault a gap), record -> dataset -> replay."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hiball_graph.cli import main
from hiball_graph.dataset import load_dataset
from hiball_graph.device import protocol as P
from hiball_graph.device.controller import Controller
from hiball_graph.device.readings import frame_readings
from hiball_graph.device.usb import UsbTransport
from hiball_graph.geometry import so3_log
from hiball_graph.simulate.device_world import Readout
from hiball_graph.simulate.faults import FaultPlan
from hiball_graph.simulate.rig import motion_rig
from hiball_graph.tracking.acquisition import acquire_pose
from hiball_graph.tracking.common import LedMap
from hiball_graph.tracking.live import run_live
from hiball_graph.tracking.pipeline import make_tracker
from hiball_graph.tracking.sources import DeviceSource, ReplaySource

SUBSCRIBER = r"""
import json, socket, sys
sys.path.insert(0, sys.argv[1])
from hiball_graph.osc import decode_message
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
poses, gaps = [], 0
while True:
    addr, args = decode_message(s.recv(2048))
    if addr == "/test/end":
        break
    if addr == "/hiball/pose":
        poses.append(args)
    elif addr == "/hiball/gap":
        gaps += 1
print(json.dumps({"poses": poses, "gaps": gaps}))
"""


@pytest.mark.parametrize("seed", [2, 5])
def test_acquisition_from_one_sweep(seed):
    """No prior pose: one reading of every LED on all six sensors finds the head."""
    rig = motion_rig(seed, realtime=False)
    w = rig.world
    n = rig.layout.n_leds
    led, sensor = np.repeat(np.arange(n), 6), np.tile(np.arange(6), n)
    N = len(led)
    one = np.ones(N)
    raw = w.readings(Readout(led, sensor, one, one, 0 * one, np.arange(N), 0 * one, one, one < 0))
    f = np.zeros(N, dtype=P.FRAME_DTYPE)
    f["dark1"], f["light"], f["dark2"] = raw[:, 0], raw[:, 1], raw[:, 2]
    fr = frame_readings(f)
    ok = fr.valid & (np.abs(fr.u) <= 1) & (np.abs(fr.v) <= 1)
    found = acquire_pose(
        rig.user_head, rig.user_map[0], led[ok], sensor[ok], np.column_stack([fr.u, fr.v])[ok]
    )
    assert found is not None
    R, p = w.pose(np.zeros(1))
    # single readings (sigma ~2e-3 of the 3.5 deg half field) on ~150 LEDs: well under 1 mm
    assert np.linalg.norm(found.t - p[0]) < 1e-3
    assert np.degrees(np.linalg.norm(so3_log(found.R.T @ R[0]))) < 0.05
    assert found.n_inliers == ok.sum()


def test_live_track_to_a_subscriber_process(tmp_path):
    sub = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER, str(Path(__file__).resolve().parents[1])],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        port = int(sub.stdout.readline())
        out = tmp_path / "live"
        rc = main(
            [
                "track",
                "--device",
                "sim:2",
                "--sim-clock",
                "virtual",
                "--duration",
                "3",
                "--method",
                "scaat",
                "--osc",
                f"127.0.0.1:{port}",
                "-o",
                str(out),
            ]
        )
        assert rc == 0
        import socket

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            from hiball_graph.osc import encode_message

            s.sendto(encode_message("/test/end", ""), ("127.0.0.1", port))
        got = json.loads(sub.stdout.readline())
    finally:
        sub.wait(timeout=10)
    summary = json.loads((out / "summary.json").read_text())
    poses = got["poses"]
    assert len(poses) == summary["poses"] > 1000
    assert got["gaps"] == summary["gaps"]
    assert summary["osc"]["sent"] == summary["poses"] + summary["gaps"]
    seqs = [p[0] for p in poses]
    assert seqs == list(range(len(poses)))  # in order, none lost, none twice
    t = np.array([p[1] for p in poses])
    assert np.all(np.diff(t) > 0)
    # the streamed poses against the rig's truth (float32 positions: 0.5 um at 6 m)
    rig = motion_rig(2, realtime=False)
    _R, p = rig.world.pose(t)
    xyz = np.array([q[2:5] for q in poses])
    settled = t > t[0] + 0.5
    err = np.linalg.norm(xyz - p, axis=1)[settled]
    assert np.sqrt(np.mean(err**2)) < 1.5e-3  # SCAAT at 2,000/s: ~0.5 mm RMS
    sig = np.array([q[9:12] for q in poses])
    assert np.all(sig > 0) and np.all(sig < 0.01)
    assert {q[-1] for q in poses[:3]} & {1}  # the first poses are flagged initializing


def _live(faults, seconds, seed=3, method="scaat"):
    rig = motion_rig(seed, realtime=False, faults=faults)
    c = Controller(UsbTransport(rig.vid, rig.pid, backend=rig.backend), timeout_s=0.3)
    c.connect()
    pos, sig = rig.user_map
    leds = LedMap(pos, sig)
    src = DeviceSource(c, rig.user_head, leds, rig.layout)
    sightings, gaps = [], []

    class Sink:
        def sighting(self, s):
            sightings.append((s.sighting, int(s.raw["tag"])))

        def gap(self, g):
            gaps.append(g)

        def close(self):
            pass

    tracker = make_tracker(method, rig.user_head, leds)
    summary = run_live(tracker, src, [], [Sink()], duration_s=seconds)
    return rig, c, src, summary, sightings, gaps


def _faults(kinds, lo, hi, seed):
    at = np.random.default_rng(seed).integers(lo, hi, len(kinds))
    return FaultPlan.parse(
        ",".join(
            f"{k}@{a}" + (":0.35" if k == "stall" else ":0.1" if k == "unplug" else "")
            for k, a in zip(kinds, at, strict=True)
        )
    )


def _no_duplicates_no_going_back(sightings):
    tags = [tag for _, tag in sightings]
    assert len(tags) == len(set(tags))
    t = np.array([s.t for s, _ in sightings])
    assert np.all(np.diff(t) > 0)


def test_frame_faults_at_random_points_of_a_live_track():
    """Corrupted, short, lost, duplicated, reordered frames and a saturated reading at random
    packets (seeded) of a 6 s track: no sighting twice, time never going back, every reading
    requested accounted for (a sighting, a rejected reading or a frame reported lost) but the few
    in flight at the end, every fault a gap, and the tracker never lost."""
    kinds = ("corrupt", "truncate", "drop", "duplicate", "reorder", "saturate")
    # device packets: ~6 per LED during the 1.4 s sweep (16,800), then ~2,000/s
    rig, c, src, summary, sightings, gaps = _live(_faults(kinds, 19_000, 27_000, 4), 6.0)
    assert {f for f, _ in rig.firmware.stats["faults"]} == set(kinds)
    _no_duplicates_no_going_back(sightings)
    causes = {g.cause for g in gaps}
    for cause in ("corrupt", "lost", "duplicate", "reordered", "saturated"):
        assert cause in causes, (cause, causes)
    assert src.counters["sweeps"] == 1 and src.counters["searches"] == 0
    requested = c._tag - len(rig.user_map[0])
    lost = sum(g.lost for g in gaps if g.cause not in ("saturated", "not_seen"))
    accounted = len(sightings) + src.counters["saturated"] + src.counters["dark"] + lost
    assert 0 <= requested - accounted <= src.o.inflight  # the last ones still in flight
    assert summary.poses > 1000


def test_outages_at_random_points_of_a_live_track():
    """A 0.35 s stall (the host times out after 0.3 s) and a 0.1 s unplug at random points:
    both reported with their times, the session goes on (reconnected) and ends on time, no
    sighting twice. (The head moves at up to 1 m/s meanwhile: the tracker searches around its
    extrapolated pose and, when that fails, asks for the head to be held still again.)"""
    _rig, c, src, summary, sightings, gaps = _live(
        _faults(("stall", "unplug"), 19_000, 27_000, 5), 6.0
    )
    _no_duplicates_no_going_back(sightings)
    by = {g.cause: g for g in gaps}
    assert "timeout" in by and "disconnected" in by
    for cause in ("timeout", "disconnected"):
        assert np.isfinite(by[cause].t_start_s) and by[cause].lost > 0
    assert np.isfinite(by["disconnected"].t_end_s)
    assert c.counters["disconnects"] == 1 and c.counters["timeouts"] >= 1
    assert summary.lost == sum(g.lost for g in gaps)
    assert src.counters["searches"] >= 1


def test_record_then_replay(tmp_path):
    rec = tmp_path / "rec"
    assert (
        main(
            [
                "record",
                "--device",
                "sim:4",
                "--sim-clock",
                "virtual",
                "--duration",
                "2",
                "--osc",
                "off",
                "-o",
                str(rec),
            ]
        )
        == 0
    )
    ds = load_dataset(rec / "measurements", expected_kind="trajectory")
    tab = ds.table("trajectory_sightings")
    assert len(tab["t"]) > 3500 and ds.has_table("dld_readings") and ds.has_file("frames")
    assert (rec / "truth" / "manifest.json").exists() and not (rec / "record.journal").exists()
    # replay (not realtime) recomputes every sighting from its raw phases: the same values
    src = ReplaySource(ds)
    assert np.array_equal(src.u, tab["u"]) and np.array_equal(src.sigma, tab["sigma"])
    # the recording tracks like any trajectory dataset, truth beside it
    (tmp_path / "ceiling.csv").write_bytes(ds.read_file("ceiling"))
    out = tmp_path / "track"
    assert main(
        [
            "track",
            str(rec),
            "--ceiling",
            str(tmp_path / "ceiling.csv"),
            "--method",
            "scaat",
            "-o",
            str(out),
            "--no-rrd",
        ]
    ) in (0, 1)
    s = json.loads((out / "summary.json").read_text())
    assert s["errors_vs_truth"]["rms_pos_mm"] < 1.5
    # realtime replay runs at the recording's pace
    t0 = time.perf_counter()
    assert (
        main(
            [
                "track",
                "--replay",
                str(rec),
                "--realtime",
                "--duration",
                "1",
                "--osc",
                "off",
                "--method",
                "scaat",
                "-o",
                str(tmp_path / "rt"),
            ]
        )
        == 0
    )
    wall = time.perf_counter() - t0
    assert 1.0 <= wall < 3.0


def test_live_view_file(tmp_path):
    """--view-file records what a live rerun viewer would show: the map, the head, the plots."""
    import warnings

    import rerun as rr

    path = tmp_path / "live.rrd"
    assert (
        main(
            [
                "track",
                "--device",
                "sim:2",
                "--sim-clock",
                "virtual",
                "--duration",
                "1",
                "--method",
                "scaat",
                "--osc",
                "off",
                "--view-file",
                str(path),
                "-q",
            ]
        )
        == 0
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = rr.chunk.RrdReader(str(path))
    entities = {c.entity_path for c in reader.stream()}
    assert {"/world/leds", "/world/head", "/plots/sigma_mm"} <= entities, entities

"""Live tracking through the simulated controller: acquisition with no prior, the OSC stream read
by a separate subscriber process on loopback, faults at random points of a live track (no
sighting lost or duplicated, every fault a gap), record -> dataset -> replay."""

from __future__ import annotations

import json
import subprocess
import sys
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


def _reference_map_csv(directory: Path, seed: int) -> str:
    """The rig's truth-reference map (true map + 0.05 mm) as a CSV: these tests exercise the
    live loop, not the map (tests/test_live_chain.py tracks on a calibrated one)."""
    from hiball_graph.dataset import write_ceiling_csv

    pos, sig = motion_rig(seed, realtime=False).reference_map
    path = directory / f"reference_ceiling_sim{seed}.csv"
    write_ceiling_csv(path, np.arange(len(pos)), pos, sig)
    return str(path)


def _sweep(world, n: int):
    """One reading of every one of the n LEDs on all six sensors, at time 0: (LED, sensor,
    frame_readings)."""
    led, sensor = np.repeat(np.arange(n), 6), np.tile(np.arange(6), n)
    N = len(led)
    one = np.ones(N)
    raw = world.readings(
        Readout(led, sensor, one, one, 0 * one, np.arange(N), 0 * one, one, one < 0)
    )
    f = np.zeros(N, dtype=P.FRAME_DTYPE)
    f["dark1"], f["light"], f["dark2"] = raw[:, 0], raw[:, 1], raw[:, 2]
    return led, sensor, frame_readings(f)


@pytest.mark.parametrize("seed", [2, 5])
def test_acquisition_from_one_sweep(seed):
    """No prior pose: one reading of every LED on all six sensors finds the head."""
    rig = motion_rig(seed, realtime=False)
    w = rig.world
    n = rig.layout.n_leds
    led, sensor, fr = _sweep(w, n)
    ok = fr.valid & (np.abs(fr.u) <= 1) & (np.abs(fr.v) <= 1)
    found = acquire_pose(
        rig.user_head, rig.reference_map[0], led[ok], sensor[ok], np.column_stack([fr.u, fr.v])[ok]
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
                "--ceiling",
                _reference_map_csv(tmp_path, 2),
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
    # the command's own report against the rig's truth scores the same poses the same way
    # (float32 on the wire: 0.5 um)
    mine = summary["errors_vs_rig_truth"]
    kept = t >= t[0] + 0.5  # the meter's rule (settle 0.5 s after the first pose)
    e_kept = np.linalg.norm(xyz - p, axis=1)[kept]
    assert mine["poses"] == int(kept.sum())
    assert abs(mine["rms_pos_mm"] - 1e3 * np.sqrt(np.mean(e_kept**2))) < 2e-3
    sig = np.array([q[9:12] for q in poses])
    assert np.all(sig > 0) and np.all(sig < 0.01)
    assert {q[-1] for q in poses[:3]} & {1}  # the first poses are flagged initializing


def _live(faults, seconds, seed=3, method="scaat"):
    rig = motion_rig(seed, realtime=False, faults=faults)
    c = Controller(UsbTransport(rig.vid, rig.pid, backend=rig.backend), timeout_s=0.3)
    c.connect()
    pos, sig = rig.reference_map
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
    requested = c._tag - len(rig.reference_map[0])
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
                "--ceiling",
                _reference_map_csv(tmp_path, 4),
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
    # the measurements hold the map the user gave (nothing made from the truth); the truth
    # holds the reference map, labelled as such
    assert ds.read_file("ceiling") == Path(_reference_map_csv(tmp_path, 4)).read_bytes()
    tds = load_dataset(rec / "truth", expected_kind="truth")
    assert tds.has_file("reference_ceiling") and "reference" in tds.metadata["reference_ceiling"]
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
    # --realtime plays the recording at its own pace (device time per wall second <= 1, with
    # the pacing's 5 % slack); the same replay unpaced runs ahead of it (SCAAT on 1 s of a
    # 2,000/s recording needs a small part of a second even on a starved machine)
    factors = {}
    for name, extra in (("rt", ["--realtime"]), ("fast", [])):
        argv = ["track", "--replay", str(rec), *extra, "--duration", "1", "--osc", "off"]
        assert main([*argv, "--method", "scaat", "-o", str(tmp_path / name)]) == 0
        summary = json.loads((tmp_path / name / "summary.json").read_text())
        assert summary["device_span_s"] > 0.9
        factors[name] = summary["real_time_factor"]
    assert factors["rt"] <= 1.05
    assert factors["fast"] > 1.5 * factors["rt"], factors


def test_live_needs_a_map(tmp_path, capsys):
    """No simulator shortcut into the estimator: a device session without --ceiling is refused
    before anything starts, for track and record, simulated rig included."""
    assert main(["track", "--device", "sim:2", "--duration", "1"]) == 2
    assert "--ceiling MAP is required" in capsys.readouterr().err
    assert main(["record", "--device", "sim:2", "-o", str(tmp_path / "r"), "--duration", "1"]) == 2
    assert "--ceiling MAP is required" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_rig_under_a_scene():
    """--scene: the motion rig runs under the scene's true ceiling and head, with its layout and
    head model; the seed still draws the motion."""
    from hiball_graph.head import head_to_dict
    from hiball_graph.simulate.scene import load_scene

    scene = load_scene(Path(__file__).resolve().parents[1] / "datasets" / "demo")
    a, b = motion_rig(3, realtime=False, scene=scene), motion_rig(4, realtime=False, scene=scene)
    assert a.layout == scene.layout and np.array_equal(a.world.leds_true, scene.true_leds)
    assert head_to_dict(a.user_head) == head_to_dict(scene.user_head)
    assert np.array_equal(a.world.leds_true, b.world.leds_true)
    t = np.array([5.0, 8.0])
    assert not np.allclose(a.world.pose(t)[1], b.world.pose(t)[1])
    # the reference map is the scene's truth plus 0.05 mm, not another ceiling
    d = np.linalg.norm(a.reference_map[0] - scene.true_leds, axis=1)
    assert 2e-5 < np.sqrt(np.mean(d**2)) < 1.5e-4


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
                "--ceiling",
                _reference_map_csv(tmp_path, 2),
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


def test_pose_message_is_the_documented_osc_message():
    """The packed fast path gives the very bytes of the generic OSC encoder."""
    from hiball_graph.geometry import so3_exp
    from hiball_graph.osc import decode_message, encode_message
    from hiball_graph.tracking.common import PoseEstimate
    from hiball_graph.tracking.publish import POSE_ADDRESS, POSE_TYPES, pose_message, quaternion

    R = so3_exp(np.array([0.3, -0.2, 2.5]))
    e = PoseEstimate(
        12.5, R, np.array([1.0, 2.0, -1.5]), np.zeros(3), np.zeros(3), np.full(3, 2e-4),
        np.full(3, 3e-5), "tracking",
    )  # fmt: skip
    want = encode_message(
        POSE_ADDRESS, POSE_TYPES, 7, 12.5, 1.0, 2.0, -1.5, *quaternion(R), *([2e-4] * 3),
        *([3e-5] * 3), 5,
    )  # fmt: skip
    assert pose_message(7, e, 5) == want
    addr, args = decode_message(want)
    assert addr == POSE_ADDRESS and args[0] == 7 and args[-1] == 5


def test_ready_times_are_the_lower_envelope_of_the_clock_difference():
    """A frame read late is dated back to when it was ready: its device time plus the smallest
    host-minus-device difference seen (allowed to rise slowly: clock drift)."""
    from hiball_graph.device.controller import Frames
    from hiball_graph.tracking.sources import DeviceSourceOptions

    src = DeviceSource.__new__(DeviceSource)  # only the clock bookkeeping is exercised
    src.o, src._offset, src._offset_at = DeviceSourceOptions(), float("inf"), 0.0
    base = 1000.0  # host clock = device clock + 1000 s, plus 0.4 ms to the host when prompt
    t = np.arange(8) * 5e-4
    arrival = np.full(8, base + t[-1] + 4e-4)  # one read returned after all eight were ready
    f = Frames(np.zeros(8, P.FRAME_DTYPE), np.arange(8), t, arrival)
    ready = src._ready_times(f)
    assert np.allclose(ready, base + t + 4e-4)  # the last one came promptly: the envelope
    # later, a read 3 ms late: its frames are dated back, not to the read
    t2 = 1.0 + np.arange(4) * 5e-4
    f2 = Frames(np.zeros(4, P.FRAME_DTYPE), np.arange(4), t2, np.full(4, base + t2[-1] + 3.4e-3))
    ready2 = src._ready_times(f2)
    # dated back to within the drift allowance: 1e-4 s/s over the 1 s since the last read
    assert np.all(ready2 >= base + t2 + 4e-4 - 1e-9)
    assert np.all(ready2 <= base + t2 + 4e-4 + 1.01e-4)
    assert np.all(f2.arrival_s - ready2 > 2.8e-3)  # the 3 ms it waited unread (less 0.1 ms)


def test_predicted_poses(tmp_path):
    """--predict: a pose per read, flagged, published before the tracker has seen its frames,
    at most one per frame time, close to the truth; the tracker's poses are unchanged in kind
    (unflagged, increasing in time) and come as before."""
    from hiball_graph.tracking.live import FLAG_PREDICTED

    rig = motion_rig(3, realtime=False)
    c = Controller(UsbTransport(rig.vid, rig.pid, backend=rig.backend))
    c.connect()
    leds = LedMap(*rig.reference_map)
    src = DeviceSource(c, rig.user_head, leds, rig.layout)
    got = []

    class Keep:
        network = True

        def pose(self, seq, e, flags):
            got.append((seq, e.t, e.p.copy(), flags))

        def gap(self, g):
            pass

        def close(self):
            pass

    summary = run_live(
        make_tracker("scaat", rig.user_head, leds), src, [Keep()], [], 3.0, predict=True
    )
    c.close()
    assert [g[0] for g in got] == list(range(len(got)))  # one sequence over both kinds
    pred = [g for g in got if g[3] & FLAG_PREDICTED]
    est = [g for g in got if not g[3] & FLAG_PREDICTED]
    assert len(pred) == summary.predicted > 50 and len(est) == summary.poses  # one per read
    tp = np.array([g[1] for g in pred])
    assert np.all(np.diff(tp) > 0)  # at most one per frame time, in order
    te = np.array([g[1] for g in est])
    assert np.all(np.diff(te) > 0)
    _R, p_true = rig.world.pose(tp)
    err = np.linalg.norm(np.array([g[2] for g in pred]) - p_true, axis=1)[tp > tp[0] + 0.5]
    # extrapolated over <= a few ms of hand-held motion from a ~0.5 mm estimate
    assert np.sqrt(np.mean(err**2)) < 1.5e-3
    assert summary.latency_predicted["n"] == summary.predicted


def test_motion_rig_under_non_point_leds():
    """A scene whose LEDs are not points (k = 3 mm shared): every reading of the motion rig is
    the projection of the LED's apparent point from the lens at the reading's pose. One reading
    of every LED on every sensor at the held pose: the measured centroids sit on the apparent
    points (mean offset within 4 standard errors of 0 along the in-plane direction of k) and
    not on the physical ones (the offset k would make, ~100 sigma of that mean)."""
    import dataclasses

    from hiball_graph.head import VIEW_SENSOR, project
    from hiball_graph.simulate.led_emission import LedEmission, apparent_truth
    from hiball_graph.simulate.scene import load_scene

    scene = load_scene(Path(__file__).resolve().parents[1] / "datasets" / "demo")
    n = scene.layout.n_leds
    scene = dataclasses.replace(scene, emission=LedEmission(3e-3), led_k=np.full(n, 3e-3))
    w = motion_rig(3, realtime=False, scene=scene).world
    assert w.led_k is not None
    led, sensor, fr = _sweep(w, n)
    N = len(led)
    R, p = w.pose(np.zeros(N))
    lit = fr.valid
    # the view of each lit reading: the one whose apparent projection is nearest
    best = np.full(N, -1)
    err_a = np.full((N, 2), np.nan)
    err_p = np.full((N, 2), np.nan)
    for v in range(26):
        rows = np.flatnonzero(lit & (VIEW_SENSOR[v] == sensor))
        if not len(rows):
            continue
        lens = np.einsum("nij,j->ni", R[rows], w.model.view_centres[v]) + p[rows]
        a = apparent_truth(w.leds_true[led[rows]], lens, np.array([0.0, 0.0, -1.0]), 3e-3, 0.0)
        views = np.full(len(rows), v)
        ua = project(w.model, views, R[rows], p[rows], a).uv
        up = project(w.model, views, R[rows], p[rows], w.leds_true[led[rows]]).uv
        if w.distortion is not None:  # the scene's true head distorts what it measures
            ua, up = w.distortion.apply(views, ua), w.distortion.apply(views, up)
        meas = np.column_stack([fr.u[rows], fr.v[rows]])
        near = np.all(np.abs(ua) <= 1, axis=1) & (np.linalg.norm(meas - ua, axis=1) < 0.05)
        rows, ua, up, meas = rows[near], ua[near], up[near], meas[near]
        best[rows] = v
        err_a[rows], err_p[rows] = meas - ua, meas - up
    ok = best >= 0
    assert ok.sum() > 20
    shift = err_p[ok] - err_a[ok]  # ua - up: what k does on the sensor
    unit = shift / np.linalg.norm(shift, axis=1, keepdims=True)
    along_a = np.sum(err_a[ok] * unit, axis=1)
    along_p = np.sum(err_p[ok] * unit, axis=1)
    se = np.std(along_a) / np.sqrt(ok.sum())
    assert abs(np.mean(along_a)) < 4 * se
    assert np.mean(along_p) > 20 * se

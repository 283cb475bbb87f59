"""The tracking review: per-sighting decisions (untested never plotted), a loss and a
re-initialization after an occlusion, and the recording read back with rerun's reader."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hiball_graph.cli import main
from hiball_graph.simulate.trajectory import (
    TrajectoryOptions,
    simulate_trajectory,
    write_trajectory_datasets,
)
from hiball_graph.tracking.decisions import Reason


@pytest.fixture(scope="module")
def occluded(tmp_path_factory):
    """1.2 s of stream with no sighting from 0.5 s to 0.7 s (longer than the 0.1 s gap limit)."""
    root = tmp_path_factory.mktemp("occ")
    sim = simulate_trajectory(TrajectoryOptions(duration_s=1.2, seed=23, occlusion=(0.5, 0.2)))
    meas, _ = write_trajectory_datasets(sim, root / "sim")
    return root, meas


@pytest.mark.parametrize("method", ["scaat", "isam2"])
def test_track_review(occluded, method, tmp_path):
    import rerun as rr

    root, _meas = occluded
    out = tmp_path / "t"
    ref = root / "sim" / "truth" / "reference_ceiling.csv"
    argv = ["track", str(root / "sim"), "--ceiling", str(ref), "-o", str(out)]
    assert main([*argv, "--method", method, "-q"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    dec = summary["decisions"]
    kinds = [e["kind"] for e in dec["events"] if e["kind"] != "burst_refused"]
    assert kinds == ["initialized", "confirmed", "lost", "reinitialized", "confirmed"]
    lost = next(e for e in dec["events"] if e["kind"] == "lost")
    assert "gap" in lost["cause"] and 0.69 < lost["t"] < 0.75
    # two bursts of 30: each of their sightings used or refused by the burst's consensus
    assert dec["burst"] + dec["burst_outlier"] == 60  # (the gap sighting starts the 2nd)
    tested = sum(dec[k] for k in ("burst", "accepted", "gated", "invalid", "lost"))
    tested += dec["burst_outlier"] + dec["led_flagged"] + dec["reaccepted"]
    diag = summary["diagnosis"]
    assert diag["losses"] == 1 and not diag["map_does_not_fit"]
    # iSAM2 declares each of its two starts tracking no sooner than 0.1 s (confirm_after_s)
    wait = 0.2 if method == "isam2" else 0.0
    assert len(diag["no_track_periods_s"]) == 2 and 0.2 + wait < diag["no_track_s"] < 0.3 + wait
    rows_csv = (out / "decisions.csv").read_text().splitlines()
    assert len(rows_csv) == 1 + summary["sightings"] and rows_csv[0].startswith("t,view,led_id")
    poses = (out / "poses.csv").read_text().splitlines()
    status = [r.rsplit(",", 1)[1] for r in poses[1:]]
    assert status.count("lost") == 1 and status[0] == "initializing" and status[-1] == "tracking"

    reader = rr.chunk.RrdReader(str(out / "track.rrd"))
    assert len(reader.blueprints()) == 1
    rows: dict[str, int] = {}
    batches: dict[str, list] = {}
    for c in reader.stream():
        if not c.is_static:
            rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
        batches.setdefault(c.entity_path, []).append(c.to_record_batch())
    innovation = sum(n for e, n in rows.items() if e.startswith("/plots/innovation/view_"))
    assert innovation == tested  # only the tested sightings; the untested are not plotted as 0
    values = np.concatenate(
        [
            np.concatenate([np.array(x) for x in b.column("Scalars:scalars").to_pylist()])
            for e, bs in batches.items()
            if e.startswith("/plots/innovation/view_")
            for b in bs
            if "Scalars:scalars" in b.schema.names
        ]
    )
    assert np.all(np.isfinite(values)) and np.all(values > 0)
    rejected = dec["gated"] + dec["lost"] + dec["invalid"] + dec["burst_outlier"]
    assert rows.get("/plots/gated", 0) == rejected
    assert rows["/events"] == len(dec["events"])
    assert any(e.startswith("/stats/view/rms_whitened/view_") for e in rows)
    assert rows["/world/head"] > 100 and rows["/world/head_sigma"] == rows["/world/head"]
    assert "/world/trajectory/true" in batches and "/world/trajectory/estimated" in batches
    assert "/review/summary" in batches and "/world/events" in batches
    led = [b for b in batches["/world/leds"] if "Led:n_tested" in b.schema.names]
    assert "Led:n_flagged_not_used" in led[0].schema.names
    assert len(led) == 1
    led = led[0]
    assert sum(led.column("Led:n_tested").to_pylist()[0]) == tested


def test_decision_log_windows():
    from hiball_graph.tracking.decisions import DecisionLog

    log = DecisionLog(2)
    for k in range(10):  # grows past its capacity
        log.append(0.1 * k, k % 2, 7, 2.0 * (k % 3), int(Reason.ACCEPTED if k else Reason.WAITING))
    assert log.n == 10 and not log.tested[0] and np.isnan(log.whitened[0])
    tw, cnt, gated, rms = log.windowed(log.view, 2, 0.5)
    assert cnt.sum() == 9 and gated.sum() == 0 and len(tw) == 2
    d2 = 2.0 * (np.arange(1, 5) % 3)  # window 0 = sightings 0..4 (0 untested); view of k = k % 2
    m = np.arange(1, 5) % 2 == 1
    np.testing.assert_allclose(rms[0, 1], np.sqrt(d2[m].mean() / 2))
    r = log.record(3)
    assert (
        r.tested and r.accepted and r.whitened == pytest.approx(0.0) and "accepted" in r.reason_text
    )


def test_live_observer_logs_each_tested_sighting_once(occluded, tmp_path):
    """What ``--spawn``/``--connect`` stream: the observer called every 200 sightings logs
    each tested sighting exactly once, as the final recording does."""
    import rerun as rr

    from hiball_graph.dataset import load_dataset
    from hiball_graph.inputs import read_map
    from hiball_graph.tracking.common import LedMap, iter_sightings
    from hiball_graph.tracking.pipeline import make_tracker
    from hiball_graph.tracking.runner import run_tracker
    from hiball_graph.viz.recording import Recording
    from hiball_graph.viz.tracking import TrackRecorder, tracking_blueprint

    _, meas = occluded
    ds = load_dataset(meas)
    tab = ds.table("trajectory_sightings")
    ids, xyz, sig = read_map(meas.parent / "truth" / "reference_ceiling.csv")
    leds = LedMap.from_ids(ids, xyz, sig)
    from hiball_graph.head import load_head

    tracker = make_tracker("scaat", load_head(meas / "head.json"), leds)
    uv = np.column_stack([tab["u"], tab["v"]])
    calls = []
    with Recording("hiball-track", tracking_blueprint()) as recording:
        rec = TrackRecorder(recording)
        rec.start(leds.positions)

        def observe(run):
            calls.append(len(run.t_sighting))
            rec.observe(run)

        run = run_tracker(
            tracker,
            iter_sightings(tab["t"], tab["led_id"], tab["view"], uv, tab["sigma"]),
            total=len(uv),
            decisions=True,
            observer=observe,
            observe_every=200,
        )
        rec.finish(run, leds.positions)
        path = recording.save(tmp_path / "t.rrd")
    assert calls[:3] == [200, 400, 600] and calls[-1] == len(uv)
    n = 0
    for c in rr.chunk.RrdReader(str(path)).stream():
        if c.entity_path.startswith("/plots/innovation/view_") and not c.is_static:
            n += c.num_rows
    assert n == int(run.decisions.tested.sum())

"""End-to-end: simulated trajectory datasets on disk -> ``hiball track`` -> outputs."""

from __future__ import annotations

import json

import numpy as np

from hiball_graph.cli import main
from hiball_graph.simulate.trajectory import (
    TrajectoryOptions,
    simulate_trajectory,
    write_trajectory_datasets,
)


def test_track_command_writes_poses_summary_plots_and_rrd(tmp_path):
    sim = simulate_trajectory(TrajectoryOptions(duration_s=1.0, seed=21))
    meas, truth = write_trajectory_datasets(sim, tmp_path / "sim")
    # the truth-noise map is a benchmark reference in the truth, never part of the measurements
    assert (meas / "head.json").exists() and not (meas / "ceiling.csv").exists()
    ref = truth / "reference_ceiling.csv"
    for method in ("isam2", "scaat"):
        out = tmp_path / f"track_{method}"
        rc = main(
            [
                "track",
                str(tmp_path / "sim"),
                "--ceiling",
                str(ref),
                "--method",
                method,
                "-o",
                str(out),
            ]
        )
        assert rc == 0
        summary = json.loads((out / "summary.json").read_text())
        assert summary["truth"] is not None  # found beside the measurements
        e = summary["errors_vs_truth"]
        assert e["rms_pos_mm"] < 2.0 and e["rms_rot_deg"] < 0.08
        assert summary["latency"]["p50_ms"] > 0 and summary["sightings"] == len(sim.stream)
        lines = (out / "poses.csv").read_text().splitlines()
        assert lines[0].startswith("t,x,y,z,qw,qx,qy,qz,sigma_x_m")
        row = np.array(lines[-1].split(",")[:8], dtype=float)
        assert abs(np.linalg.norm(row[4:8]) - 1.0) < 1e-9
        for name in ("errors.png", "latency.png", "track.rrd"):
            assert (out / name).stat().st_size > 1000


def test_track_command_refine_map_writes_the_change_log(tmp_path):
    """Both methods: an LED with a large map sigma is re-estimated; its change is logged and the
    refined map written; per-LED counts and per-sighting decisions are written."""
    from hiball_graph.dataset import write_ceiling_csv

    sim = simulate_trajectory(TrajectoryOptions(duration_s=0.6, seed=22))
    _meas, _truth = write_trajectory_datasets(sim, tmp_path / "sim")
    pos, sig = sim.reference_map.copy(), sim.reference_sigma.copy()
    j = int(np.bincount(sim.stream.led_id).argmax())
    pos[j, 0] += 0.002
    sig[j] = 0.002
    write_ceiling_csv(tmp_path / "map.csv", np.arange(len(pos)), pos, sig)
    ca = ["--motion-model", "ca"]  # the constant-acceleration states refine the map too
    for method, extra in (("isam2", []), ("scaat", []), ("isam2", ca)):
        out = tmp_path / f"track_refine_{method}{len(extra)}"
        args = ["track", str(tmp_path / "sim"), "--ceiling", str(tmp_path / "map.csv"), *extra]
        assert main([*args, "--method", method, "-o", str(out), "--refine-map", "--no-rrd"]) == 0
        lines = (out / "map_changes.csv").read_text().splitlines()
        assert lines[0].startswith("t,led_id,x_before") and lines[0].endswith("n_sightings,kind")
        assert len(lines) == 2 and int(lines[1].split(",")[1]) == j
        assert lines[1].split(",")[-1] in ("reestimated", "unfinished")
        summary = json.loads((out / "summary.json").read_text())
        assert summary["map_refinement"]["changes"] == 1
        if method == "isam2":
            assert summary["options"]["motion_model"] == ("ca" if extra else "cv")
        assert (out / "ceiling_refined.csv").stat().st_size > 1000
        leds = (out / "leds.csv").read_text().splitlines()
        assert len(leds) == 1 + len(pos) and leds[0].startswith("led_id,sightings,tested")
        assert int(leds[1 + j].split(",")[1]) == int(np.sum(sim.stream.led_id == j))


def test_track_command_says_the_map_does_not_fit(tmp_path, capsys):
    """A map 10 mm off per LED (another ceiling, as in a mismatched calibration): most sightings
    are rejected; the command says why, exits 1 and writes everything."""
    from hiball_graph.dataset import write_ceiling_csv

    sim = simulate_trajectory(TrajectoryOptions(duration_s=0.4, seed=24))
    write_trajectory_datasets(sim, tmp_path / "sim")
    rng = np.random.default_rng(0)
    wrong = sim.reference_map + rng.normal(0.0, 0.01, sim.reference_map.shape)
    write_ceiling_csv(tmp_path / "map.csv", np.arange(len(wrong)), wrong, sim.reference_sigma)
    out = tmp_path / "t"
    args = ["track", str(tmp_path / "sim"), "--ceiling", str(tmp_path / "map.csv"), "-o", str(out)]
    assert main([*args, "--method", "scaat", "--no-rrd"]) == 1
    captured = capsys.readouterr()
    assert "the map does not fit" in captured.out and "not usable" in captured.err
    diag = json.loads((out / "summary.json").read_text())["diagnosis"]
    assert diag["map_does_not_fit"]
    assert diag["bursts_refused"] >= 10 or diag["median_whitened_ratio"] > 3

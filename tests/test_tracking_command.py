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


def test_track_command_refine_map_writes_the_change_log(tmp_path, capsys):
    sim = simulate_trajectory(TrajectoryOptions(duration_s=0.6, seed=22))
    _meas, truth = write_trajectory_datasets(sim, tmp_path / "sim")
    ref = truth / "reference_ceiling.csv"
    out = tmp_path / "track_refine"
    args = ["track", str(tmp_path / "sim"), "--ceiling", str(ref), "-o", str(out)]
    assert main([*args, "--refine-map", "--no-rrd"]) == 0
    lines = (out / "map_changes.csv").read_text().splitlines()
    assert lines[0].startswith("t,led_id,x_before") and len(lines) > 10
    row = lines[1].split(",")
    assert 0 <= int(row[1]) < len(sim.reference_map) and int(row[-1]) >= 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["map_refinement"]["changes"] == len(lines) - 1
    assert (out / "ceiling_refined.csv").stat().st_size > 1000
    # SCAAT has its own auto-calibration: the iSAM2 option is refused there
    rc = main([*args[:-2], "--method", "scaat", "--refine-map", "-o", str(tmp_path / "x")])
    assert rc != 0 and "iSAM2 option" in capsys.readouterr().err

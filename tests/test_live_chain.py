"""The live chain end to end through the simulated device (slow): a campaign captured through
the controller under a scene (datasets/demo's world), calibrated, then tracked live through the
controller on the calibrated map and on the truth-reference map of the same world; the cost of
the map must be small (tools/bench_live_chain.py, whose code this runs at reduced sizes)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location(
        "bench_live_chain", ROOT / "tools" / "bench_live_chain.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_capture_calibrate_track_live_through_the_device(tmp_path):
    res = _bench().run_chain(
        tmp_path,
        scene=str(ROOT / "datasets" / "demo"),
        capture_seed=61,
        track_seeds=(62,),
        duration_s=8.0,
        positions=22,
        readings=30,
        methods=("isam2",),
    )
    m = res["calibration"]["map_vs_truth"]
    # 30 readings a sighting: LED sigmas ~0.05-0.1 mm; the frame (bar scale, ceiling frame)
    # adds a little; anything near a millimetre would be a broken chain
    assert res["calibration"]["grade"] in ("A", "B") and m["raw_rms_mm"] < 0.25, m
    (row,) = res["tracks"]
    cal, ref = row["calibrated"], row["reference"]
    assert cal["poses"] > 1500 and ref["poses"] > 1500
    # iSAM2 at 2,000 sightings/s tracks to ~0.45 mm RMS on a good map (docs/tracking.md)
    assert ref["rms_pos_mm"] < 0.8 and cal["rms_pos_mm"] < 0.8
    # the cost of the map: the calibrated map's errors are ~0.1 mm against a 0.45 mm track; the
    # closed loop chooses different LEDs on each map (run-to-run ~1 %): 15 % is a broken map
    assert row["cost_of_the_map"] < 1.15, row


@pytest.mark.slow
def test_make_live_script(tmp_path):
    """tools/live.sh (what `make live` runs) as a newcomer would: no map yet, so it calibrates
    datasets/demo, then tracks the same world live on that map and reports against the truth."""
    import json
    import os
    import subprocess

    env = {
        **os.environ,
        "LIVE_OUT": str(tmp_path / "live"),
        "DEMO_OUT": str(tmp_path / "no-demo"),  # no `make demo` output to reuse
        "PATH": f"{ROOT / '.venv' / 'bin'}:{os.environ.get('PATH', '')}",
    }
    r = subprocess.run(
        ["bash", str(ROOT / "tools" / "live.sh"), "3", "--sim-clock", "virtual", "--osc", "off"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "calibrate the map of datasets/demo" in r.stdout
    summary = json.loads((tmp_path / "live" / "track" / "summary.json").read_text())
    assert summary["ceiling"] == str(tmp_path / "live" / "calibration" / "ceiling.csv")
    assert summary["scene"].endswith("datasets/demo")
    assert summary["errors_vs_rig_truth"]["rms_pos_mm"] < 1.0
    # a second run reuses a map hiball calibrated from datasets/demo
    env["DEMO_OUT"] = str(tmp_path / "live")
    r = subprocess.run(
        ["bash", str(ROOT / "tools" / "live.sh"), "2", "--sim-clock", "virtual", "--osc", "off"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0 and "calibrated from datasets/demo by" in r.stdout, r.stdout

"""``hiball simulate goniometer`` + ``hiball intrinsics``: datasets, head model, report files."""

from __future__ import annotations

import json

import numpy as np

from hiball_graph import head as hd
from hiball_graph.cli import main
from hiball_graph.dataset import load_dataset


def test_simulate_and_calibrate_end_to_end(tmp_path, capsys):
    out = tmp_path / "gonio"
    assert main(["simulate", "goniometer", "-o", str(out), "--step-deg", "0.6", "--seed", "3"]) == 0
    meas = load_dataset(out / "measurements", expected_kind="goniometer")
    truth = load_dataset(out / "truth", expected_kind="truth")
    assert truth.measurement_dataset_id == meas.dataset_id
    assert not meas.has_file("head_truth") and "axis_offset_m" not in json.dumps(meas.metadata)
    g = meas.table("goniometer")
    assert set(np.unique(g["led_distance_m"])) == {0.6, 1.0, 1.4}
    assert np.all(np.bincount(g["view"], minlength=26) > 100)
    rep = tmp_path / "rep"
    assert main(["intrinsics", str(out), "-o", str(rep), "--no-compare"]) == 0
    head = hd.load_head(rep / "head.json")
    assert head.model == "revised" and len(head.tables) == 78
    summary = json.loads((rep / "summary.json").read_text())
    assert abs(summary["truth"]["axis_offset_error_m"]) < 20e-6
    assert summary["truth"]["lens_centre_error_max_m"] < 20e-6
    for name in ("report.md", "residuals_no_tables.png", "residuals_tables.png", "intrinsics.rrd"):
        assert (rep / name).stat().st_size > 1000
    assert "with tables" in (rep / "report.md").read_text()
    assert "intrinsics (revised+axis)" in capsys.readouterr().out

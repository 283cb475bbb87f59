"""End to end through the command line (slow): non-point LEDs and a changed head simulated,
``hiball calibrate --led-model shared --refine-head`` (report sections, the figure, the map's k
columns, the refined head.json), then ``hiball validate`` with that map and ``--head`` the
refined head, ``hiball track`` on a stream of the same LEDs with that map, and a head that is
not a revised model refused before any work."""

from __future__ import annotations

import json

import pytest

from hiball_graph.cli import main
from hiball_graph.dataset import read_ceiling_coefficients
from hiball_graph.head import load_head

SMALL = ["--rows", "14", "--strips", "4"]


@pytest.mark.slow
def test_non_point_leds_and_refined_head_through_the_commands(tmp_path, capsys):
    from hiball_graph.head import nominal_head, save_head

    save_head(nominal_head(), tmp_path / "before.json")  # the head before it changed
    k = ["--led-k", "0.0015"]
    change = ["--head-change", "5e-5", "5e-4", "--head-change-seed", "7"]
    change += ["--head", str(tmp_path / "before.json")]
    camp, val, cal = tmp_path / "camp", tmp_path / "val", tmp_path / "cal"
    assert (
        main(
            [
                "simulate",
                "campaign",
                "-o",
                str(camp),
                *SMALL,
                "--positions",
                "14",
                "--seed",
                "41",
                *k,
                *change,
                "-q",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "simulate",
                "validation",
                "-o",
                str(val),
                *SMALL,
                "--poses",
                "40",
                "--seed",
                "41",
                *k,
                *change,
                "-q",
            ]
        )
        == 0
    )
    rc = main(
        ["calibrate", str(camp), "-o", str(cal), "--led-model", "shared", "--refine-head", "-q"]
    )
    assert rc == 0
    report = json.loads((cal / "report.json").read_text())
    lm, hr = report["led_model"], report["head_refinement"]
    assert lm["model"] == "shared" and lm["likelihood_ratio"]["fires"]
    assert abs(lm["coefficients"]["median_mm"] - 1.5) < 4 * lm["coefficients"]["sigma_median_mm"]
    assert hr["head_changed"] and len(hr["parameters"]) == 166
    assert (cal / "led_model_residuals.png").stat().st_size > 1000
    assert (cal / "calibration.rrd").stat().st_size > 1000
    ids, kk, sk = read_ceiling_coefficients(cal / "ceiling.csv")
    assert len(ids) == 14 * 32 and (sk > 0).all() and (kk == kk[0]).all()  # one shared k
    head = load_head(cal / "head.json")
    assert (
        "refined" in head.description
        and head.tables == load_head(camp / "measurements" / "head.json").tables
    )
    capsys.readouterr()
    assert (
        main(
            [
                "validate",
                str(val),
                "--ceiling",
                str(cal / "ceiling.csv"),
                "--head",
                str(cal / "head.json"),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "non-point (map coefficients k" in out and str(cal / "head.json") in out
    traj = tmp_path / "traj"
    assert (
        main(
            [
                "simulate",
                "trajectory",
                "-o",
                str(traj),
                *SMALL,
                "--duration",
                "2",
                "--seed",
                "41",
                *k,
                "-q",
            ]
        )
        == 0
    )
    track = tmp_path / "track"
    rc = main(
        [
            "track",
            str(traj),
            "--ceiling",
            str(cal / "ceiling.csv"),
            "-o",
            str(track),
            "--no-rrd",
            "-q",
        ]
    )
    assert rc == 0


def test_refine_head_refuses_a_head_that_is_not_a_revised_model(tmp_path, capsys):
    from hiball_graph.head import HeadModel, nominal_head, save_head

    h = nominal_head()
    unc = HeadModel(
        h.lens_centres,
        h.sensor_rotations,
        h.alpha,
        h.alpha,
        h.gamma,
        h.u0,
        h.v0,
        h.roll + 1e-3,
        model="unc",
    )
    save_head(unc, tmp_path / "unc.json")
    from pathlib import Path

    camp = Path(__file__).resolve().parents[1] / "datasets" / "demo"
    rc = main(
        [
            "calibrate",
            str(camp),
            "-o",
            str(tmp_path / "cal"),
            "--refine-head",
            "--head",
            str(tmp_path / "unc.json"),
            "-q",
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err
    assert "unc.json" in err and "revised" in err
    assert not (tmp_path / "cal").exists()

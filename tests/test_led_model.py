"""Non-point LEDs (docs/led_model.md): the simulator's truth against the estimators' model and
the trackers' kernel, the map's k, sk columns, and on a small simulated campaign with k = 1.5 mm:
the score test at the point fit, the shared model (k within its sigma, the likelihood ratio
fires, the residuals are white again), validation with the map's coefficients. Point LEDs: the
score test does not fire (one seed here; the false-alarm rate over seeds is measured by
tools/bench_beyond.py and stated in docs/led_model.md)."""

from __future__ import annotations

import numpy as np
import pytest
from sim_campaigns import SMALL, campaign_data, validation_errors

from hiball_graph import kernels
from hiball_graph.calibration.solve import CalibrationOptions, calibrate
from hiball_graph.dataset import read_ceiling_coefficients, read_ceiling_csv, write_ceiling_csv
from hiball_graph.emission import apparent_points
from hiball_graph.geometry import quat_from_rotation, so3_exp
from hiball_graph.head import nominal_head
from hiball_graph.simulate.led_emission import LedEmission, apparent_truth
from hiball_graph.simulate.static import StaticOptions, simulate_static

K_TRUE = 1.5e-3


def test_truth_model_and_tracker_kernel_equal_the_estimators_model():
    rng = np.random.default_rng(0)
    p = rng.normal(0, 1, (20, 3))
    lens = p + np.column_stack([rng.normal(0, 0.6, (20, 2)), -rng.uniform(1, 2, 20)])
    k = rng.normal(0, 2e-3, 20)
    axis = np.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(
        apparent_truth(p, lens, axis, k, 0.0), apparent_points(p, k, lens).a, atol=1e-15
    )
    # the axis term moves the point along the axis only, by kn (1 - cos), 0 head-on
    a = apparent_truth(p, lens, axis, 0.0, 1e-3)
    d = (lens - p) / np.linalg.norm(lens - p, axis=1, keepdims=True)
    np.testing.assert_allclose(a - p, np.outer(1e-3 * (1 + d[:, 2]), axis), atol=1e-15)
    head = nominal_head()
    views = kernels.ViewConstants(head)
    R = so3_exp(np.array([0.1, -0.2, 0.3]))
    x = [0.2, -0.1, -1.4]
    q = tuple(quat_from_rotation(R))
    for v in (0, 7, 20):
        c = R @ head.view_centres[v] + np.array(x)
        ref = apparent_points(p[:1], k[:1], c[None]).a[0]
        got = kernels.apparent_one(views, v, q, x, p[0].tolist(), float(k[0]))
        np.testing.assert_allclose(got, ref, atol=1e-14)


def test_map_file_carries_the_coefficients(tmp_path):
    ids = np.array([2, 0, 1])
    xyz = np.arange(9.0).reshape(3, 3)
    k = np.array([1e-3, -2e-3, 0.0])
    write_ceiling_csv(tmp_path / "m.csv", ids, xyz, np.full((3, 3), 1e-4), k, np.full(3, 1e-5))
    i, p, s = read_ceiling_csv(tmp_path / "m.csv")
    assert np.array_equal(i, ids) and np.array_equal(p, xyz) and s is not None
    i2, k2, sk = read_ceiling_coefficients(tmp_path / "m.csv")
    assert np.array_equal(i2, ids) and np.array_equal(k2, k) and np.all(sk == 1e-5)
    write_ceiling_csv(tmp_path / "p.csv", ids, xyz)
    assert read_ceiling_coefficients(tmp_path / "p.csv") is None
    with pytest.raises(ValueError, match="go together"):
        write_ceiling_csv(tmp_path / "x.csv", ids, xyz, None, k, None)


@pytest.fixture(scope="module")
def nonpoint():
    emission = LedEmission(K_TRUE)
    opts = {"layout": SMALL, "n_bar_positions": 14, "seed": 21, "emission": emission}
    sim = simulate_static(StaticOptions(**opts))
    val = simulate_static(StaticOptions(kind="validation", n_random_poses=60, **opts))
    data = campaign_data(sim)
    point = calibrate(data)
    shared = calibrate(data, CalibrationOptions(led_model="shared"))
    return sim, val, point, shared


def test_score_test_at_the_point_fit_sees_the_coefficient(nonpoint):
    _, _, point, _ = nonpoint
    score = point.led_tests["score"]
    assert score.fires and score.z > 5
    assert abs(score.k_m - K_TRUE) < 4 * score.sigma_m
    assert point.led_tests["likelihood_ratio"] is None  # no non-point fit to compare


def test_shared_model_recovers_k_and_the_likelihood_ratio_fires(nonpoint):
    _, _, point, shared = nonpoint
    k, sk = shared.led_k[0], shared.led_k_sigma[0]
    assert np.all(shared.led_k == k) and abs(k - K_TRUE) < 3 * sk
    lr = shared.led_tests["likelihood_ratio"]
    assert lr.fires and lr.dof == 1 and lr.statistic > 25
    # the whitened residuals are as consistent as with point LEDs that are points
    assert abs(shared.summary.whitened_rms - 1.0) < 0.15
    assert point.summary.whitened_rms > shared.summary.whitened_rms


def test_validation_with_the_maps_coefficients(nonpoint):
    sim, val, point, shared = nonpoint
    head = sim.head_model
    rms0, _ = validation_errors(val, head, point.leds, point.led_sigma_shape)
    rms1, _ = validation_errors(val, head, shared.leds, shared.led_sigma_shape, shared.led_k)
    # measured: 0.74 mm without the model, 0.17 mm with it (the small map's frame is weak)
    assert rms1 < 0.5 * rms0


def test_point_leds_score_test_does_not_fire():
    sim = simulate_static(StaticOptions(layout=SMALL, n_bar_positions=14, seed=22))
    score = calibrate(campaign_data(sim)).led_tests["score"]
    assert not score.fires and abs(score.z) < 3.3


def test_model_selection_keeps_points_without_evidence(nonpoint):
    """Point LEDs with --led-model shared: the likelihood ratio does not fire, so the map is
    the point calibration itself (bit for bit), with the fitted k and its test reported; with
    the model kept on purpose the map carries the fitted k. Non-point LEDs keep the model."""
    from hiball_graph.calibration.model_report import led_model_fields, led_model_lines

    sim = simulate_static(StaticOptions(layout=SMALL, n_bar_positions=14, seed=22))
    data = campaign_data(sim)
    point = calibrate(data)
    chosen = calibrate(data, CalibrationOptions(led_model="shared"))
    kept = calibrate(data, CalibrationOptions(led_model="shared", led_model_select=False))
    sel = chosen.led_selection
    assert sel.selected == "point" and not sel.kept and not sel.test.fires
    assert chosen.led_k is None and chosen.options.led_model == "shared"
    assert np.array_equal(chosen.leds, point.leds) and np.array_equal(chosen.t, point.t)
    assert kept.led_selection is None and kept.led_k is not None
    assert sel.k_median_m == pytest.approx(kept.led_k[0], abs=1e-12)
    assert abs(sel.k_median_m) < 4 * sel.k_sigma_m
    assert chosen.led_tests["likelihood_ratio"].statistic == sel.test.statistic
    fields = led_model_fields(chosen)
    assert fields["selection"]["selected"] == "point" and "coefficients" not in fields
    assert any("not kept" in line for line in led_model_lines(fields))
    _, _, _, shared = nonpoint
    assert shared.led_selection.kept and shared.led_k is not None


@pytest.mark.parametrize("method", ["scaat", pytest.param("isam2", marks=pytest.mark.slow)])
def test_trackers_use_the_maps_coefficients(method):
    """A 2 s stream of a moving head under LEDs with k = 2 mm: with the map's coefficients
    (what a non-point calibration writes) both trackers are as accurate as on point LEDs
    (documented 0.45-0.48 mm RMS); without them they are not."""
    from hiball_graph.simulate.trajectory import TrajectoryOptions, simulate_trajectory
    from hiball_graph.tracking.common import LedMap, iter_sightings
    from hiball_graph.tracking.evaluate import TruthTrajectory, pose_errors
    from hiball_graph.tracking.isam2 import Isam2Options, Isam2Tracker
    from hiball_graph.tracking.runner import run_tracker
    from hiball_graph.tracking.scaat import ScaatOptions, ScaatTracker

    sim = simulate_trajectory(
        TrajectoryOptions(duration_s=2.0, seed=14, emission=LedEmission(2e-3))
    )
    assert sim.reference_k is not None
    R, p, v, _ = sim.truth_samples()
    truth = TruthTrajectory(sim.truth_t, R, p, v)
    s = sim.stream
    rms = {}
    for label, k in (("model", sim.reference_k), ("points", None)):
        leds = LedMap(sim.reference_map, sim.reference_sigma, k)
        if method == "scaat":
            tracker = ScaatTracker(sim.head_model, leds, ScaatOptions())
        else:
            tracker = Isam2Tracker(sim.head_model, leds, Isam2Options())
        run = run_tracker(tracker, iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma))
        ep, _ = pose_errors(truth, run.t, run.R, run.p)
        late = run.t > 0.5
        rms[label] = float(np.sqrt(np.nanmean(ep[late] ** 2)))
    assert rms["model"] < 0.6e-3 < rms["points"]


def test_a_scene_carries_the_leds_coefficients(tmp_path, capsys):
    """A validation set and a trajectory simulated in the scene of a non-point campaign see the
    same per-LED k (not drawn again from their own seeds) and record them; asking for --led-k
    again in that scene is refused (exit 2)."""
    import json

    from hiball_graph.cli import main
    from hiball_graph.simulate.scene import load_scene

    small = ["--rows", "14", "--strips", "4"]
    camp, val, traj = tmp_path / "camp", tmp_path / "val", tmp_path / "traj"
    k = ["--led-k", "0.001", "--led-k-spread", "0.0002"]
    args = ["simulate", "campaign", "-o", str(camp), *small, "--positions", "14", *k, "-q"]
    assert main(args) == 0
    scene = load_scene(camp)
    assert scene.emission.k_m == 1e-3 and scene.led_k.shape == (448,)
    assert np.std(scene.led_k) > 5e-5  # the spread was drawn
    args = ["simulate", "validation", "-o", str(val), "--scene", str(camp), "--poses", "5"]
    assert main([*args, "--seed", "9", "-q"]) == 0
    meta = json.loads((val / "truth" / "manifest.json").read_text())["metadata"]
    np.testing.assert_array_equal(meta["led_emission"]["per_led_k_m"], scene.led_k)
    args = ["simulate", "trajectory", "-o", str(traj), "--scene", str(camp), "--duration", "0.2"]
    assert main([*args, "--seed", "9", "-q"]) == 0
    meta = json.loads((traj / "truth" / "manifest.json").read_text())["metadata"]
    np.testing.assert_array_equal(meta["led_emission"]["per_led_k_m"], scene.led_k)
    capsys.readouterr()
    bad = ["simulate", "validation", "-o", str(tmp_path / "v2"), "--scene", str(camp), *k, "-q"]
    assert main(bad) == 2
    assert "not points already" in capsys.readouterr().err
    assert not (tmp_path / "v2").exists()

"""Ceiling calibration on small synthetic scenes: truth recovery, covariance consistency,
rejection, solvers, constrained bar, covariance methods and frame propagation."""

from __future__ import annotations

import dataclasses
import itertools

import gtsam
import numpy as np
import pytest
from test_calibration_scene import make_scene

from hiball_graph.bar import bar_metric
from hiball_graph.calibration import covariance as C
from hiball_graph.calibration import graph as G
from hiball_graph.calibration.evaluation import compare_to_truth, rigid_fit
from hiball_graph.calibration.frame import ceiling_frame_covariance
from hiball_graph.calibration.solve import CalibrationOptions, calibrate
from hiball_graph.ceiling import express_in_ceiling_frame
from hiball_graph.keys import L, key_in_message


@pytest.fixture(scope="module")
def noisy():
    scene = make_scene(seed=12)
    return scene, calibrate(scene.data)


@pytest.fixture(scope="module")
def noisy_thesis(noisy):
    scene, _ = noisy
    return scene, calibrate(scene.data, CalibrationOptions(frame="thesis", predict_poses=0))


def test_noise_free_recovers_truth():
    """No noise and exact initial poses (their priors centred on the truth): every factor but the
    LED priors (at the nominal map, 4 mm off) is zero at the truth. Sightings of LEDs seen from a
    single pose are dropped (their depth is held by the prior alone) and the LED priors loosened
    to 100 m, so their pull on the optimum, ~(sighting sigma / prior sigma)² of their offset, is
    ~1e-13 m on the LEDs and ~1e-10 m on the weakest pose (measured): the map, the bar's scale
    and the poses come back to 1e-9."""
    scene = make_scene(seed=3, noise=False, pose_error=(0.0, 0.0))
    d = scene.data
    pairs = np.unique(np.stack([d.led_id, d.pose_index], axis=1), axis=0)
    keep = np.bincount(pairs[:, 0], minlength=d.n_leds)[d.led_id] >= 2
    d = dataclasses.replace(
        d,
        pose_index=d.pose_index[keep],
        led_id=d.led_id[keep],
        view=d.view[keep],
        uv=d.uv[keep],
        sigma=d.sigma[keep],
        sighting_ids=d.sighting_ids[keep],
    )
    r = calibrate(d, CalibrationOptions(led_prior_sigma_m=100.0, flag_sigma_m=1e3))
    assert r.summary.usable and r.summary.n_removed == 0
    seen = r.led_seen
    assert seen.sum() > 200
    # the ceiling frame is fixed by LEDs 0, first row and column, some of them unseen here (at
    # their nominal positions): compare in the truth's frame by the best rigid fit of the map
    R, t = rigid_fit(r.leds[seen], scene.true_leds[seen])
    np.testing.assert_allclose(r.leds[seen] @ R.T + t, scene.true_leds[seen], rtol=0, atol=1e-9)
    np.testing.assert_allclose(r.t @ R.T + t, scene.true_t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(R @ r.R, scene.true_R, rtol=0, atol=1e-9)
    assert abs(r.scale - 1.0) < 1e-9 and r.summary.bar_max_m < 1e-9
    assert r.summary.whitened_rms < 1e-6


def test_noisy_errors_consistent_with_shape_covariance(noisy):
    """The solver's covariance, tested with bar="off": with the free bar the map is multiplied
    by the bar's scale eta, whose error is ONE draw common to every LED (a rank-1 mode that
    dominates x and y at the map's edges), so the mean Mahalanobis of one scene is no longer an
    average of ~230 nearly independent terms; the free-bar case is checked below and in
    test_consistency_second_seed / test_bar_scale_sigma_is_consistent."""
    scene, free = noisy
    free_sh = compare_to_truth(free, scene.data, {"leds": scene.true_leds})["leds_shape"]
    assert free_sh["fraction_inside_3sigma_per_axis"] >= 0.97
    assert free_sh["mean_mahalanobis_sq"] < 4.5  # not optimistic
    r = calibrate(scene.data, CalibrationOptions(bar="off"))
    assert r.summary.usable, r.summary.reasons
    cmp = compare_to_truth(r, scene.data, {"leds": scene.true_leds})
    sh = cmp["leds_shape"]
    # Gaussian: 99.73 % inside 3 sigma; ~230 correlated LEDs: allow 97 %
    assert sh["fraction_inside_3sigma_per_axis"] >= 0.97
    # E[e^T S^-1 e] = 3 for a right covariance; sampling spread of the mean of ~230 is ~0.2
    assert 2.0 < sh["mean_mahalanobis_sq"] < 4.5
    # the calibration improves on the nominal map (4 mm install error) by an order of magnitude
    assert sh["rms_mm"] < 0.2 * cmp["leds_ceiling_frame"]["nominal_rms_mm"]


def test_led_zero_is_the_origin_with_zero_covariance_in_the_thesis_frame(noisy_thesis):
    _, r = noisy_thesis
    np.testing.assert_allclose(r.leds[0], 0.0, atol=1e-12)
    assert np.max(np.abs(r.led_cov[0])) < 1e-14


def test_nominal_frame_is_the_fit_onto_the_nominal_map(noisy, noisy_thesis):
    """The default frame: the map's rigid fit onto the nominal map leaves no rigid motion; LED 0
    has a real sigma there, and the frame is fixed by all LEDs: the LEDs' world-frame sigmas are
    below the thesis frame's (LED 0, first row and column)."""
    scene, r = noisy
    from hiball_graph.ceiling import nominal_fit_frame

    R, t = nominal_fit_frame(r.leds, scene.data.nominal_leds)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t, 0.0, atol=1e-12)
    assert np.all(r.led_sigma[0] > 0.5 * r.led_sigma_shape[0])
    thesis = noisy_thesis[1]
    seen = r.led_seen
    assert np.all(np.median(r.led_sigma[seen], 0) < np.median(thesis.led_sigma[seen], 0))


def test_cost_decreases_and_history_recorded(noisy):
    """Pass 0 is robust (Cauchy: large residuals cost ~log, so the drop is smaller than a plain
    pass's), pass 1 plain from its solution."""
    _, r = noisy
    for p, factor in ((0, 20), (1, 1)):
        costs = [h.error for h in r.history if h.solve_pass == p]
        assert len(costs) >= 2 and costs[0] >= factor * costs[-1]
        assert all(b <= a * (1 + 1e-12) for a, b in itertools.pairwise(costs))
    assert r.summary.final_error <= r.summary.initial_error


@pytest.mark.parametrize("robust", ["none", "huber"])
def test_outliers_rejected_and_listed(robust):
    scene = make_scene(seed=5, outliers=4)
    r = calibrate(scene.data, CalibrationOptions(robust=robust, covariance="none"))
    removed = {x.sighting_id for x in r.removed}
    assert set(scene.outlier_ids.tolist()) <= removed  # the 40-sigma outliers are all out
    if robust == "huber":  # with a robust first pass the outliers do not drag neighbours out
        assert len(removed) <= 4 + 2
    assert all("sigma" in x.reason for x in r.removed)
    assert np.all(np.isnan(r.residuals[~r.used]))


def test_consistency_second_seed():
    """Was xfail ("seed 11 gives errors ~2x the shape sigma, unexplained"). Cause: in free-bar
    mode the map is multiplied by the bar's scale eta, an *estimate* (from the pose distances),
    but the covariance was only multiplied by eta², as if eta were exact. On this small scene
    the bar's scale is uncertain at ~1e-4 (about 4e-4 as the loose default pose priors see it),
    and seed 11 drew eta - 1 = -1.8e-4: 0.12 mm at the map's edge, in x and y only (z was
    consistent), i.e. 2.6 sigma per axis. The covariance now propagates Var(eta) and
    Cov(LED, eta) (frame.scaled_covariance); see test_bar_scale_sigma_is_consistent."""
    scene = make_scene(seed=11)
    r = calibrate(scene.data)
    sh = compare_to_truth(r, scene.data, {"leds": scene.true_leds})["leds_shape"]
    assert sh["fraction_inside_3sigma_per_axis"] >= 0.97


def test_scale_factor_gradient_matches_central_differences(noisy):
    scene, r = noisy
    t = r.t
    d = scene.data

    def metric(t):
        return bar_metric(r.R, t, d.bar_position, d.station, d.orientation_deg, d.bar_lengths)

    grad = metric(t).scale_factor_gradient(t)
    h = 1e-4  # m; eta ~ 1 with gradients ~1e-6 /m: smaller steps drown in round-off
    for i in (0, 5, 17):
        for k in range(3):
            tp, tm = t.copy(), t.copy()
            tp[i, k] += h
            tm[i, k] -= h
            num = (metric(tp).scale_factor() - metric(tm).scale_factor()) / (2 * h)
            assert grad[i, k] == pytest.approx(num, rel=1e-4, abs=1e-10)


def test_free_bar_propagates_scale_uncertainty(noisy_thesis):
    """eta's sigma is reported, and LED 0 (the thesis frame's origin, about which the map is
    scaled) keeps a zero covariance; a far LED's x/y shape sigma grows with eta's sigma times
    its lever arm."""
    scene, r = noisy_thesis
    assert r.scale_sigma is not None and 1e-6 < r.scale_sigma < 1e-2
    assert np.max(np.abs(r.led_cov[0])) < 1e-14
    off = calibrate(scene.data, CalibrationOptions(bar="off", reject_sigma=0.0))
    assert off.scale_sigma is None
    far = np.argmax(np.where(r.led_seen, np.linalg.norm(r.leds, axis=1), 0.0))
    assert r.led_cov_shape[far][0, 0] > off.led_cov_shape[far][0, 0]


def test_frame_origin_sigma_is_led_zero_shape_sigma(noisy_thesis):
    """In the thesis frame LED 0 is the origin (zero error), so the frame's offset from the
    shape is minus LED 0's shape error: the two covariances are one (free bar, eta
    propagated)."""
    _, r = noisy_thesis
    np.testing.assert_allclose(r.frame_cov[:3, :3], r.led_cov_shape[0], rtol=1e-6, atol=1e-16)
    origin, axes = r.frame_sigma
    assert np.all(origin > 0) and np.all((axes > 0) & (axes < 1e-3))


@pytest.mark.slow
def test_bar_scale_sigma_is_consistent():
    """Monte Carlo over 8 scenes, pose priors equal to the scenes' initial-guess errors
    (3 mm, 2 mrad; with the looser defaults, 20 mm and 2 deg, sigma(eta) is ~2.3x conservative:
    the pose priors hold the weak pose-distance mode): z = (eta - ideal eta) / sigma(eta), with
    ideal eta the scale that maps the unscaled map onto the truth, has an RMS near 1."""
    opts = CalibrationOptions(pose_prior_sigma_trans_m=0.003, pose_prior_sigma_rot_rad=0.002)
    z = []
    for seed in range(1, 9):
        scene = make_scene(seed=seed)
        r = calibrate(scene.data, opts)
        s = r.led_seen
        a, b = r.leds[s] / r.scale, scene.true_leds[s]
        a0, b0 = a - a.mean(0), b - b.mean(0)
        ideal = np.linalg.svd(b0.T @ a0, compute_uv=False).sum() / np.sum(a0**2)
        z.append((r.scale - ideal) / r.scale_sigma)
    rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.55 < rms < 1.6, z  # chi-square 8 dof: 0.55-1.6 is a ~98 % interval


def test_dogleg_and_lm_reach_the_same_cost():
    scene = make_scene(seed=7)
    costs = [
        calibrate(scene.data, CalibrationOptions(optimizer=o, covariance="none")).summary
        for o in ("dogleg", "lm")
    ]
    assert costs[0].final_error == pytest.approx(costs[1].final_error, rel=1e-6)


def test_robust_kernel_agrees_with_plain_on_clean_data_within_a_fraction_of_sigma():
    """Huber at 3 sigma reweights only the ~0.3 % of clean sightings beyond 3 sigma, each a
    little: the two maps differ by a small fraction of the LEDs' own shape sigma (measured
    0.06 sigma at most on this scene), far less than the errors either has."""
    scene = make_scene(seed=8)
    a = calibrate(scene.data)
    b = calibrate(scene.data, CalibrationOptions(robust="huber"))
    assert a.summary.usable and b.summary.usable
    seen = a.led_seen & b.led_seen
    z = np.abs(a.leds[seen] - b.leds[seen]) / a.led_sigma_shape[seen]
    assert np.max(z) < 0.25, np.max(z)
    assert abs(a.scale - b.scale) < 0.1 * a.scale_sigma


def test_constrained_bar_recovers_station_translations():
    """A perfect bar: the constrained formulation recovers T(k) = Rz(-o) (0.25 s, 0, 0)."""
    scene = make_scene(seed=9)
    r = calibrate(scene.data, CalibrationOptions(bar="constrained"))
    assert r.summary.usable, r.summary.reasons
    assert len(r.bar_translations) == 12
    for (o, s), T in r.bar_translations.items():
        expected = np.array([np.cos(np.radians(o)), -np.sin(np.radians(o)), 0.0]) * 0.25 * s
        np.testing.assert_allclose(T, expected, atol=3e-4)  # scene pose noise: sub-mm
    assert r.summary.bar_max_m < 1e-5  # the known lengths are enforced


def test_schur_marginals_equal_gtsam_marginals(noisy):
    scene, _ = noisy
    d = scene.data
    used = np.ones(d.n_sightings, dtype=bool)
    from hiball_graph.factors.projection import view_cameras

    graph = G.sighting_factors(d, view_cameras(d.head), used)
    seen = np.unique(d.led_id)
    graph.push_back(G.led_prior_factors(d, seen, 0.004))
    graph.push_back(G.pose_prior_factors(d, 0.03, 0.02))
    values = G.initial_values(d, seen)
    values = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    a = C.led_covariances(graph, values, seen, "schur")
    b = C.led_covariances(graph, values, seen, "gtsam")
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-14)


def test_ceiling_frame_covariance_matches_dense_propagation(noisy):
    """Blocks of J Σ Jᵀ, with J the numerical Jacobian of express_in_ceiling_frame and Σ the
    dense joint LED covariance from gtsam, equal the closed form of frame.py."""
    scene, _ = noisy
    d = scene.data
    from hiball_graph.factors.projection import view_cameras

    used = np.ones(d.n_sightings, dtype=bool)
    graph = G.sighting_factors(d, view_cameras(d.head), used)
    seen = np.unique(d.led_id)
    prior = 0.004
    graph.push_back(G.led_prior_factors(d, seen, prior))
    graph.push_back(G.pose_prior_factors(d, 0.03, 0.02))
    values = gtsam.LevenbergMarquardtOptimizer(graph, G.initial_values(d, seen)).optimize()
    leds = d.nominal_leds.copy()
    for j in seen:
        leds[j] = values.atPoint3(L(int(j)))
    n = d.n_leds
    kv = gtsam.KeyVector()
    for j in seen:
        kv.append(L(int(j)))
    joint = gtsam.Marginals(graph, values).jointMarginalCovariance(kv)
    Sigma = np.zeros((3 * n, 3 * n))
    for j in range(n):
        Sigma[3 * j : 3 * j + 3, 3 * j : 3 * j + 3] = np.eye(3) * prior**2
    for ja in seen:
        for jb in seen:
            Sigma[3 * ja : 3 * ja + 3, 3 * jb : 3 * jb + 3] = joint.at(L(int(ja)), L(int(jb)))
    h = 1e-7
    J = np.zeros((3 * n, 3 * n))
    for c in range(3 * n):
        p1, p2 = leds.copy(), leds.copy()
        p1[c // 3, c % 3] += h
        p2[c // 3, c % 3] -= h
        J[:, c] = (
            express_in_ceiling_frame(p1, d.layout) - express_in_ceiling_frame(p2, d.layout)
        ).ravel() / (2 * h)
    dense = J @ Sigma @ J.T
    cov = np.tile(np.eye(3) * prior**2, (n, 1, 1))
    info = C.led_information(graph, values)
    cov[info.seen] = info.marginals()
    ours = ceiling_frame_covariance(leds, d.layout, cov, info)
    blocks = np.array([dense[3 * j : 3 * j + 3, 3 * j : 3 * j + 3] for j in range(n)])
    # finite differences (h = 1e-7 m on ~1 m lever arms) limit the agreement to ~1e-6 relative
    np.testing.assert_allclose(ours, blocks, rtol=1e-4, atol=1e-4 * np.max(np.abs(blocks)))


def test_indeterminate_key_parses_gtsam_message():
    msg = "Indeterminant linear system detected while working near variable 7782220156096218497 (Symbol: l1393)."
    assert key_in_message(msg) == L(1393)
    assert key_in_message("something else") is None


def test_options_validated():
    with pytest.raises(ValueError, match="bar"):
        CalibrationOptions(bar="tight")
    with pytest.raises(ValueError, match="led_prior_sigma_m"):
        CalibrationOptions(led_prior_sigma_m=0.0)

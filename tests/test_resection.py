"""Tests of hiball_graph.resection: pose from sightings on a known LED map (thesis §4.2.4).

Scenes: the default 2,800-LED ceiling (z = 0) with every LED displaced uniformly inside a 12 mm
ball, head poses 1.2-1.8 m below it and >= 1 m from the edges, any yaw, tilt <= 30 deg (some at
45 deg). Sightings: every LED through every view (brute force), kept when in front of the lens and
inside the usable square |u|, |v| <= 0.8. Truth first, then noise (separate seeded streams).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from hiball_graph import ceiling, head
from hiball_graph.geometry import rot_z, so3_exp, so3_log
from hiball_graph.resection import (
    ResectionError,
    ResectionResult,
    initial_pose_homography,
    refine_pose,
    resect,
)

LAYOUT = ceiling.CeilingLayout()
SIGMA = 1.5e-4  # averaged readings (docs/system.md: LEPD)


# -- scene construction -------------------------------------------------------------------------
def perturbed_map(rng: np.random.Generator, radius: float = 0.012) -> np.ndarray:
    """Nominal map with each LED displaced uniformly inside a ball of ``radius`` (m)."""
    leds = ceiling.nominal_map(LAYOUT)
    d = rng.normal(size=leds.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return leds + d * radius * rng.uniform(size=(len(leds), 1)) ** (1.0 / 3.0)


def perturbed_head(rng: np.random.Generator) -> head.HeadModel:
    """A physically perturbed head: lens centres +-0.3 mm, sensors +-0.1 mm, axes ~0.5 deg, 1 %."""
    g = head.nominal_geometry()
    rot = so3_exp(rng.normal(scale=np.radians(0.5), size=(6, 3)))
    scale = 1.0 + 0.01 * rng.normal(size=(6, 2))
    geo = head.HeadGeometry(
        g.lens_centres + rng.normal(scale=3e-4, size=(6, 3)),
        g.sensor_centres + rng.normal(scale=1e-4, size=(6, 3)),
        np.einsum("sij,sj->si", rot, g.sensor_u_axes) * scale[:, :1],
        np.einsum("sij,sj->si", rot, g.sensor_v_axes) * scale[:, 1:],
    )
    return head.model_from_geometry(geo, description="perturbed test head")


def random_pose(
    rng: np.random.Generator, max_tilt_deg: float = 30.0, exact_tilt: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """world_from_head: any yaw, tilt about a random horizontal axis, 1.2-1.8 m below."""
    ex, ey = LAYOUT.extent_m()
    tilt = np.radians(max_tilt_deg) * (1.0 if exact_tilt else np.sqrt(rng.uniform()))
    az = rng.uniform(0, 2 * np.pi)
    R = so3_exp(tilt * np.array([np.cos(az), np.sin(az), 0.0])) @ rot_z(rng.uniform(0, 2 * np.pi))
    t = np.array([rng.uniform(1.0, ex - 1.0), rng.uniform(1.0, ey - 1.0), -rng.uniform(1.2, 1.8)])
    return R, t


def sightings(model: head.HeadModel, leds: np.ndarray, R: np.ndarray, t: np.ndarray):
    """Noise-free (views, uv, leds_W, led_ids) of every LED visible in every view."""
    n = len(leds)
    views = np.repeat(np.arange(head.N_VIEWS), n)
    ids = np.tile(np.arange(n), head.N_VIEWS)
    pr = head.project(model, views, R, t, leds[ids])
    ok = (pr.depth > 0) & np.all(np.abs(pr.uv) <= head.USABLE_LIMIT, axis=1)
    return views[ok], pr.uv[ok], leds[ids[ok]], ids[ok]


def pose_error(R_est, t_est, R_true, t_true) -> np.ndarray:
    """xi with T_true = T_est Exp(xi) to first order: [omega (rad), v (m)] in the estimate's tangent."""
    return np.concatenate([so3_log(R_est.T @ R_true), R_est.T @ (t_true - t_est)])


@pytest.fixture(scope="module")
def leds() -> np.ndarray:
    return perturbed_map(np.random.default_rng(20240601))


@pytest.fixture(scope="module", params=["nominal", "perturbed"])
def model(request) -> head.HeadModel:
    if request.param == "nominal":
        return head.nominal_head()
    return perturbed_head(np.random.default_rng(7))


# -- exact data -----------------------------------------------------------------------------------
def test_noise_free_recovers_truth_any_yaw_and_45_deg(model, leds):
    rng = np.random.default_rng(11)
    for k in range(12):
        R, t = random_pose(rng, 45.0 if k % 3 == 0 else 30.0, exact_tilt=k % 3 == 0)
        v, uv, p, _ = sightings(model, leds, R, t)
        res = resect(model, v, uv, SIGMA, p)
        assert res.converged, res.message
        err = pose_error(res.R, res.t, R, t)
        # Exact data and model: only rounding remains (poses are ~3 m from the origin).
        assert np.linalg.norm(err[:3]) < 1e-9
        assert np.linalg.norm(res.t - t) < 1e-9
        assert res.n_used == len(v) and res.inliers.all()
        assert res.rms < 1e-4  # rounding residuals in sigma units


def test_initial_guess_exact_on_exact_data(model, leds):
    """With the correction passes, the linear guess is exact for exact data (fixed point)."""
    rng = np.random.default_rng(12)
    R, t = random_pose(rng, 30.0)
    v, uv, p, _ = sightings(model, leds, R, t)
    R0, t0 = initial_pose_homography(model, v, uv, p, n_corrections=4)
    assert np.linalg.norm(so3_log(R0.T @ R)) < 1e-9
    assert np.linalg.norm(t0 - t) < 1e-9


def test_plain_homography_is_a_mm_level_guess(leds):
    """No corrections: rays from the head origin (lens centres 18 mm off) and LEDs on a plane
    (+-12 mm). Those model errors, averaged over ~100 rays, leave ~1-3 mm and ~0.02-0.07 deg
    (measured); the bound asserted is the brief's 'a few cm and 1-2 degrees' tightened to 1 cm,
    0.5 deg. One correction pass must cut it by > 100x (its error is ~|c| / range of it)."""
    model = head.nominal_head()
    rng_pose, rng_noise = (np.random.default_rng(s) for s in np.random.SeedSequence(13).spawn(2))
    for _ in range(20):
        R, t = random_pose(rng_pose, 30.0)
        v, uv, p, _ = sightings(model, leds, R, t)
        uv_n = uv + rng_noise.normal(scale=SIGMA, size=uv.shape)
        R0, t0 = initial_pose_homography(model, v, uv_n, p, n_corrections=0)
        e0 = pose_error(R0, t0, R, t)
        assert np.linalg.norm(e0[3:]) < 0.01
        assert np.degrees(np.linalg.norm(e0[:3])) < 0.5
        R1, t1 = initial_pose_homography(model, v, uv, p, n_corrections=1)
        e1 = pose_error(R1, t1, R, t)
        assert np.linalg.norm(e1[3:]) < 0.01 * max(np.linalg.norm(e0[3:]), 1e-4)


# -- noisy data: consistency with the Cramer-Rao bound -------------------------------------------
def test_errors_consistent_with_covariance(leds):
    """100 random poses, sigma = 1.5e-4: the Mahalanobis distance squared of the error under the
    returned covariance must be chi-square with 6 dof. Mean 6, sd sqrt(12): the mean of 100 has
    sd 0.346, so [4.8, 7.2] is a +-3.5 sd band. Count under the 99 % quantile: Binomial(100,
    0.99), P(count <= 95) = 0.003, so >= 96 is asserted. The rms of normalized residuals should
    be ~1 (2N - 6 dof per pose, N ~ 100): mean over poses within 0.97-1.03."""
    model = head.nominal_head()
    rng_pose, rng_noise = (np.random.default_rng(s) for s in np.random.SeedSequence(14).spawn(2))
    d2, rms = [], []
    for k in range(100):
        R, t = random_pose(rng_pose, 45.0 if k % 10 == 0 else 30.0, exact_tilt=k % 10 == 0)
        v, uv, p, _ = sightings(model, leds, R, t)
        uv_n = uv + rng_noise.normal(scale=SIGMA, size=uv.shape)
        res = resect(model, v, uv_n, SIGMA, p)
        assert res.converged, res.message
        e = pose_error(res.R, res.t, R, t)
        d2.append(e @ np.linalg.solve(res.covariance, e))
        rms.append(res.rms)
    d2 = np.array(d2)
    assert 4.8 < d2.mean() < 7.2
    assert np.sum(d2 < stats.chi2.ppf(0.99, 6)) >= 96
    assert 0.97 < np.mean(rms) < 1.03


def test_perturbed_head_noisy_consistent(leds):
    """Same check, smaller sample (30 poses), on a perturbed head: mean d2 in 6 +- 3.5 * 0.63."""
    rng = np.random.default_rng(15)
    model = perturbed_head(rng)
    d2 = []
    for _ in range(30):
        R, t = random_pose(rng, 30.0)
        v, uv, p, _ = sightings(model, leds, R, t)
        res = resect(model, v, uv + rng.normal(scale=SIGMA, size=uv.shape), SIGMA, p)
        assert res.converged, res.message
        e = pose_error(res.R, res.t, R, t)
        d2.append(e @ np.linalg.solve(res.covariance, e))
    assert 3.8 < np.mean(d2) < 8.2


def test_covariance_matches_gtsam_marginals(leds):
    """The covariance is GTSAM's Pose3 marginal of the same problem (convention check): built-in
    projection factors with body_P_sensor, the LEDs pinned by 1 nm priors."""
    gtsam = pytest.importorskip("gtsam")
    model = head.nominal_head()
    rng = np.random.default_rng(16)
    R, t = random_pose(rng, 30.0)
    v, uv, p, ids = sightings(model, leds, R, t)
    uv_n = uv + rng.normal(scale=SIGMA, size=uv.shape)
    res = resect(model, v, uv_n, SIGMA, p)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    X = gtsam.symbol("x", 0)
    values.insert(X, gtsam.Pose3(gtsam.Rot3(res.R), res.t))
    noise = gtsam.noiseModel.Isotropic.Sigma(2, SIGMA)
    pin = gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)
    cals = [gtsam.Cal3_S2(*model.calibration(k)) for k in range(head.N_VIEWS)]
    bodies = [gtsam.Pose3(gtsam.Rot3(Rc), tc) for Rc, tc in map(model.head_from_camera, range(26))]
    for j in np.unique(ids):
        values.insert(gtsam.symbol("l", int(j)), leds[j])
        graph.add(gtsam.PriorFactorPoint3(gtsam.symbol("l", int(j)), leds[j], pin))
    for k in range(len(v)):
        graph.add(
            gtsam.GenericProjectionFactorCal3_S2(
                uv_n[k], noise, X, gtsam.symbol("l", int(ids[k])), cals[v[k]], bodies[v[k]]
            )
        )
    # At the solution, the gradient vanishes: GTSAM agrees it is the optimum...
    assert graph.error(values) == pytest.approx(0.5 * res.chi2, rel=1e-6)
    cov_gtsam = gtsam.Marginals(graph, values).marginalCovariance(X)
    # ...and the marginal equals (J^T W J)^-1 up to the 1 nm pins (relative ~1e-4 of 5 um).
    np.testing.assert_allclose(
        res.covariance, cov_gtsam, rtol=2e-3, atol=1e-3 * np.abs(cov_gtsam).max()
    )


# -- robustness -----------------------------------------------------------------------------------
def test_wrong_associations_huber_and_rejection(leds):
    """5 sightings are attributed to the LED next along the row (76 mm off: ~50 mrad, thousands
    of sigmas). Plain least squares is pulled far off; Huber bounds each outlier's pull; Huber plus
    rejection removes exactly those 5 and is then consistent with the covariance."""
    model = head.nominal_head()
    rng_pose, rng_noise, rng_out = (
        np.random.default_rng(s) for s in np.random.SeedSequence(17).spawn(3)
    )
    for _ in range(5):
        R, t = random_pose(rng_pose, 30.0)
        v, uv, p, ids = sightings(model, leds, R, t)
        uv_n = uv + rng_noise.normal(scale=SIGMA, size=uv.shape)
        bad = rng_out.choice(len(v), 5, replace=False)
        p_wrong = p.copy()
        row, col = LAYOUT.row_col(ids[bad])
        col = np.where(col + 1 < LAYOUT.leds_per_row, col + 1, col - 1)
        p_wrong[bad] = leds[LAYOUT.led_id(row, col)]
        plain = resect(model, v, uv_n, SIGMA, p_wrong)
        hub = resect(model, v, uv_n, SIGMA, p_wrong, huber_k=2.0)
        rej = resect(model, v, uv_n, SIGMA, p_wrong, huber_k=2.0, reject_k=5.0)
        assert plain.converged and hub.converged and rej.converged
        e_plain = np.linalg.norm(plain.t - t)
        e_hub = np.linalg.norm(hub.t - t)
        assert e_hub < e_plain / 5
        expected = np.ones(len(v), dtype=bool)
        expected[bad] = False
        np.testing.assert_array_equal(rej.inliers, expected)
        assert rej.n_used == len(v) - 5
        e = pose_error(rej.R, rej.t, R, t)
        assert e @ np.linalg.solve(rej.covariance, e) < stats.chi2.ppf(0.999, 6)


def test_given_initial_pose_converges_to_same_solution(leds):
    """Re-initialization from a tracker's prediction 5 cm / 5 deg off gives the same optimum."""
    model = head.nominal_head()
    rng = np.random.default_rng(18)
    R, t = random_pose(rng, 30.0)
    v, uv, p, _ = sightings(model, leds, R, t)
    uv_n = uv + rng.normal(scale=SIGMA, size=uv.shape)
    ref = resect(model, v, uv_n, SIGMA, p)
    R0 = R @ so3_exp(np.radians(5.0) * np.array([0.6, -0.8, 0.0]))
    t0 = t + np.array([0.03, -0.04, 0.0])
    res = refine_pose(model, v, uv_n, SIGMA, p, R0, t0)
    also = resect(model, v, uv_n, SIGMA, p, initial=(R0, t0))
    for r in (res, also):
        assert r.converged, r.message
        # Same minimum: the difference is far below the pose sigma (~5 um, ~3 urad).
        assert np.linalg.norm(pose_error(r.R, r.t, ref.R, ref.t)) < 1e-10
        assert r.iterations >= 2


def test_too_few_collinear_and_degenerate_are_reported(leds):
    model = head.nominal_head()
    rng = np.random.default_rng(19)
    R, t = random_pose(rng, 10.0)
    v, uv, p, ids = sightings(model, leds, R, t)
    # 3 sightings.
    res = resect(model, v[:3], uv[:3], SIGMA, p[:3])
    assert isinstance(res, ResectionResult)
    assert not res.converged and "too few" in res.message and "4" in res.message
    assert np.all(np.isnan(res.t)) and res.n_used == 0
    # No sightings at all.
    res = resect(model, v[:0], uv[:0], SIGMA, p[:0])
    assert not res.converged and "too few" in res.message
    # Many sightings but only 3 distinct LEDs (the same LEDs seen by several views).
    first = np.unique(ids)[:3]
    sel = np.isin(ids, first)
    idx = np.concatenate([np.nonzero(sel)[0], np.nonzero(sel)[0]])
    res = resect(model, v[idx], uv[idx], SIGMA, p[idx])
    assert not res.converged and "3 distinct" in res.message
    # Nearly collinear LEDs: the sightings of a single row (12 mm scatter across a ~0.6 m run,
    # ~3 %). No homography from that; from a close initial pose the refinement still works
    # (the scatter determines the roll about the row, poorly: sigma ~0.1 deg).
    row, _ = LAYOUT.row_col(ids)
    one_row = row == np.bincount(row).argmax()
    assert one_row.sum() >= 4
    res = resect(model, v[one_row], uv[one_row], SIGMA, p[one_row])
    assert not res.converged and "collinear" in res.message and "initial pose" in res.message
    with pytest.raises(ResectionError, match="collinear"):
        initial_pose_homography(model, v[one_row], uv[one_row], p[one_row])
    res = refine_pose(model, v[one_row], uv[one_row], SIGMA, p[one_row], R, t)
    assert res.converged and np.degrees(res.sigmas[:3].max()) > 0.01
    # Exactly collinear (nominal row): refused by the refinement as well.
    p_line = p[one_row].copy()
    p_line[:, 1:] = p_line[:1, 1:]
    res = refine_pose(model, v[one_row], uv[one_row], SIGMA, p_line, R, t)
    assert not res.converged and "collinear" in res.message
    # refine_pose reports the same way, and a hopeless start does not raise either.
    res = refine_pose(model, v[:2], uv[:2], SIGMA, p[:2], R, t)
    assert not res.converged and "too few" in res.message
    # Upside down: only ~1/4 of the LEDs in front of their (sensor-plane) cameras.
    R_flip = R @ so3_exp(np.array([np.pi, 0.0, 0.0]))
    res = refine_pose(model, v, uv, SIGMA, p, R_flip, t)
    assert not res.converged and "in front" in res.message
    # Above the ceiling: most LEDs 'in front' of the oblique secondary views, but no sensible
    # minimum nearby; it must not raise, and may only claim success at the true pose.
    res = refine_pose(model, v, uv, SIGMA, p, R, t * np.array([1.0, 1.0, -1.0]))
    assert (not res.converged and res.message) or np.linalg.norm(res.t - t) < 1e-6


def test_sigma_shapes_and_scaled_covariance(leds):
    model = head.nominal_head()
    rng = np.random.default_rng(20)
    R, t = random_pose(rng, 30.0)
    v, uv, p, _ = sightings(model, leds, R, t)
    uv_n = uv + rng.normal(scale=SIGMA, size=uv.shape)
    n = len(v)
    a = resect(model, v, uv_n, SIGMA, p)
    b = resect(model, v, uv_n, np.full(n, SIGMA), p)
    c = resect(model, v, uv_n, np.full((n, 2), SIGMA), p)
    for r in (b, c):
        np.testing.assert_allclose(r.t, a.t, atol=1e-12)
        np.testing.assert_allclose(r.covariance, a.covariance, rtol=1e-9)
    with pytest.raises(ValueError, match="sigma"):
        resect(model, v, uv_n, np.full(n + 1, SIGMA), p)
    # Stated sigma twice too large: rms ~ 0.5 and the scaled covariance undoes it.
    big = resect(model, v, uv_n, 2 * SIGMA, p, scale_covariance=True)
    assert 0.4 < big.rms < 0.6
    dof = 2 * n - 6
    np.testing.assert_allclose(big.covariance, a.covariance * a.chi2 / dof, rtol=1e-6)
    # Per-sighting sigmas weight the fit: a sighting with a huge sigma is effectively ignored.
    sig = np.full(n, SIGMA)
    sig[0] = 1e3
    uv_bad = uv_n.copy()
    uv_bad[0] += 0.05
    w = resect(model, v, uv_bad, sig, p)
    assert np.linalg.norm(w.t - t) < 10 * np.sqrt(np.trace(w.covariance[3:, 3:]))


def test_any_world_frame_and_missing_readings(leds):
    """The method does not need the ceiling at z = 0: moving the whole scene by a rigid motion G
    moves the answer by G (to rounding). Non-finite readings are skipped, not fatal."""
    model = head.nominal_head()
    rng = np.random.default_rng(21)
    R, t = random_pose(rng, 30.0)
    v, uv, p, _ = sightings(model, leds, R, t)
    G_R = so3_exp(np.array([2.0, -1.0, 0.5]))  # ceiling tilted ~130 deg: 'up' is not +z
    G_t = np.array([10.0, -4.0, 3.0])
    res = resect(model, v, uv, SIGMA, p @ G_R.T + G_t)
    assert res.converged, res.message
    assert np.linalg.norm(so3_log(res.R.T @ (G_R @ R))) < 1e-9
    assert np.linalg.norm(res.t - (G_R @ t + G_t)) < 1e-9
    uv_gaps = uv.copy()
    uv_gaps[[0, 5, 9]] = np.nan
    res = resect(model, v, uv_gaps, SIGMA, p)
    assert res.converged and res.n_used == len(v) - 3
    assert not res.inliers[[0, 5, 9]].any()
    assert np.linalg.norm(res.t - t) < 1e-9


def test_full_2x2_covariances_whiten_and_weight(leds):
    """(N, 2, 2) covariances per sighting: diagonal ones give the (N, 2) sigma answer; the
    whitener maps each covariance to the identity; a correlated covariance is not its
    diagonal (the fit changes), and a sighting with a huge covariance weighs nothing."""
    from hiball_graph.resection import whitener

    model = head.nominal_head()
    rng = np.random.default_rng(21)
    R, t = random_pose(rng, 20.0)
    v, uv, p, _ = sightings(model, leds, R, t)
    uv_n = uv + rng.normal(scale=SIGMA, size=uv.shape)
    n = len(v)
    diag = np.zeros((n, 2, 2))
    diag[:, 0, 0] = diag[:, 1, 1] = SIGMA**2
    a = resect(model, v, uv_n, SIGMA, p)
    b = resect(model, v, uv_n, diag, p)
    np.testing.assert_allclose(b.t, a.t, atol=1e-12)
    np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-9)
    A = rng.normal(size=(n, 2, 2)) * SIGMA
    S = A @ np.swapaxes(A, 1, 2) + np.eye(2) * SIGMA**2
    W = whitener(S)
    np.testing.assert_allclose(
        W @ S @ np.swapaxes(W, 1, 2), np.broadcast_to(np.eye(2), S.shape), atol=1e-9
    )
    c = resect(model, v, uv_n, S, p)
    d = resect(model, v, uv_n, np.sqrt(np.einsum("nii->ni", S)), p)
    assert np.linalg.norm(c.t - d.t) > 1e-9  # the correlations matter
    S2 = diag.copy()
    S2[0] *= 1e12
    uv_bad = uv_n.copy()
    uv_bad[0] += 0.05
    w = resect(model, v, uv_bad, S2, p)
    assert np.linalg.norm(w.t - t) < 10 * np.sqrt(np.trace(w.covariance[3:, 3:]))
    with pytest.raises(ValueError, match="positive definite"):
        whitener(np.zeros((1, 2, 2)))

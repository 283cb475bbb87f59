"""The sighting projection factor: equals head.project, Jacobians vs central differences,
behind-camera behaviour, and a tiny triangulation graph with a known solution."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from hiball_graph import head as hd
from hiball_graph.factors.projection import projection_factor, sighting_noise, view_cameras
from hiball_graph.geometry import so3_exp
from hiball_graph.keys import L, X

HEAD = hd.nominal_head()
CAMS = view_cameras(HEAD)


def _visible_point(view: int, R: np.ndarray, t: np.ndarray, rng: np.random.Generator):
    """A world point ~1.4 m in front of ``view`` inside its usable field (|u|,|v| < 0.6)."""
    uv = rng.uniform(-0.6, 0.6, size=(1, 2))
    o, d = hd.backproject(HEAD, [view], uv)
    p_H = o[0] + rng.uniform(1.2, 1.6) * d[0]
    return R @ p_H + t


def _pose(rng):
    R = so3_exp(rng.normal(scale=0.2, size=3))
    t = rng.normal(scale=0.5, size=3) + np.array([2.0, 3.0, -1.4])
    return R, t


def _gpose(R, t):
    return gtsam.Pose3(gtsam.Rot3(R), gtsam.Point3(*t))


def _numeric_jacobians(factor, values, h=1e-6):
    """Central differences of the whitened error w.r.t. each key's tangent."""
    out = []
    for key in factor.keys():
        is_pose = gtsam.Symbol(key).chr() == ord("x")
        dim = 6 if is_pose else 3
        cols = []
        for k in range(dim):
            d = np.zeros(dim)
            d[k] = h
            errs = []
            for s in (1.0, -1.0):
                v = gtsam.Values(values)
                if is_pose:
                    v.update(key, values.atPose3(key).retract(s * d))
                else:
                    v.update(key, values.atPoint3(key) + s * d)
                errs.append(factor.whitenedError(v))
            cols.append((errs[0] - errs[1]) / (2 * h))
        out.append(np.stack(cols, axis=1))
    return out


def test_error_matches_head_projection_and_zero_at_truth():
    rng = np.random.default_rng(1)
    sigma = np.array([1.5e-4, 2.0e-4])
    for view in range(hd.N_VIEWS):
        R, t = _pose(rng)
        p = _visible_point(view, R, t, rng)
        uv_true = hd.project(HEAD, [view], R[None], t[None], p[None]).uv[0]
        values = gtsam.Values()
        values.insert(X(0), _gpose(R, t))
        values.insert(L(0), p)
        f0 = projection_factor(CAMS, view, uv_true, sighting_noise(sigma), X(0), L(0))
        assert np.max(np.abs(f0.unwhitenedError(values))) < 1e-12
        # offset measurement: error = predicted - measured, whitened by sigma
        f1 = projection_factor(
            CAMS, view, uv_true + np.array([1e-3, -2e-3]), sighting_noise(sigma), X(0), L(0)
        )
        np.testing.assert_allclose(f1.unwhitenedError(values), [-1e-3, 2e-3], atol=1e-12)
        np.testing.assert_allclose(f1.whitenedError(values), [-1e-3, 2e-3] / sigma, atol=1e-7)


def test_jacobians_vs_central_differences_and_head_project():
    rng = np.random.default_rng(2)
    sigma = np.array([1.5e-4, 1.5e-4])
    for view in rng.choice(hd.N_VIEWS, size=12, replace=False):
        R, t = _pose(rng)
        p = _visible_point(int(view), R, t, rng)
        values = gtsam.Values()
        values.insert(X(0), _gpose(R, t))
        values.insert(L(0), p)
        f = projection_factor(CAMS, int(view), [0.1, -0.2], sighting_noise(sigma), X(0), L(0))
        A = f.linearize(values).jacobian()[0]
        num = np.hstack(_numeric_jacobians(f, values))
        # whitened Jacobian entries are ~1e4 (1/sigma x ~1 per rad); central differences with
        # h = 1e-6 are exact to O(h^2) ~ 1e-8 relative, rounding ~ 1e-16/1e-6 x 1e4 = 1e-6.
        np.testing.assert_allclose(A, num, rtol=1e-5, atol=1e-3)
        pr = hd.project(HEAD, [int(view)], R[None], t[None], p[None], jacobians=True)
        np.testing.assert_allclose(A[:, :6] * sigma[:, None], pr.J_pose[0], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(A[:, 6:] * sigma[:, None], pr.J_point[0], rtol=1e-9, atol=1e-9)


def test_behind_camera_constant_error_zero_jacobian():
    R, t = np.eye(3), np.array([0.0, 0.0, -1.4])
    values = gtsam.Values()
    values.insert(X(0), _gpose(R, t))
    values.insert(L(0), np.array([0.0, 0.0, -3.0]))  # below the head: behind view 0
    f = projection_factor(CAMS, 0, [0.0, 0.0], sighting_noise([1e-4, 1e-4]), X(0), L(0))
    e = f.unwhitenedError(values)
    np.testing.assert_allclose(np.abs(e), 2 * HEAD.fx[0], rtol=1e-12)
    assert np.all(f.linearize(values).jacobian()[0] == 0.0)


@pytest.mark.parametrize("robust", ["huber", "cauchy"])
def test_robust_kernel_downweights_outlier(robust):
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(0, 0, -1.4)))
    values.insert(L(0), np.array([0.01, 0.02, 0.0]))
    uv = hd.project(
        HEAD, [0], np.eye(3)[None], np.array([[0, 0, -1.4]]), np.array([[0.01, 0.02, 0]])
    ).uv[0]
    s = np.array([1e-4, 1e-4])
    plain = projection_factor(CAMS, 0, uv + 2e-3, sighting_noise(s), X(0), L(0))
    rob = projection_factor(CAMS, 0, uv + 2e-3, sighting_noise(s, robust, 3.0), X(0), L(0))
    r = np.sqrt(2.0 * plain.error(values))  # whitened residual norm: 20 sqrt(2) sigma
    expected = 3.0 * r - 4.5 if robust == "huber" else 4.5 * np.log1p(r**2 / 9.0)
    assert rob.error(values) == pytest.approx(expected, rel=1e-9)
    assert rob.error(values) < 0.25 * plain.error(values)  # strongly downweighted
    inl = projection_factor(CAMS, 0, uv + 1e-4, sighting_noise(s, robust, 3.0), X(0), L(0))
    ref = projection_factor(CAMS, 0, uv + 1e-4, sighting_noise(s), X(0), L(0))
    assert inl.error(values) == pytest.approx(ref.error(values), rel=0.15)  # 1.4 sigma: ~ L2


def test_tiny_graph_triangulates_known_leds():
    """Three fixed poses see 4 LEDs (noise-free): the LEDs come back from a 5 mm error to 1e-9."""
    rng = np.random.default_rng(3)
    poses = [
        (so3_exp(rng.normal(scale=0.002, size=3)), np.array([0.35 + dx, 0.3 + dy, -1.3]))
        for dx, dy in ((-0.02, 0.0), (0.0, 0.02), (0.02, 0.0))
    ]
    o, d = hd.backproject(HEAD, [0, 0, 1, 2], [[0.1, 0.1], [-0.2, 0.1], [0.0, 0.0], [0.1, -0.1]])
    leds = poses[1][0] @ (o + 1.35 * d).T
    leds = leds.T + poses[1][1]
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    sigma = np.array([1.5e-4, 1.5e-4])
    n_factors = 0
    for i, (R, t) in enumerate(poses):
        graph.add(
            gtsam.PriorFactorPose3(X(i), _gpose(R, t), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9))
        )
        initial.insert(X(i), _gpose(R, t))
        for j, p in enumerate(leds):
            views = np.arange(hd.N_VIEWS)
            pr = hd.project(HEAD, views, R[None], t[None], np.tile(p, (hd.N_VIEWS, 1)))
            ok = (pr.depth > 0) & np.all(np.abs(pr.uv) <= 0.8, axis=1)
            for v in views[ok]:
                graph.add(
                    projection_factor(CAMS, int(v), pr.uv[v], sighting_noise(sigma), X(i), L(j))
                )
                n_factors += 1
    assert n_factors >= 10
    for j, p in enumerate(leds):
        initial.insert(L(j), p + rng.normal(scale=0.005, size=3))
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    for j, p in enumerate(leds):
        np.testing.assert_allclose(result.atPoint3(L(j)), p, atol=1e-9)

"""Intrinsics reprojection factors: error at the truth, agreement with head.project_head,
Jacobians vs central differences, behind-the-lens behaviour, tiny graphs with known solutions."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from hiball_graph import head as hd
from hiball_graph.factors.intrinsics import SightingBatch, project_unc, revised_factor, unc_factor
from hiball_graph.geometry import rot_z, so3_exp
from hiball_graph.intrinsics.rig import led_in_head_affine

HEAD = hd.nominal_head()
LENS_KEY, SENSOR_KEY, CAL_KEY, AXIS_KEY, UNC_KEY = 1, 2, 3, 4, 5


def _batch(view: int, rng: np.random.Generator, n: int = 20, distance: float = 1.0, delta=0.0):
    """LEDs seen by ``view`` (|u|, |v| < 0.7) as goniometer angles, with exact measurements."""
    uv = rng.uniform(-0.7, 0.7, size=(n, 2))
    o, d = hd.backproject(HEAD, np.full(n, view), uv)
    p = o + distance * d
    p *= distance / np.linalg.norm(p, axis=1, keepdims=True)
    phi = np.arccos(p[:, 2] / distance)
    theta = np.arctan2(p[:, 1], p[:, 0])
    p0, g = led_in_head_affine(theta, phi, np.full(n, distance))
    meas = hd.project_head(HEAD, np.full(n, view), p0 + delta * g).uv
    return SightingBatch(p0, meas, np.full((n, 2), 1e-4), g)


def _values(view: int, delta: float | None = None) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(LENS_KEY, HEAD.lens_centres[hd.VIEW_LENS[view]])
    v.insert(SENSOR_KEY, gtsam.Rot3(HEAD.sensor_rotations[hd.VIEW_SENSOR[view]]))
    v.insert(CAL_KEY, gtsam.Cal3_S2(*HEAD.calibration(view)))
    if delta is not None:
        v.insert(AXIS_KEY, np.array([delta]))
    return v


def _numeric_jacobians(factor, values, steps):
    """Central differences of the unwhitened error w.r.t. each key's tangent."""
    out = []
    for key, h in zip(factor.keys(), steps):
        dim = values.atVector(key).size if key in (AXIS_KEY, UNC_KEY) else {1: 3, 2: 3, 3: 5}[key]
        J = np.zeros((factor.dim(), dim))
        for i in range(dim):
            dx = np.zeros(dim)
            dx[i] = h
            vp, vm = gtsam.Values(values), gtsam.Values(values)
            vp.update(key, _retract(values, key, dx))
            vm.update(key, _retract(values, key, -dx))
            J[:, i] = (factor.unwhitenedError(vp) - factor.unwhitenedError(vm)) / (2 * h)
        out.append(J)
    return out


def _retract(values, key, dx):
    if key == LENS_KEY:
        return values.atPoint3(key) + dx
    if key == SENSOR_KEY:
        return values.atRot3(key).retract(dx)
    if key == CAL_KEY:
        return values.atCal3_S2(key).retract(dx)
    return values.atVector(key) + dx


@pytest.mark.parametrize("view", [0, 3, 7, 17])
def test_revised_factor_zero_error_at_truth_and_matches_project_head(view):
    rng = np.random.default_rng(view)
    batch = _batch(view, rng)
    f = revised_factor(LENS_KEY, SENSOR_KEY, CAL_KEY, batch)
    values = _values(view)
    assert np.max(np.abs(f.unwhitenedError(values))) < 1e-12
    # A shifted measurement shows up as exactly that error (predicted - measured).
    shifted = SightingBatch(batch.p0, batch.uv + np.array([1e-3, -2e-3]), batch.sigma, batch.g)
    e = revised_factor(LENS_KEY, SENSOR_KEY, CAL_KEY, shifted).unwhitenedError(values)
    np.testing.assert_allclose(
        e.reshape(-1, 2), np.tile([-1e-3, 2e-3], (len(batch), 1)), atol=1e-12
    )


@pytest.mark.parametrize("view,with_axis", [(0, False), (6, True), (12, True), (25, False)])
def test_revised_factor_jacobians_vs_central_differences(view, with_axis):
    rng = np.random.default_rng(100 + view)
    batch = _batch(view, rng, n=8, delta=3e-4 if with_axis else 0.0)
    keys = (LENS_KEY, SENSOR_KEY, CAL_KEY)
    f = revised_factor(*keys, batch, AXIS_KEY if with_axis else None)
    # Evaluate away from the truth: perturbed variables and a non-zero axis offset.
    values = _values(view, 2e-4 if with_axis else None)
    values.update(LENS_KEY, values.atPoint3(LENS_KEY) + rng.normal(scale=2e-4, size=3))
    values.update(SENSOR_KEY, values.atRot3(SENSOR_KEY).retract(rng.normal(scale=3e-3, size=3)))
    cal = values.atCal3_S2(CAL_KEY).vector() + rng.normal(scale=0.05, size=5)
    values.update(CAL_KEY, gtsam.Cal3_S2(*cal))
    steps = [1e-6, 1e-6, 1e-5] + ([1e-6] if with_axis else [])
    numeric = _numeric_jacobians(f, values, steps)
    A = f.linearize(values).jacobian()[0]
    sigma = batch.sigma.reshape(-1)[:, None]  # linearize() whitens: A = J / sigma
    col = 0
    for J in numeric:
        Ja = A[:, col : col + J.shape[1]] * sigma
        col += J.shape[1]
        # Residual scale ~1 (sensor units); central differences with h ~ 1e-6 are good to ~1e-8
        # relative, the Jacobian entries are O(1)..O(1e3) (d uv / d c ~ alpha / distance).
        np.testing.assert_allclose(Ja, J, rtol=1e-5, atol=1e-5 * np.max(np.abs(J)))


def test_unc_factor_matches_head_model_and_jacobian():
    rng = np.random.default_rng(7)
    view = 9
    batch = _batch(view, rng, n=10)
    lens, sensor = hd.VIEW_LENS[view], hd.VIEW_SENSOR[view]
    params = np.array([HEAD.alpha[view] * 1.01, HEAD.u0[view] + 0.02, HEAD.v0[view] - 0.03, 0.004])
    model = hd.HeadModel(
        HEAD.lens_centres,
        HEAD.sensor_rotations,
        np.where(np.arange(26) == view, params[0], HEAD.alpha),
        np.where(np.arange(26) == view, params[0], HEAD.beta),
        np.full(26, np.pi / 2),
        np.where(np.arange(26) == view, params[1], HEAD.u0),
        np.where(np.arange(26) == view, params[2], HEAD.v0),
        np.where(np.arange(26) == view, params[3], 0.0),
        model="unc",
    )
    uv, _, _ = project_unc(batch.p0, HEAD.lens_centres[lens], HEAD.sensor_rotations[sensor], params)
    np.testing.assert_allclose(
        uv, hd.project_head(model, np.full(10, view), batch.p0).uv, atol=1e-12
    )
    f = unc_factor(UNC_KEY, HEAD.lens_centres[lens], HEAD.sensor_rotations[sensor], batch)
    values = gtsam.Values()
    values.insert(UNC_KEY, params)
    numeric = _numeric_jacobians(f, values, [1e-6])[0]
    Ja = f.linearize(values).jacobian()[0] * batch.sigma.reshape(-1)[:, None]
    np.testing.assert_allclose(Ja, numeric, rtol=1e-5, atol=1e-6 * np.max(np.abs(numeric)))


def test_behind_the_lens_gives_constant_error_and_zero_jacobian():
    rng = np.random.default_rng(3)
    batch = _batch(0, rng, n=4)
    p0 = batch.p0.copy()
    p0[0] = -p0[0]  # behind lens 0
    b = SightingBatch(p0, batch.uv, batch.sigma)
    f = revised_factor(LENS_KEY, SENSOR_KEY, CAL_KEY, b)
    values = _values(0)
    e = f.unwhitenedError(values).reshape(-1, 2)
    np.testing.assert_allclose(e[0], [2 * HEAD.fx[0]] * 2)
    A = f.linearize(values).jacobian()[0]
    assert np.all(A[:2] == 0) and np.any(A[2:] != 0)


def test_tiny_graph_recovers_view_calibration_and_axis_offset():
    """Two views of lens 0 / sensor 0 and 1 at three distances, known c and R, unknown K' of one
    view and the axis offset: LM recovers them from a perturbed start."""
    rng = np.random.default_rng(11)
    delta_true = 4e-4
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for view, (lk, sk, ck) in ((0, (10, 20, 30)), (6, (10, 21, 31))):
        for d in (0.6, 1.0, 1.4):
            batch = _batch(view, rng, n=30, distance=d, delta=delta_true)
            graph.add(revised_factor(lk, sk, ck, batch, AXIS_KEY))
        if not values.exists(lk):
            values.insert(lk, HEAD.lens_centres[0])
            graph.add(gtsam.NonlinearEqualityPoint3(lk, HEAD.lens_centres[0]))
        values.insert(sk, gtsam.Rot3(HEAD.sensor_rotations[hd.VIEW_SENSOR[view]]))
        graph.add(
            gtsam.NonlinearEqualityRot3(sk, gtsam.Rot3(HEAD.sensor_rotations[hd.VIEW_SENSOR[view]]))
        )
        cal = np.array(HEAD.calibration(view)) + np.array([0.3, -0.2, 0.05, 0.1, -0.1])
        values.insert(ck, gtsam.Cal3_S2(*cal))
    values.insert(AXIS_KEY, np.array([0.0]))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    assert graph.error(result) < 1e-12
    assert abs(result.atVector(AXIS_KEY)[0] - delta_true) < 1e-9
    for view, ck in ((0, 30), (6, 31)):
        np.testing.assert_allclose(result.atCal3_S2(ck).vector(), HEAD.calibration(view), atol=1e-7)


def test_tiny_graph_recovers_lens_centre_and_sensor_rotation():
    rng = np.random.default_rng(12)
    view = 3
    graph = gtsam.NonlinearFactorGraph()
    for d in (0.6, 1.0, 1.4):
        graph.add(revised_factor(LENS_KEY, SENSOR_KEY, CAL_KEY, _batch(view, rng, 40, d)))
    graph.add(gtsam.NonlinearEqualityCal3_S2(CAL_KEY, gtsam.Cal3_S2(*HEAD.calibration(view))))
    values = _values(view)
    values.update(LENS_KEY, values.atPoint3(LENS_KEY) + np.array([3e-4, -2e-4, 1e-4]))
    values.update(
        SENSOR_KEY,
        gtsam.Rot3(
            so3_exp(np.array([1e-3, -2e-3, 3e-3]))
            @ rot_z(0.0)
            @ HEAD.sensor_rotations[hd.VIEW_SENSOR[view]]
        ),
    )
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    np.testing.assert_allclose(result.atPoint3(LENS_KEY), HEAD.lens_centres[3], atol=1e-9)
    R = result.atRot3(SENSOR_KEY).matrix()
    np.testing.assert_allclose(R, HEAD.sensor_rotations[3], atol=1e-9)

"""Every projection path against the one reference, ``head.project`` (uv, depth, Jacobians in
GTSAM's Pose3 tangent [omega, v], w.r.t. the LED in W), and the one behind-the-camera rule
(``head.behind_camera_error``: 2 fx of the view per axis, zero Jacobians) for every factor.

Paths: GTSAM's C++ ``GenericProjectionFactorCal3_S2`` with ``Cal3_S2`` + ``body_P_sensor``
(calibration), the scalar ``kernels.project_one`` (SCAAT, the iSAM2 gate), the tracking factors
(``projection_error_world`` at its state, ``projection_error_interp`` at the later state), and
the intrinsics' ``factors.intrinsics.project_revised`` (head-frame points). Tolerances: the paths
do the same arithmetic in another order, so uv agree to ~1e-15 (normalized units of order 1)
and Jacobians (entries up to ~10) to ~1e-13; 1e-11 / 1e-9 relative leave room and still catch
any wrong term (which would be of order 1e-3 or more)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from hiball_graph import head as hd
from hiball_graph import keys
from hiball_graph.factors.interpolation import (
    gp_interpolation_coefficients,
    projection_error_interp,
    projection_factor_interp,
)
from hiball_graph.factors.intrinsics import SightingBatch, project_revised, revised_factor
from hiball_graph.factors.projection import projection_factor, sighting_noise, view_cameras
from hiball_graph.factors.tracking_projection import projection_error_world, projection_factor_world
from hiball_graph.geometry import quat_from_rotation, skew, so3_exp
from hiball_graph.kernels import ViewConstants, project_one

MODEL = hd.nominal_head()
CAMS = view_cameras(MODEL)
VC = ViewConstants(MODEL)
UV_ATOL = 1e-11
JAC_RTOL = 1e-9


def _case(seed: int):
    """A random head pose and an LED 1.2-1.8 m out along a random view's axis, slightly off it."""
    rng = np.random.default_rng(seed)
    view = int(rng.integers(0, hd.N_VIEWS))
    R = so3_exp(rng.normal(0, 0.3, 3))
    t = np.array([2.0, 3.0, -1.5]) + rng.normal(0, 0.2, 3)
    ax = R @ MODEL.view_rotations[view].T @ np.array([*rng.uniform(-0.04, 0.04, 2), 1.0])
    p = R @ MODEL.view_centres[view] + t + rng.uniform(1.2, 1.8) * ax / np.linalg.norm(ax)
    return view, R, t, p


def _pose3(R, t) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(R), gtsam.Point3(*t))


# each path: (view, R, t, p_W) -> (uv (2,), depth or None, J_pose (2, 6), J_point (2, 3) or None)
def _cpp_factor(view, R, t, p):
    sigma = np.array([1e-4, 2e-4])
    f = projection_factor(CAMS, view, [0.0, 0.0], sighting_noise(sigma), keys.X(0), keys.L(0))
    values = gtsam.Values()
    values.insert(keys.X(0), _pose3(R, t))
    values.insert(keys.L(0), p)
    A = f.linearize(values).jacobian()[0] * sigma[:, None]  # unwhiten
    return f.unwhitenedError(values), None, A[:, :6], A[:, 6:]


def _kernel(view, R, t, p):
    q = tuple(quat_from_rotation(R).tolist())
    uv, depth, H = project_one(VC, view, q, t.tolist(), p.tolist())
    H = np.array(H).reshape(2, 6)  # [d/d p (W), d/d theta (body)]
    return np.array(uv), depth, np.hstack([H[:, 3:6], H[:, 0:3] @ R]), -H[:, 0:3]


def _tracking_factor(view, R, t, p):
    err, JX, _, Jd = projection_error_world(
        VC, [view], p[None], np.zeros((1, 2)), _pose3(R, t), np.zeros(6), [0.0], jacobians=True
    )
    return err, None, JX, Jd[0]


def _interp_factor(view, R, t, p):
    """At s = dt the interpolated pose is the later state's."""
    X2 = _pose3(R, t)
    X1 = X2.retract(np.full(6, 1e-3))
    coef = gp_interpolation_coefficients(np.array([0.002]), 0.002)
    err, J = projection_error_interp(
        VC, [view], p[None], np.zeros((1, 2)), X1, np.zeros(6), X2, np.zeros(6), coef, True
    )
    return err, None, J[2], None


def _intrinsics(view, R, t, p):
    p_H = R.T @ (p - t)
    uv, depth, J = project_revised(
        p_H[None],
        MODEL.view_centres[view],
        MODEL.view_rotations[view],
        np.array(MODEL.calibration(view)),
        jacobians=True,
    )
    Jp = J["p"][0]  # d uv / d p_H
    return uv[0], depth[0], np.hstack([Jp @ skew(p_H), -Jp]), Jp @ R.T


PATHS = {
    "gtsam C++ Cal3_S2 + body_P_sensor": _cpp_factor,
    "kernels.project_one": _kernel,
    "tracking projection_error_world": _tracking_factor,
    "tracking projection_error_interp": _interp_factor,
    "factors.intrinsics.project_revised": _intrinsics,
}


@pytest.mark.parametrize("path", list(PATHS))
def test_every_projection_path_equals_head_project(path):
    for seed in range(12):
        view, R, t, p = _case(seed)
        ref = hd.project(MODEL, [view], R, t, p[None], jacobians=True)
        uv, depth, J_pose, J_point = PATHS[path](view, R, t, p)
        assert ref.depth[0] > 1.0
        np.testing.assert_allclose(uv, ref.uv[0], rtol=0, atol=UV_ATOL)
        if depth is not None:
            assert depth == pytest.approx(ref.depth[0], rel=1e-12)
        scale = np.max(np.abs(ref.J_pose[0]))
        np.testing.assert_allclose(J_pose, ref.J_pose[0], rtol=0, atol=JAC_RTOL * scale)
        if J_point is not None:
            np.testing.assert_allclose(J_point, ref.J_point[0], rtol=0, atol=JAC_RTOL * scale)


# -- behind the camera: one rule ------------------------------------------------------------------
R_UP, T_UP = np.eye(3), np.array([1.0, 1.0, -1.5])
BELOW = np.array([1.0, 1.0, -3.0])  # under an upright head: behind lens 0 (view 0)


def _behind_cpp():
    f = projection_factor(CAMS, 0, [0.1, -0.2], sighting_noise([1e-4, 1e-4]), keys.X(0), keys.L(0))
    values = gtsam.Values()
    values.insert(keys.X(0), _pose3(R_UP, T_UP))
    values.insert(keys.L(0), BELOW)
    return f.unwhitenedError(values), [f.linearize(values).jacobian()[0]]


def _behind_tracking():
    err, JX, JV, Jd = projection_error_world(
        VC, [0], BELOW[None], np.array([[0.1, -0.2]]), _pose3(R_UP, T_UP), np.ones(6), [-1e-3], True
    )
    return err, [JX, JV, Jd]


def _behind_interp():
    X = _pose3(R_UP, T_UP)
    coef = gp_interpolation_coefficients(np.array([0.001]), 0.002)
    err, J = projection_error_interp(
        VC, [0], BELOW[None], np.array([[0.1, -0.2]]), X, np.zeros(6), X, np.zeros(6), coef, True
    )
    return err, J


def _behind_intrinsics():
    batch = SightingBatch(R_UP.T @ (BELOW - T_UP), [0.1, -0.2], [1e-4, 1e-4])
    c, s, k = keys.lens_centre(0), keys.sensor_rotation(0), keys.view_calibration(0)
    f = revised_factor(c, s, k, batch)
    values = gtsam.Values()
    values.insert(c, MODEL.view_centres[0])
    values.insert(s, gtsam.Rot3(MODEL.view_rotations[0]))
    values.insert(k, gtsam.Cal3_S2(*MODEL.calibration(0)))
    return f.unwhitenedError(values), [f.linearize(values).jacobian()[0]]


BEHIND = {
    "gtsam C++ factor": _behind_cpp,
    "tracking projection_factor_world": _behind_tracking,
    "tracking projection_factor_interp": _behind_interp,
    "intrinsics revised_factor": _behind_intrinsics,
}


@pytest.mark.parametrize("path", list(BEHIND))
def test_behind_the_camera_is_one_rule(path):
    assert hd.project(MODEL, [0], R_UP, T_UP, BELOW[None]).depth[0] < 0
    err, jacobians = BEHIND[path]()
    np.testing.assert_allclose(err, [hd.behind_camera_error(MODEL.fx[0])] * 2, rtol=1e-12)
    assert hd.behind_camera_error(MODEL.fx[0]) == 2 * MODEL.fx[0]
    for J in jacobians:
        assert not np.any(J)


def test_kernel_behind_the_camera_returns_nan_and_zero_jacobian():
    """The scalar kernel leaves the rule to its callers (factors apply it, filters reject)."""
    q = tuple(quat_from_rotation(R_UP).tolist())
    uv, depth, H = project_one(VC, 0, q, T_UP.tolist(), BELOW.tolist())
    assert depth < 0 and np.all(np.isnan(uv)) and not any(H)


def test_tracking_factors_apply_the_rule_at_factor_level():
    """The GTSAM factor objects (not only their error functions) give the rule."""
    values = gtsam.Values()
    values.insert(keys.X(0), _pose3(R_UP, T_UP))
    values.insert(keys.V(0), np.zeros(6))
    values.insert(keys.X(1), _pose3(R_UP, T_UP))
    values.insert(keys.V(1), np.zeros(6))
    uv, sig = np.array([[0.1, -0.2]]), np.array([1e-4])
    for f in (
        projection_factor_world(VC, [0], BELOW[None], uv, sig, keys.X(1), keys.V(1), [0.0]),
        projection_factor_interp(
            VC, [0], BELOW[None], uv, sig, keys.X(0), keys.V(0), keys.X(1), keys.V(1), [1e-3], 2e-3
        ),
    ):
        np.testing.assert_allclose(f.unwhitenedError(values), [2 * MODEL.fx[0]] * 2, rtol=1e-12)
        lin = f.linearize(values)
        assert not np.any(lin.jacobian()[0])

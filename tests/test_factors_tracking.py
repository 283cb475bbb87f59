"""Tests of factors/tracking.py: errors at the truth, Jacobians vs central differences, tiny graphs."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from hiball_graph import keys
from hiball_graph.ceiling import CeilingLayout, nominal_map
from hiball_graph.factors.tracking import (
    BEHIND_ERROR,
    constant_velocity_covariance,
    constant_velocity_error,
    constant_velocity_factor,
    projection_error,
    projection_factor,
)
from hiball_graph.geometry import so3_exp
from hiball_graph.head import nominal_head, project
from hiball_graph.visibility import visible_sightings

MODEL = nominal_head()
LAYOUT = CeilingLayout(n_rows=12, strips_per_row=3)
LEDS = nominal_map(LAYOUT)
# Relative tolerance of the Jacobians: central differences with h = 1e-6 have truncation error
# ~h^2 |h'''| and rounding ~1e-16 / h; both are below 1e-7 of the Jacobian's scale here.
JAC_RTOL = 1e-6


def _pose(rng: np.random.Generator) -> gtsam.Pose3:
    R = so3_exp(rng.normal(0, 0.15, 3))
    t = np.array([1.0, 1.1, -1.5]) + rng.normal(0, 0.05, 3)
    return gtsam.Pose3(gtsam.Rot3(R), t)


def _seen(pose: gtsam.Pose3, n: int, rng: np.random.Generator):
    s = visible_sightings(MODEL, pose.rotation().matrix(), pose.translation(), LEDS, LAYOUT)
    assert len(s) >= n
    pick = rng.choice(len(s), n, replace=False)
    return s.views[pick], s.led_ids[pick], s.uv[pick]


def _numeric(f, x0: np.ndarray, h: float = 1e-6) -> np.ndarray:
    cols = []
    for k in range(len(x0)):
        d = np.zeros(len(x0))
        d[k] = h
        cols.append((f(x0 + d) - f(x0 - d)) / (2 * h))
    return np.stack(cols, axis=1)


def test_projection_error_zero_at_truth_and_matches_head_project():
    rng = np.random.default_rng(1)
    pose = _pose(rng)
    views, leds, uv = _seen(pose, 5, rng)
    err, _, _ = projection_error(MODEL, views, LEDS[leds], uv, pose)
    assert np.max(np.abs(err)) < 1e-12
    # hand-made offset: shifting the measurement shifts the error by the same amount
    err2, _, _ = projection_error(MODEL, views, LEDS[leds], uv + 0.01, pose)
    assert np.allclose(err2, -0.01, atol=1e-12)


def test_projection_with_time_offset_equals_pose_at_sighting_time():
    rng = np.random.default_rng(2)
    pose = _pose(rng)
    twist = np.array([0.5, -1.0, 2.0, 0.3, -0.6, 0.2])
    tau = np.array([-0.004, -0.002, 0.0])
    views, leds, _ = _seen(pose, 3, rng)
    for k in range(3):
        Xs = pose.compose(gtsam.Pose3.Expmap(tau[k] * twist))
        uv = project(
            MODEL, views[k : k + 1], Xs.rotation().matrix(), Xs.translation(), LEDS[leds[k : k + 1]]
        ).uv
        err, _, _ = projection_error(
            MODEL, views[k : k + 1], LEDS[leds[k : k + 1]], uv, pose, twist, tau[k : k + 1]
        )
        assert np.max(np.abs(err)) < 1e-12


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_projection_jacobians_central_differences(seed):
    rng = np.random.default_rng(seed)
    pose = _pose(rng)
    twist = rng.normal(0, 1.0, 6)
    tau = rng.uniform(-0.005, 0.0, 4)
    views, leds, uv = _seen(pose, 4, rng)
    P = LEDS[leds]
    _, JX, JV = projection_error(MODEL, views, P, uv, pose, twist, tau, jacobians=True)
    nX = _numeric(
        lambda d: projection_error(MODEL, views, P, uv, pose.retract(d), twist, tau)[0], np.zeros(6)
    )
    nV = _numeric(lambda v: projection_error(MODEL, views, P, uv, pose, v, tau)[0], twist)
    scale = np.max(np.abs(nX))
    assert np.max(np.abs(JX - nX)) < JAC_RTOL * scale
    assert np.max(np.abs(JV - nV)) < JAC_RTOL * max(np.max(np.abs(nV)), 1e-12)


def test_projection_behind_lens_is_constant_with_zero_jacobian():
    pose = gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 1.0, -1.5]))
    below = np.array([[1.0, 1.0, -3.0]])  # an "LED" under the head: behind lens 0
    err, JX, _ = projection_error(
        MODEL, np.array([0]), below, np.zeros((1, 2)), pose, jacobians=True
    )
    assert np.all(err == BEHIND_ERROR)
    assert np.all(JX == 0.0)


def test_constant_velocity_error_zero_on_screw_motion():
    rng = np.random.default_rng(6)
    X1 = _pose(rng)
    V = np.array([0.3, -0.2, 1.5, 0.4, 0.1, -0.3])
    dt = 0.005
    X2 = X1.compose(gtsam.Pose3.Expmap(dt * V))
    err, _ = constant_velocity_error(X1, V, X2, V, dt)
    assert np.max(np.abs(err)) < 1e-12


@pytest.mark.parametrize("seed", [7, 8])
def test_constant_velocity_jacobians_central_differences(seed):
    rng = np.random.default_rng(seed)
    X1 = _pose(rng)
    X2 = X1.compose(gtsam.Pose3.Expmap(rng.normal(0, 0.05, 6)))
    V1, V2 = rng.normal(0, 1, 6), rng.normal(0, 1, 6)
    dt = 0.01
    _, J = constant_velocity_error(X1, V1, X2, V2, dt, jacobians=True)
    n = [
        _numeric(lambda d: constant_velocity_error(X1.retract(d), V1, X2, V2, dt)[0], np.zeros(6)),
        _numeric(lambda v: constant_velocity_error(X1, v, X2, V2, dt)[0], V1),
        _numeric(lambda d: constant_velocity_error(X1, V1, X2.retract(d), V2, dt)[0], np.zeros(6)),
        _numeric(lambda v: constant_velocity_error(X1, V1, X2, v, dt)[0], V2),
    ]
    for Ja, Jn in zip(J, n):
        assert np.max(np.abs(Ja - Jn)) < JAC_RTOL * max(1.0, np.max(np.abs(Jn)))


def test_constant_velocity_covariance_blocks():
    q = np.arange(1.0, 7.0)
    Q = constant_velocity_covariance(0.1, q)
    assert np.allclose(np.diag(Q)[:6], 0.1**3 / 3 * q)
    assert np.allclose(np.diag(Q)[6:], 0.1 * q)
    assert np.allclose(Q[0, 6], 0.1**2 / 2 * q[0])
    assert np.all(np.linalg.eigvalsh(Q) > 0)


def test_tiny_graph_recovers_pose_from_exact_sightings():
    """One pose, 12 exact sightings, wrong initial guess: the optimum is the truth."""
    rng = np.random.default_rng(9)
    truth = _pose(rng)
    views, leds, uv = _seen(truth, 12, rng)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(projection_factor(MODEL, views, LEDS[leds], uv, np.full(12, 1e-3), keys.X(0)))
    init = gtsam.Values()
    init.insert(keys.X(0), truth.retract(np.array([0.01, -0.02, 0.01, 0.02, 0.01, -0.03])))
    result = gtsam.LevenbergMarquardtOptimizer(graph, init).optimize()
    est = result.atPose3(keys.X(0))
    assert np.linalg.norm(est.translation() - truth.translation()) < 1e-9
    assert np.linalg.norm(gtsam.Rot3.Logmap(est.rotation().between(truth.rotation()))) < 1e-9


def test_tiny_graph_two_states_recovers_twist():
    """Two states 10 ms apart joined by the motion factor, sightings at offsets on each: the
    exact screw motion (poses and twist) is a zero-error solution and the optimizer finds it."""
    rng = np.random.default_rng(10)
    X0 = _pose(rng)
    V = np.array([0.4, -0.3, 1.2, 0.5, -0.2, 0.1])
    dt = 0.01
    X1 = X0.compose(gtsam.Pose3.Expmap(dt * V))
    graph = gtsam.NonlinearFactorGraph()
    q = np.full(6, 1.0)
    graph.add(constant_velocity_factor(keys.X(0), keys.V(0), keys.X(1), keys.V(1), dt, q))
    for i, X in enumerate((X0, X1)):
        tau = np.linspace(-0.004, 0.0, 10)
        views, leds, _ = _seen(X, 10, rng)
        uv = np.vstack(
            [
                project(
                    MODEL,
                    views[k : k + 1],
                    *(lambda P: (P.rotation().matrix(), P.translation()))(
                        X.compose(gtsam.Pose3.Expmap(tau[k] * V))
                    ),
                    LEDS[leds[k : k + 1]],
                ).uv
                for k in range(10)
            ]
        )
        graph.add(
            projection_factor(
                MODEL, views, LEDS[leds], uv, np.full(10, 1e-3), keys.X(i), keys.V(i), tau
            )
        )
    init = gtsam.Values()
    init.insert(keys.X(0), X0.retract(np.full(6, 0.003)))
    init.insert(keys.X(1), X1.retract(np.full(6, -0.003)))
    init.insert(keys.V(0), np.zeros(6))
    init.insert(keys.V(1), np.zeros(6))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-15)
    params.setAbsoluteErrorTol(1e-20)
    result = gtsam.LevenbergMarquardtOptimizer(graph, init, params).optimize()
    assert graph.error(result) < 1e-12
    for i, X in enumerate((X0, X1)):
        assert np.linalg.norm(result.atPose3(keys.X(i)).translation() - X.translation()) < 1e-8
        assert np.allclose(result.atVector(keys.V(i)), V, atol=1e-4)


# -- world motion model (V = [body omega, v in W], SCAAT's) ---------------------------------------
from hiball_graph.factors.tracking import (  # noqa: E402
    constant_velocity_error_world,
    constant_velocity_factor_world,
    projection_error_world,
    projection_factor_world,
)
from hiball_graph.tracking.common import ViewConstants  # noqa: E402

VC = ViewConstants(MODEL)


def _world_pose_at(pose: gtsam.Pose3, twist: np.ndarray, tau: float) -> gtsam.Pose3:
    R = pose.rotation().matrix() @ so3_exp(tau * twist[:3])
    return gtsam.Pose3(gtsam.Rot3(R), pose.translation() + tau * twist[3:])


def test_world_projection_equals_head_project_at_the_sighting_time():
    rng = np.random.default_rng(21)
    pose = _pose(rng)
    twist = np.array([0.5, -1.0, 2.0, 0.3, -0.6, 0.2])
    tau = np.array([-0.004, -0.002, 0.0])
    views, leds, _ = _seen(pose, 3, rng)
    uv = np.vstack(
        [
            project(
                MODEL,
                views[k : k + 1],
                *(lambda P: (P.rotation().matrix(), P.translation()))(
                    _world_pose_at(pose, twist, tau[k])
                ),
                LEDS[leds[k : k + 1]],
            ).uv
            for k in range(3)
        ]
    )
    err, *_ = projection_error_world(VC, views, LEDS[leds], uv, pose, twist, tau)
    assert np.max(np.abs(err)) < 1e-12
    err2, *_ = projection_error_world(VC, views, LEDS[leds], uv + 0.01, pose, twist, tau)
    assert np.allclose(err2, -0.01, atol=1e-12)


@pytest.mark.parametrize("seed", [22, 23])
def test_world_projection_jacobians_central_differences(seed):
    rng = np.random.default_rng(seed)
    pose = _pose(rng)
    twist = rng.normal(0, 1.0, 6)
    tau = rng.uniform(-0.005, 0.0, 4)
    tau[1] = 0.0
    views, leds, uv = _seen(pose, 4, rng)
    P = LEDS[leds]
    _, JX, JV, Jd = projection_error_world(VC, views, P, uv, pose, twist, tau, jacobians=True)

    def f(pose=pose, twist=twist, P=P):
        return projection_error_world(VC, views, P, uv, pose, twist, tau)[0]

    nX = _numeric(lambda d: f(pose=pose.retract(d)), np.zeros(6))
    nV = _numeric(lambda v: f(twist=v), twist)
    assert np.max(np.abs(JX - nX)) < JAC_RTOL * np.max(np.abs(nX))
    assert np.max(np.abs(JV - nV)) < JAC_RTOL * np.max(np.abs(nV))
    for k in range(4):  # each LED moves only its own two rows

        def fk(d, k=k):
            Q = P.copy()
            Q[k] = d
            return f(P=Q)

        nd = _numeric(fk, P[k])
        assert np.max(np.abs(nd[2 * k : 2 * k + 2] - Jd[k])) < JAC_RTOL * np.max(np.abs(nd))
        assert np.max(np.abs(np.delete(nd, [2 * k, 2 * k + 1], axis=0))) < 1e-9


def test_world_constant_velocity_zero_on_decoupled_motion_and_jacobians():
    rng = np.random.default_rng(24)
    X1 = _pose(rng)
    V = np.array([0.3, -0.2, 1.5, 0.4, 0.1, -0.3])
    dt = 0.005
    err, _ = constant_velocity_error_world(X1, V, _world_pose_at(X1, V, dt), V, dt)
    assert np.max(np.abs(err)) < 1e-12
    # the screw model would call this motion accelerated: the two models differ
    err_screw, _ = constant_velocity_error(X1, V, _world_pose_at(X1, V, dt), V, dt)
    assert np.max(np.abs(err_screw)) > 1e-6
    X2 = X1.compose(gtsam.Pose3.Expmap(rng.normal(0, 0.05, 6)))
    V1, V2 = rng.normal(0, 1, 6), rng.normal(0, 1, 6)
    _, J = constant_velocity_error_world(X1, V1, X2, V2, dt, jacobians=True)
    n = [
        _numeric(lambda d: constant_velocity_error_world(X1.retract(d), V1, X2, V2, dt)[0], np.zeros(6)),
        _numeric(lambda v: constant_velocity_error_world(X1, v, X2, V2, dt)[0], V1),
        _numeric(lambda d: constant_velocity_error_world(X1, V1, X2.retract(d), V2, dt)[0], np.zeros(6)),
        _numeric(lambda v: constant_velocity_error_world(X1, V1, X2, v, dt)[0], V2),
    ]  # fmt: skip
    for Ja, Jn in zip(J, n):
        assert np.max(np.abs(Ja - Jn)) < JAC_RTOL * max(1.0, np.max(np.abs(Jn)))


def test_world_factors_tiny_graph_recovers_motion_and_a_displaced_led():
    """Two states joined by the world motion factor, exact sightings; one LED is a variable
    whose prior is 2 mm off (sigma 5 mm): the optimum is the truth, LED included."""
    rng = np.random.default_rng(25)
    X0 = _pose(rng)
    V = np.array([0.4, -0.3, 1.2, 0.5, -0.2, 0.1])
    dt = 0.01
    X1 = _world_pose_at(X0, V, dt)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(
        constant_velocity_factor_world(keys.X(0), keys.V(0), keys.X(1), keys.V(1), dt, np.ones(6))
    )
    tau = np.linspace(-0.004, 0.0, 10)
    views0, leds0, _ = _seen(X0, 10, rng)
    free = int(leds0[0])
    init = gtsam.Values()
    for i, X in enumerate((X0, X1)):
        views, leds = (views0, leds0) if i == 0 else _seen(X, 10, rng)[:2]
        uv = np.vstack(
            [
                project(
                    MODEL,
                    views[k : k + 1],
                    *(lambda P: (P.rotation().matrix(), P.translation()))(
                        _world_pose_at(X, V, tau[k])
                    ),
                    LEDS[leds[k : k + 1]],
                ).uv
                for k in range(10)
            ]
        )
        if i == 0:  # sightings of the free LED at several times (the same LED, repeated)
            views, uv = views.copy(), uv.copy()
            lk = [keys.L(free)] + [keys.L(int(j)) for j in leds[1:]]
            for j in set(int(j) for j in leds):
                init.insert(keys.L(j), LEDS[j] + (0.002 if j == free else 0.0))
                sig = 5e-3 if j == free else 1e-9
                graph.add(
                    gtsam.PriorFactorPoint3(
                        keys.L(j),
                        LEDS[j] + (np.array([0.002, 0, 0]) if j == free else 0.0),
                        gtsam.noiseModel.Isotropic.Sigma(3, sig),
                    )
                )
            f = projection_factor_world(
                VC, views, LEDS[leds], uv, np.full(10, 1e-3), keys.X(i), keys.V(i), tau, lk
            )
        else:
            f = projection_factor_world(
                VC, views, LEDS[leds], uv, np.full(10, 1e-3), keys.X(i), keys.V(i), tau
            )
        graph.add(f)
    init.insert(keys.X(0), X0.retract(np.full(6, 0.002)))
    init.insert(keys.X(1), X1.retract(np.full(6, -0.002)))
    init.insert(keys.V(0), np.zeros(6))
    init.insert(keys.V(1), np.zeros(6))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-15)
    params.setAbsoluteErrorTol(1e-20)
    result = gtsam.LevenbergMarquardtOptimizer(graph, init, params).optimize()
    # One exact sighting fixes the LED across its ray (the prior, 2 mm off at 5 mm sigma, keeps
    # it along the ray): the across-ray error shrinks > 10x; the poses move by the micrometres
    # that this compromise costs.
    ray = LEDS[free] - (X0.transformFrom(MODEL.view_centres[views0[0]]))
    ray /= np.linalg.norm(ray)
    e = result.atPoint3(keys.L(free)) - LEDS[free]
    e0 = np.array([0.002, 0.0, 0.0])
    assert np.linalg.norm(e - ray * (ray @ e)) < 0.1 * np.linalg.norm(e0 - ray * (ray @ e0))
    assert np.linalg.norm(e) < np.linalg.norm(e0)
    for i, X in enumerate((X0, X1)):
        assert np.linalg.norm(result.atPose3(keys.X(i)).translation() - X.translation()) < 2e-5


# -- interpolated sightings between two states ---------------------------------------------------
from hiball_graph.factors.tracking import (  # noqa: E402
    gp_interpolation_coefficients,
    projection_error_interp,
)


def test_gp_interpolation_coefficients_limits_and_constant_velocity():
    dt = 0.002
    c = gp_interpolation_coefficients(np.array([1e-12, dt / 2, dt]), dt)
    assert np.allclose(c[0], [1, 0, 0, 0], atol=1e-6)  # at state i
    assert np.allclose(c[2], [0, 0, 1, 0], atol=1e-9)  # at state j
    # a constant-velocity path is reproduced exactly: x(s) = x_i + s v for x_j = x_i + dt v
    xi, v = 0.3, -1.7
    x = c[:, 0] * xi + c[:, 1] * v + c[:, 2] * (xi + dt * v) + c[:, 3] * v
    assert np.allclose(x, xi + np.array([0, dt / 2, dt]) * v, atol=1e-12)


@pytest.mark.parametrize("seed", [26, 27])
def test_interpolated_projection_zero_on_constant_motion_and_jacobians(seed):
    rng = np.random.default_rng(seed)
    X1 = _pose(rng)
    V = rng.normal(0, 1.0, 6)
    dt = 0.002
    X2 = _world_pose_at(X1, V, dt)
    s = np.array([0.0005, 0.001, 0.0015, 0.002])
    coef = gp_interpolation_coefficients(s, dt)
    views, leds, _ = _seen(X1, 4, rng)
    P = LEDS[leds]
    uv = np.vstack(
        [
            project(
                MODEL,
                views[k : k + 1],
                *(lambda Q: (Q.rotation().matrix(), Q.translation()))(_world_pose_at(X1, V, s[k])),
                P[k : k + 1],
            ).uv
            for k in range(4)
        ]
    )
    err, _ = projection_error_interp(VC, views, P, uv, X1, V, X2, V, coef)
    assert np.max(np.abs(err)) < 1e-9  # constant motion: the interpolation is exact
    V1, V2 = V + rng.normal(0, 0.3, 6), V + rng.normal(0, 0.3, 6)
    X2b = X2.retract(rng.normal(0, 1e-3, 6))
    _, J = projection_error_interp(VC, views, P, uv, X1, V1, X2b, V2, coef, jacobians=True)

    def f(X1=X1, V1=V1, X2=X2b, V2=V2):
        return projection_error_interp(VC, views, P, uv, X1, V1, X2, V2, coef)[0]

    n = [
        _numeric(lambda d: f(X1=X1.retract(d)), np.zeros(6)),
        _numeric(lambda v: f(V1=v), V1),
        _numeric(lambda d: f(X2=X2b.retract(d)), np.zeros(6)),
        _numeric(lambda v: f(V2=v), V2),
    ]
    # The rotation chain uses first-order composition (Exp(a) Exp(b) ~ Exp(a + J_r b)) at
    # |phi| ~ 3e-3 rad: measured errors <= 3e-7 of the scale, so 1e-5 here (1e-6 elsewhere).
    for Ja, Jn in zip(J, n):
        assert np.max(np.abs(Ja - Jn)) < 1e-5 * max(np.max(np.abs(Jn)), 1e-9)

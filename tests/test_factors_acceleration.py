"""Tests of the constant-acceleration (white-jerk) tracker factors (factors/motion.py and
factors/interpolation.py ``*_ca``): zero on constant-acceleration motion, Jacobians vs central
differences, covariance blocks, a tiny graph with a known solution."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from tracking_factor_scene import JAC_RTOL, LEDS, MODEL, VC, exact_lm, numeric, random_pose, seen

from hiball_graph import keys
from hiball_graph.factors.interpolation import (
    gp_interpolation_coefficients_ca,
    projection_error_interp_ca,
    projection_factor_interp_ca,
)
from hiball_graph.factors.motion import (
    constant_acceleration_covariance,
    constant_acceleration_error_world,
    constant_acceleration_factor_world,
)
from hiball_graph.geometry import so3_exp
from hiball_graph.head import project


def ca_state_at(X: gtsam.Pose3, V: np.ndarray, A: np.ndarray, tau: float):
    """The constant-acceleration model's (pose, twist) tau s after (X, V, A)."""
    R = X.rotation().matrix() @ so3_exp(tau * V[:3] + tau * tau / 2 * A[:3])
    p = X.translation() + tau * V[3:] + tau * tau / 2 * A[3:]
    return gtsam.Pose3(gtsam.Rot3(R), p), V + tau * A


def ca_uv(views, P, X, V, A, taus) -> np.ndarray:
    out = []
    for k in range(len(views)):
        Xk, _ = ca_state_at(X, V, A, taus[k])
        out.append(
            project(
                MODEL, views[k : k + 1], Xk.rotation().matrix(), Xk.translation(), P[k : k + 1]
            ).uv
        )
    return np.vstack(out)


def _motion(rng):
    V = np.array([3.0, -2.0, 8.0, 1.5, 0.4, -2.0])  # agile: rad/s, m/s
    A = np.array([40.0, -25.0, 60.0, 12.0, -8.0, 20.0])  # rad/s^2, m/s^2
    return random_pose(rng), V, A


def test_constant_acceleration_motion_zero_on_its_model_and_jacobians():
    rng = np.random.default_rng(31)
    X1, V, A = _motion(rng)
    dt = 0.002
    X2, V2 = ca_state_at(X1, V, A, dt)
    err, _ = constant_acceleration_error_world(X1, V, A, X2, V2, A, dt)
    assert np.max(np.abs(err)) < 1e-12
    X2 = X2.compose(gtsam.Pose3.Expmap(rng.normal(0, 0.05, 6)))
    V1, A1, V2, A2 = (rng.normal(0, 1, 6) for _ in range(4))
    _, J = constant_acceleration_error_world(X1, V1, A1, X2, V2, A2, dt, jacobians=True)

    def f(X1=X1, V1=V1, A1=A1, X2=X2, V2=V2, A2=A2):
        return constant_acceleration_error_world(X1, V1, A1, X2, V2, A2, dt)[0]

    z = np.zeros(6)
    n = [
        numeric(lambda d: f(X1=X1.retract(d)), z),
        numeric(lambda v: f(V1=v), V1),
        numeric(lambda v: f(A1=v), A1),
        numeric(lambda d: f(X2=X2.retract(d)), z),
        numeric(lambda v: f(V2=v), V2),
        numeric(lambda v: f(A2=v), A2),
    ]
    for Ja, Jn in zip(J, n):
        assert np.max(np.abs(Ja - Jn)) < JAC_RTOL * max(1.0, np.max(np.abs(Jn)))


def test_constant_acceleration_covariance_blocks():
    q = np.arange(1.0, 7.0)
    dt = 0.1
    Q = constant_acceleration_covariance(dt, q)
    assert np.allclose(np.diag(Q)[:6], dt**5 / 20 * q)
    assert np.allclose(np.diag(Q)[6:12], dt**3 / 3 * q)
    assert np.allclose(np.diag(Q)[12:], dt * q)
    assert np.allclose(Q[0, 12], dt**3 / 6 * q[0])
    assert np.all(np.linalg.eigvalsh(Q) > 0)


def test_gp_coefficients_ca_limits_and_quadratic_path():
    dt = 0.002
    s = np.array([1e-12, dt / 3, dt / 2, dt])
    c = gp_interpolation_coefficients_ca(s, dt)
    assert np.allclose(c[0], [1, 0, 0, 0, 0, 0], atol=1e-6)
    assert np.allclose(c[-1], [0, 0, 0, 1, 0, 0], atol=1e-9)
    x, v, a = 0.3, -1.7, 25.0  # a constant-acceleration path is reproduced exactly
    xj, vj = x + dt * v + dt * dt / 2 * a, v + dt * a
    got = c[:, 0] * x + c[:, 1] * v + c[:, 2] * a + c[:, 3] * xj + c[:, 4] * vj + c[:, 5] * a
    assert np.allclose(got, x + s * v + s * s / 2 * a, atol=1e-12)


@pytest.mark.parametrize("seed", [32, 33])
def test_interpolated_ca_projection_zero_on_its_model_and_jacobians(seed):
    rng = np.random.default_rng(seed)
    X1, V, A = _motion(rng)
    dt = 0.002
    X2, V2 = ca_state_at(X1, V, A, dt)
    s = np.array([0.0005, 0.001, 0.0015, 0.002])
    coef = gp_interpolation_coefficients_ca(s, dt)
    views, leds, _ = seen(X1, 4, rng)
    P = LEDS[leds]
    uv = ca_uv(views, P, X1, V, A, s)
    err, _ = projection_error_interp_ca(VC, views, P, uv, X1, V, A, X2, V2, A, coef)
    assert np.max(np.abs(err)) < 1e-9
    args = [X1, V + rng.normal(0, 0.3, 6), A + rng.normal(0, 5, 6)]
    args += [X2.retract(rng.normal(0, 1e-3, 6)), V2 + rng.normal(0, 0.3, 6), A]
    _, J = projection_error_interp_ca(VC, views, P, uv, *args, coef, jacobians=True)

    def f(k, x):  # (central differences on A with h = 1e-2: its coefficients are ~dt^2)
        a = list(args)
        a[k] = args[k].retract(x) if k in (0, 3) else x
        return projection_error_interp_ca(VC, views, P, uv, *a, coef)[0]

    for k in range(6):
        x0 = np.zeros(6) if k in (0, 3) else args[k]
        Jn = numeric(lambda x, k=k: f(k, x), x0, h=1e-2 if k in (2, 5) else 1e-6)
        # first-order rotation composition, as for the constant-velocity interpolation
        assert np.max(np.abs(J[k] - Jn)) < 1e-5 * max(np.max(np.abs(Jn)), 1e-9)


def test_tiny_graph_ca_sightings_recover_both_states():
    """Two states joined by the white-jerk factor, exact sightings inside the interval only,
    loose priors on the first: the optimum is the true constant-acceleration motion."""
    rng = np.random.default_rng(34)
    X0, V, A = _motion(rng)
    dt = 0.01
    X1, V1 = ca_state_at(X0, V, A, dt)
    s = np.linspace(0.001, 0.009, 16)
    views, leds, _ = seen(X0, 16, rng)
    uv = ca_uv(views, LEDS[leds], X0, V, A, s)
    K = (keys.X(0), keys.V(0), keys.A(0), keys.X(1), keys.V(1), keys.A(1))
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(K[0], X0, gtsam.noiseModel.Isotropic.Sigma(6, 1e-2)))
    graph.add(gtsam.PriorFactorVector(K[1], V, gtsam.noiseModel.Isotropic.Sigma(6, 10.0)))
    graph.add(gtsam.PriorFactorVector(K[2], A, gtsam.noiseModel.Isotropic.Sigma(6, 100.0)))
    graph.add(constant_acceleration_factor_world(*K, dt, np.ones(6)))
    graph.add(projection_factor_interp_ca(VC, views, LEDS[leds], uv, np.full(16, 1e-4), K, s, dt))
    init = gtsam.Values()
    init.insert(K[0], X0.retract(np.full(6, 1e-3)))
    init.insert(K[3], X1.retract(np.full(6, -1e-3)))
    for k in (1, 2, 4, 5):
        init.insert(K[k], np.zeros(6))
    result = exact_lm(graph, init)
    for key, X in ((K[0], X0), (K[3], X1)):
        got = result.atPose3(key)
        assert np.linalg.norm(got.translation() - X.translation()) < 1e-7
        assert np.linalg.norm(gtsam.Rot3.Logmap(got.rotation().between(X.rotation()))) < 1e-7
    assert np.allclose(result.atVector(K[4]), V1, atol=1e-4)
    assert np.allclose(result.atVector(K[5]), A, atol=1e-2)

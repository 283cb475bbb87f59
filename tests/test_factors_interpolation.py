"""Tests of factors/interpolation.py (sightings interpolated between two states): exact on
constant motion, Jacobians vs central differences, a tiny graph with a known solution."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from tracking_factor_scene import (
    LEDS,
    VC,
    exact_lm,
    numeric,
    random_pose,
    seen,
    uv_at,
    world_pose_at,
)

from hiball_graph import keys
from hiball_graph.factors.interpolation import (
    gp_interpolation_coefficients,
    projection_error_interp,
    projection_factor_interp,
)
from hiball_graph.factors.motion import constant_velocity_factor_world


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
    X1 = random_pose(rng)
    V = rng.normal(0, 1.0, 6)
    dt = 0.002
    X2 = world_pose_at(X1, V, dt)
    s = np.array([0.0005, 0.001, 0.0015, 0.002])
    coef = gp_interpolation_coefficients(s, dt)
    views, leds, _ = seen(X1, 4, rng)
    P = LEDS[leds]
    uv = uv_at(views, P, X1, V, s)
    err, _ = projection_error_interp(VC, views, P, uv, X1, V, X2, V, coef)
    assert np.max(np.abs(err)) < 1e-9  # constant motion: the interpolation is exact
    V1, V2 = V + rng.normal(0, 0.3, 6), V + rng.normal(0, 0.3, 6)
    X2b = X2.retract(rng.normal(0, 1e-3, 6))
    _, J = projection_error_interp(VC, views, P, uv, X1, V1, X2b, V2, coef, jacobians=True)

    def f(X1=X1, V1=V1, X2=X2b, V2=V2):
        return projection_error_interp(VC, views, P, uv, X1, V1, X2, V2, coef)[0]

    n = [
        numeric(lambda d: f(X1=X1.retract(d)), np.zeros(6)),
        numeric(lambda v: f(V1=v), V1),
        numeric(lambda d: f(X2=X2b.retract(d)), np.zeros(6)),
        numeric(lambda v: f(V2=v), V2),
    ]
    # The rotation chain uses first-order composition (Exp(a) Exp(b) ~ Exp(a + J_r b)) at
    # |phi| ~ 3e-3 rad: measured errors <= 3e-7 of the scale, so 1e-5 here (1e-6 elsewhere).
    for Ja, Jn in zip(J, n):
        assert np.max(np.abs(Ja - Jn)) < 1e-5 * max(np.max(np.abs(Jn)), 1e-9)


def test_tiny_graph_interpolated_sightings_recover_both_states():
    """Two states dt apart joined by the motion factor, exact sightings inside the interval
    only (none at the states), a loose prior on the first: the optimum is the true motion."""
    rng = np.random.default_rng(29)
    X0 = random_pose(rng)
    V = np.array([0.4, -0.3, 1.2, 0.5, -0.2, 0.1])
    dt = 0.01
    X1 = world_pose_at(X0, V, dt)
    s = np.linspace(0.001, 0.009, 12)
    views, leds, _ = seen(X0, 12, rng)
    uv = uv_at(views, LEDS[leds], X0, V, s)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(keys.X(0), X0, gtsam.noiseModel.Isotropic.Sigma(6, 1e-2)))
    graph.add(
        constant_velocity_factor_world(keys.X(0), keys.V(0), keys.X(1), keys.V(1), dt, np.ones(6))
    )
    graph.add(
        projection_factor_interp(
            VC, views, LEDS[leds], uv, np.full(12, 1e-4), keys.X(0), keys.V(0), keys.X(1),
            keys.V(1), s, dt,
        )
    )  # fmt: skip
    init = gtsam.Values()
    init.insert(keys.X(0), X0.retract(np.full(6, 1e-3)))
    init.insert(keys.X(1), X1.retract(np.full(6, -1e-3)))
    init.insert(keys.V(0), np.zeros(6))
    init.insert(keys.V(1), np.zeros(6))
    result = exact_lm(graph, init)
    for i, X in enumerate((X0, X1)):
        assert np.linalg.norm(result.atPose3(keys.X(i)).translation() - X.translation()) < 1e-6

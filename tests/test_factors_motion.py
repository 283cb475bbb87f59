"""Tests of factors/motion.py (constant-velocity factor, world model): error zero on
constant motion, Jacobians vs central differences, covariance blocks, a tiny graph."""

from __future__ import annotations

import gtsam
import numpy as np
from tracking_factor_scene import JAC_RTOL, numeric, random_pose, world_pose_at

from hiball_graph import keys
from hiball_graph.factors.motion import (
    constant_velocity_covariance,
    constant_velocity_error_world,
    constant_velocity_factor_world,
)


def test_world_constant_velocity_zero_on_decoupled_motion_and_jacobians():
    rng = np.random.default_rng(24)
    X1 = random_pose(rng)
    V = np.array([0.3, -0.2, 1.5, 0.4, 0.1, -0.3])
    dt = 0.005
    err, _ = constant_velocity_error_world(X1, V, world_pose_at(X1, V, dt), V, dt)
    assert np.max(np.abs(err)) < 1e-12
    X2 = X1.compose(gtsam.Pose3.Expmap(rng.normal(0, 0.05, 6)))
    V1, V2 = rng.normal(0, 1, 6), rng.normal(0, 1, 6)
    _, J = constant_velocity_error_world(X1, V1, X2, V2, dt, jacobians=True)
    n = [
        numeric(lambda d: constant_velocity_error_world(X1.retract(d), V1, X2, V2, dt)[0], np.zeros(6)),
        numeric(lambda v: constant_velocity_error_world(X1, v, X2, V2, dt)[0], V1),
        numeric(lambda d: constant_velocity_error_world(X1, V1, X2.retract(d), V2, dt)[0], np.zeros(6)),
        numeric(lambda v: constant_velocity_error_world(X1, V1, X2, v, dt)[0], V2),
    ]  # fmt: skip
    for Ja, Jn in zip(J, n):
        assert np.max(np.abs(Ja - Jn)) < JAC_RTOL * max(1.0, np.max(np.abs(Jn)))


def test_constant_velocity_covariance_blocks():
    q = np.arange(1.0, 7.0)
    Q = constant_velocity_covariance(0.1, q)
    assert np.allclose(np.diag(Q)[:6], 0.1**3 / 3 * q)
    assert np.allclose(np.diag(Q)[6:], 0.1 * q)
    assert np.allclose(Q[0, 6], 0.1**2 / 2 * q[0])
    assert np.all(np.linalg.eigvalsh(Q) > 0)


def test_tiny_graph_motion_factor_carries_a_state_forward():
    """Two states joined by the motion factor, a tight prior on the first: the optimum puts the
    second at the constant-velocity prediction with the same velocity."""
    rng = np.random.default_rng(28)
    X0 = random_pose(rng)
    V = np.array([0.4, -0.3, 1.2, 0.5, -0.2, 0.1])
    dt = 0.01
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(keys.X(0), X0, gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
    graph.add(gtsam.PriorFactorVector(keys.V(0), V, gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
    graph.add(
        constant_velocity_factor_world(keys.X(0), keys.V(0), keys.X(1), keys.V(1), dt, np.ones(6))
    )
    init = gtsam.Values()
    init.insert(keys.X(0), X0)
    init.insert(keys.V(0), V)
    init.insert(keys.X(1), X0.retract(np.full(6, 0.01)))
    init.insert(keys.V(1), np.zeros(6))
    result = gtsam.LevenbergMarquardtOptimizer(graph, init).optimize()
    X1 = world_pose_at(X0, V, dt)
    assert np.linalg.norm(result.atPose3(keys.X(1)).translation() - X1.translation()) < 1e-9
    assert np.allclose(result.atVector(keys.V(1)), V, atol=1e-9)

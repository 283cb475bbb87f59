"""Bar factors: the station-translation CustomFactor (thesis eq. 4.26) and the range factor."""

from __future__ import annotations

import gtsam
import numpy as np

from hiball_graph.factors.bar import (
    bar_range_factor,
    station_translation_error,
    station_translation_factor,
)
from hiball_graph.geometry import so3_exp
from hiball_graph.keys import T, X


def _pose(rng, scale=0.3):
    return gtsam.Pose3(
        gtsam.Rot3(so3_exp(rng.normal(scale=scale, size=3))),
        gtsam.Point3(*rng.normal(scale=1.0, size=3)),
    )


def _values(X0, Xi, t):
    v = gtsam.Values()
    v.insert(X(0), X0)
    v.insert(X(1), Xi)
    v.insert(T(0, 1), np.asarray(t, dtype=float))
    return v


def _numeric(factor, values, h=1e-6):
    cols = []
    for key, dim in ((X(0), 6), (X(1), 6), (T(0, 1), 3)):
        for k in range(dim):
            d = np.zeros(dim)
            d[k] = h
            e = []
            for s in (1.0, -1.0):
                v = gtsam.Values(values)
                if dim == 6:
                    v.update(key, values.atPose3(key).retract(s * d))
                else:
                    v.update(key, values.atPoint3(key) + s * d)
                e.append(factor.unwhitenedError(v))
            cols.append((e[0] - e[1]) / (2 * h))
    return np.stack(cols, axis=1)


def test_zero_at_truth_and_hand_case():
    rng = np.random.default_rng(4)
    X0 = _pose(rng)
    t = np.array([0.25, 0.0, 0.0])
    Xi = X0.compose(gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(*t)))
    e, _ = station_translation_error(X0, Xi, t)
    assert np.max(np.abs(e)) < 1e-12
    # hand case: X0 = I, Xi = translation (0.26, 0, 0), T = (0.25, 0, 0): e = [0, 0, 0, 0.01, 0, 0]
    e, _ = station_translation_error(
        gtsam.Pose3(), gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(0.26, 0, 0)), t
    )
    np.testing.assert_allclose(e, [0, 0, 0, 0.01, 0, 0], atol=1e-15)
    # a pure yaw of 0.2 deg at station i shows up as the rotation part of the error
    yaw = np.radians(0.2)
    Xi = gtsam.Pose3(gtsam.Rot3.Yaw(yaw), gtsam.Point3(*t))
    e, _ = station_translation_error(gtsam.Pose3(), Xi, t)
    np.testing.assert_allclose(e[:3], [0, 0, yaw], atol=1e-15)


def test_jacobians_vs_central_differences():
    rng = np.random.default_rng(5)
    for _ in range(10):
        X0 = _pose(rng)
        # away from the constraint, so that the Logmap derivative is exercised
        Xi = X0.compose(_pose(rng, 0.2))
        t = rng.normal(scale=0.3, size=3)
        f = station_translation_factor(X(0), X(1), T(0, 1), 1.0, 1.0)  # unit sigmas: A = J
        values = _values(X0, Xi, t)
        A = f.linearize(values).jacobian()[0]
        # error entries O(1); h = 1e-6 central differences: truncation ~1e-12, rounding ~1e-10
        np.testing.assert_allclose(A, _numeric(f, values), atol=1e-8)


def test_tiny_constrained_graph_recovers_translation():
    """Two bar positions share T: X_i of the second follows from X_0 and the estimated T."""
    rng = np.random.default_rng(6)
    t_true = np.array([0.25, 0.01, -0.002])
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    noise6 = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
    P0 = [_pose(rng), _pose(rng)]
    truth_i = [p.compose(gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(*t_true))) for p in P0]
    # position 0: both poses known; position 1: only station 0 known
    graph.add(gtsam.PriorFactorPose3(X(0), P0[0], noise6))
    graph.add(gtsam.PriorFactorPose3(X(1), truth_i[0], noise6))
    graph.add(gtsam.PriorFactorPose3(X(2), P0[1], noise6))
    graph.add(station_translation_factor(X(0), X(1), T(0, 1), 1e-6, 1e-6))
    graph.add(station_translation_factor(X(2), X(3), T(0, 1), 1e-6, 1e-6))
    values.insert(X(0), P0[0])
    values.insert(X(1), truth_i[0].retract(rng.normal(scale=0.01, size=6)))
    values.insert(X(2), P0[1])
    values.insert(X(3), P0[1])
    values.insert(T(0, 1), np.array([0.2, 0.0, 0.0]))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    np.testing.assert_allclose(result.atPoint3(T(0, 1)), t_true, atol=1e-9)
    assert result.atPose3(X(3)).equals(truth_i[1], 1e-8)


def test_range_factor_error_and_tiny_graph():
    a = gtsam.Pose3(gtsam.Rot3.Yaw(0.3), gtsam.Point3(1.0, 2.0, -1.3))
    b = gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(1.26, 2.0, -1.3))
    v = gtsam.Values()
    v.insert(X(0), a)
    v.insert(X(1), b)
    f = bar_range_factor(X(0), X(1), 0.25, 1e-5)
    np.testing.assert_allclose(f.unwhitenedError(v), [0.01], atol=1e-12)
    # tiny graph: pose 0 fixed, pose 1 (unrotated) held in y, z by a prior: range sets x = 1.25
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), a, gtsam.noiseModel.Isotropic.Sigma(6, 1e-8)))
    graph.add(
        gtsam.PriorFactorPose3(
            X(1), b, gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-8] * 3 + [1e3, 1e-8, 1e-8]))
        )
    )
    graph.add(f)
    result = gtsam.LevenbergMarquardtOptimizer(graph, v).optimize()
    np.testing.assert_allclose(result.atPose3(X(1)).translation(), [1.25, 2.0, -1.3], atol=1e-7)

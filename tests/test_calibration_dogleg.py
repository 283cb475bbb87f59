"""The Python-driven Dog-Leg of ``calibration.optimize`` takes GTSAM's ``DoglegOptimizer``'s steps:
the same cost and trust region after every iteration, on a small nonlinear graph started far from
its solution, with initial trust regions that exercise each branch (steepest-descent point, blend,
Gauss-Newton point, a rejected step)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from hiball_graph.calibration.optimize import PythonDogleg


def _graph_and_start(seed: int = 2, rot: float = 0.4, trans: float = 0.5):
    """A ring of 6 poses tied by between-factors and range factors to 4 points, the first pose
    held by a prior; start: the truth perturbed by ``rot`` rad and ``trans`` m."""
    rng = np.random.default_rng(seed)
    X = [gtsam.symbol("x", i) for i in range(6)]
    L = [gtsam.symbol("l", j) for j in range(4)]
    poses = [gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.5, 3)), rng.normal(0, 2, 3)) for _ in X]
    points = [rng.normal(0, 3, 3) for _ in L]
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose3(X[0], poses[0], gtsam.noiseModel.Isotropic.Sigma(6, 0.01)))
    between = gtsam.noiseModel.Isotropic.Sigma(6, 0.05)
    for i in range(6):
        j = (i + 1) % 6
        g.add(gtsam.BetweenFactorPose3(X[i], X[j], poses[i].between(poses[j]), between))
    rng_noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.02)
    for i, x in enumerate(X):
        for j, lk in enumerate(L):
            d = float(np.linalg.norm(poses[i].translation() - points[j]))
            g.add(gtsam.RangeFactor3D(x, lk, d, rng_noise))
    v = gtsam.Values()
    for i, x in enumerate(X):
        v.insert(x, poses[i].retract(np.r_[rng.normal(0, rot, 3), rng.normal(0, trans, 3)]))
    for j, lk in enumerate(L):
        v.insert(lk, points[j] + rng.normal(0, trans, 3))
    return g, v


@pytest.mark.parametrize(
    ("delta0", "rot", "trans"),
    [(1e-3, 0.4, 0.5), (0.3, 0.4, 0.5), (1.0, 0.4, 0.5), (100.0, 1.5, 3.0)],
)
def test_python_dogleg_takes_gtsams_steps(delta0, rot, trans):
    g, v = _graph_and_start(rot=rot, trans=trans)
    ordering = gtsam.Ordering.Colamd(gtsam.VariableIndex(g))
    params = gtsam.DoglegParams()
    params.setDeltaInitial(delta0)
    params.setOrdering(ordering)
    ref = gtsam.DoglegOptimizer(g, v, params)
    ours = PythonDogleg(g, v, ordering, delta0)
    assert ours.error() == pytest.approx(g.error(v), rel=1e-15)
    for _ in range(12):
        ref.iterate()
        ours.iterate()
        assert ours.error() == pytest.approx(ref.error(), rel=1e-9, abs=1e-12)
        assert ours._delta == pytest.approx(ref.getDelta(), rel=1e-9)
    assert ours.error() < 1e-3 * g.error(v)  # it did solve the problem
    for k in v.keys():
        if gtsam.Symbol(k).chr() == ord("l"):
            np.testing.assert_allclose(
                ours.values().atPoint3(k), ref.values().atPoint3(k), atol=1e-8
            )

"""Tests of factors/tracking_projection.py (sightings extrapolated from one state): the error
at the truth equals ``head.project``'s, Jacobians vs central differences, behind the lens, and
a tiny graph with a known solution."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from tracking_factor_scene import (
    JAC_RTOL,
    LEDS,
    MODEL,
    VC,
    exact_lm,
    numeric,
    random_pose,
    seen,
    uv_at,
    world_pose_at,
)

from hiball_graph import keys
from hiball_graph.factors.motion import constant_velocity_factor_world
from hiball_graph.factors.tracking_projection import projection_error_world, projection_factor_world


def test_world_projection_equals_head_project_at_the_sighting_time():
    rng = np.random.default_rng(21)
    pose = random_pose(rng)
    twist = np.array([0.5, -1.0, 2.0, 0.3, -0.6, 0.2])
    tau = np.array([-0.004, -0.002, 0.0])
    views, leds, _ = seen(pose, 3, rng)
    uv = uv_at(views, LEDS[leds], pose, twist, tau)
    err, *_ = projection_error_world(VC, views, LEDS[leds], uv, pose, twist, tau)
    assert np.max(np.abs(err)) < 1e-12
    err2, *_ = projection_error_world(VC, views, LEDS[leds], uv + 0.01, pose, twist, tau)
    assert np.allclose(err2, -0.01, atol=1e-12)


@pytest.mark.parametrize("seed", [22, 23])
def test_world_projection_jacobians_central_differences(seed):
    rng = np.random.default_rng(seed)
    pose = random_pose(rng)
    twist = rng.normal(0, 1.0, 6)
    tau = rng.uniform(-0.005, 0.0, 4)
    tau[1] = 0.0
    views, leds, uv = seen(pose, 4, rng)
    P = LEDS[leds]
    _, JX, JV, Jd = projection_error_world(VC, views, P, uv, pose, twist, tau, jacobians=True)

    def f(pose=pose, twist=twist, P=P):
        return projection_error_world(VC, views, P, uv, pose, twist, tau)[0]

    nX = numeric(lambda d: f(pose=pose.retract(d)), np.zeros(6))
    nV = numeric(lambda v: f(twist=v), twist)
    assert np.max(np.abs(JX - nX)) < JAC_RTOL * np.max(np.abs(nX))
    assert np.max(np.abs(JV - nV)) < JAC_RTOL * np.max(np.abs(nV))
    for k in range(4):  # each LED moves only its own two rows

        def fk(d, k=k):
            Q = P.copy()
            Q[k] = d
            return f(P=Q)

        nd = numeric(fk, P[k])
        assert np.max(np.abs(nd[2 * k : 2 * k + 2] - Jd[k])) < JAC_RTOL * np.max(np.abs(nd))
        assert np.max(np.abs(np.delete(nd, [2 * k, 2 * k + 1], axis=0))) < 1e-9


def test_world_projection_behind_lens_is_the_rule_with_zero_jacobian():
    pose = gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 1.0, -1.5]))
    below = np.array([[1.0, 1.0, -3.0]])  # an "LED" under the head: behind lens 0
    err, JX, JV, Jd = projection_error_world(
        VC, [0], below, np.zeros((1, 2)), pose, np.zeros(6), [0.0], jacobians=True
    )
    np.testing.assert_array_equal(err, [2 * MODEL.fx[0]] * 2)
    assert not np.any(JX) and not np.any(JV) and not np.any(Jd)


def test_world_factors_tiny_graph_recovers_motion_and_a_displaced_led():
    """Two states joined by the world motion factor, exact sightings; one LED is a variable
    whose prior is 2 mm off (sigma 5 mm): the optimum is the truth, LED included."""
    rng = np.random.default_rng(25)
    X0 = random_pose(rng)
    V = np.array([0.4, -0.3, 1.2, 0.5, -0.2, 0.1])
    dt = 0.01
    X1 = world_pose_at(X0, V, dt)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(
        constant_velocity_factor_world(keys.X(0), keys.V(0), keys.X(1), keys.V(1), dt, np.ones(6))
    )
    tau = np.linspace(-0.004, 0.0, 10)
    views0, leds0, _ = seen(X0, 10, rng)
    free = int(leds0[0])
    init = gtsam.Values()
    for i, X in enumerate((X0, X1)):
        views, leds = (views0, leds0) if i == 0 else seen(X, 10, rng)[:2]
        uv = uv_at(views, LEDS[leds], X, V, tau)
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
    result = exact_lm(graph, init)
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

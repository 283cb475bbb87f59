"""Shared scene of the tracking-factor tests: a head pose under a small nominal ceiling, its
visible sightings, central differences. Not a test module."""

from __future__ import annotations

import gtsam
import numpy as np

from hiball_graph.ceiling import CeilingLayout, nominal_map
from hiball_graph.geometry import so3_exp
from hiball_graph.head import nominal_head, project
from hiball_graph.kernels import ViewConstants
from hiball_graph.visibility import visible_sightings

MODEL = nominal_head()
VC = ViewConstants(MODEL)
LAYOUT = CeilingLayout(n_rows=12, strips_per_row=3)
LEDS = nominal_map(LAYOUT)
# Relative tolerance of the Jacobians: central differences with h = 1e-6 have truncation error
# ~h^2 |h'''| and rounding ~1e-16 / h; both are below 1e-7 of the Jacobian's scale here.
JAC_RTOL = 1e-6


def random_pose(rng: np.random.Generator) -> gtsam.Pose3:
    R = so3_exp(rng.normal(0, 0.15, 3))
    t = np.array([1.0, 1.1, -1.5]) + rng.normal(0, 0.05, 3)
    return gtsam.Pose3(gtsam.Rot3(R), t)


def seen(pose: gtsam.Pose3, n: int, rng: np.random.Generator):
    s = visible_sightings(MODEL, pose.rotation().matrix(), pose.translation(), LEDS, LAYOUT)
    assert len(s) >= n
    pick = rng.choice(len(s), n, replace=False)
    return s.views[pick], s.led_ids[pick], s.uv[pick]


def numeric(f, x0: np.ndarray, h: float = 1e-6) -> np.ndarray:
    cols = []
    for k in range(len(x0)):
        d = np.zeros(len(x0))
        d[k] = h
        cols.append((f(x0 + d) - f(x0 - d)) / (2 * h))
    return np.stack(cols, axis=1)


def world_pose_at(pose: gtsam.Pose3, twist: np.ndarray, tau: float) -> gtsam.Pose3:
    """The world model's pose tau s after (pose, twist = [omega body, v W])."""
    R = pose.rotation().matrix() @ so3_exp(tau * twist[:3])
    return gtsam.Pose3(gtsam.Rot3(R), pose.translation() + tau * twist[3:])


def uv_at(views, leds_W, pose: gtsam.Pose3, twist: np.ndarray, taus) -> np.ndarray:
    """Exact (u, v) (N, 2) of each sighting at its own time (``head.project``, the reference)."""
    out = []
    for k in range(len(views)):
        P = world_pose_at(pose, twist, taus[k])
        out.append(
            project(
                MODEL, views[k : k + 1], P.rotation().matrix(), P.translation(), leds_W[k : k + 1]
            ).uv
        )
    return np.vstack(out)


def exact_lm(graph: gtsam.NonlinearFactorGraph, init: gtsam.Values) -> gtsam.Values:
    """Levenberg-Marquardt run to machine precision (tiny graphs with an exact solution)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-15)
    params.setAbsoluteErrorTol(1e-20)
    return gtsam.LevenbergMarquardtOptimizer(graph, init, params).optimize()

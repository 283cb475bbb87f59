"""Rotation helpers: quaternion round trips, exp/log, perturbation convention vs GTSAM."""

import numpy as np

from hiball_graph.geometry import (
    angle_between_rotations,
    compose_perturbation,
    quat_from_rotation,
    rot_x,
    rot_z,
    rotation_from_quat,
    so3_exp,
    so3_log,
)


def test_quaternion_round_trip_including_near_180_degrees():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(500, 3))
    w *= (rng.uniform(0, np.pi, 500) / np.linalg.norm(w, axis=1))[:, None]
    R = np.concatenate([so3_exp(w), [rot_z(np.pi), rot_x(np.pi), np.eye(3)]])
    q = quat_from_rotation(R)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert np.all(q[:, 0] >= 0)
    assert np.max(np.abs(rotation_from_quat(q) - R)) < 1e-12


def test_exp_log_round_trip():
    rng = np.random.default_rng(1)
    w = rng.normal(scale=0.8, size=(200, 3))
    assert np.allclose(so3_log(so3_exp(w)), w, atol=1e-12)
    assert np.allclose(angle_between_rotations(np.eye(3), so3_exp(w)), np.linalg.norm(w, axis=1))


def test_perturbation_matches_gtsam_retract():
    import gtsam

    rng = np.random.default_rng(2)
    R = so3_exp(rng.normal(size=3))
    t = rng.normal(size=3)
    xi = rng.normal(scale=0.3, size=6)
    R2, t2 = compose_perturbation(R, t, xi)
    ref = gtsam.Pose3(gtsam.Rot3(R), t).expmap(xi)
    assert np.allclose(R2, ref.rotation().matrix(), atol=1e-12)
    assert np.allclose(t2, ref.translation(), atol=1e-12)

"""Per-LED sighting factors (non-point LEDs, head variables): the apparent point's Jacobians, the
revised-model rows against the goniometer factor's projection, agreement with GTSAM's C++
projection factor for a point LED, zero error at the truth, Jacobians vs central differences
(plain and robust), behind the lens, and tiny graphs with known solutions."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from hiball_graph import head as hd
from hiball_graph import keys
from hiball_graph.emission import apparent_points, in_plane_direction
from hiball_graph.factors.head_params import (
    HeadPriorSigmas,
    head_from_values,
    head_prior_factors,
    insert_head_values,
    project_rows,
)
from hiball_graph.factors.intrinsics import project_revised
from hiball_graph.factors.nonpoint import LedSightings, coefficient_prior, led_sightings_factor
from hiball_graph.factors.projection import projection_factor, view_cameras
from hiball_graph.geometry import so3_exp

HEAD = hd.nominal_head()
LED = keys.L(7)
COEF = keys.E(0)


def _scene(rng, n_sightings=12, n_poses=5, p=(0.4, 0.3, 0.0)):
    """One LED p (W) seen by random upward views from ``n_poses`` random poses ~1.5 m below:
    (pose list (R, t), pose slot (m,), views (m,))."""
    p = np.asarray(p, dtype=float)
    poses, slots, views = [], [], []
    up_views = [0, 1, 2, 6, 7, 8, 9, 10]
    for _ in range(n_poses):
        R = so3_exp(rng.normal(0.0, 0.15, 3))
        v = int(rng.choice(up_views))
        o, d = hd.backproject(HEAD, [v], rng.uniform(-0.6, 0.6, (1, 2)))
        t = p - R @ (o[0] + rng.uniform(1.2, 1.8) * d[0])
        poses.append((R, t))
    for n in range(n_sightings):
        i = n % n_poses
        R, t = poses[i]
        q = R.T @ (p - t)
        ok = [v for v in range(hd.N_VIEWS) if hd.project_head(HEAD, [v], q).depth[0] > 0.5]
        good = [v for v in ok if np.all(np.abs(hd.project_head(HEAD, [v], q).uv) < 0.9)] or ok
        slots.append(i)
        views.append(int(rng.choice(good)))
    return poses, np.array(slots), np.array(views)


def _values(poses, p, k=None, head=None):
    values = gtsam.Values()
    values.insert(LED, np.asarray(p, dtype=float))
    for i, (R, t) in enumerate(poses):
        values.insert(keys.X(i), gtsam.Pose3(gtsam.Rot3(R), gtsam.Point3(*t)))
    if k is not None:
        values.insert(COEF, np.array([k]))
    if head is not None:
        insert_head_values(values, head)
    return values


def _predict(poses, slots, views, p, k, head=HEAD):
    """Measurements through the model, computed with head.project on the apparent points."""
    out = []
    for i, v in zip(slots, views):
        R, t = poses[i]
        c = R @ head.view_centres[v] + t
        a = apparent_points(np.asarray(p)[None], k, c[None]).a
        out.append(hd.project(head, [v], R, t, a).uv[0])
    return np.array(out)


def _batch(poses, slots, views, uv, sigma=1.5e-4):
    return LedSightings(
        tuple(keys.X(i) for i in range(len(poses))),
        slots,
        views,
        uv,
        np.full((len(views), 2), sigma),
    )


def _retract(values, key, dx):
    kind = keys.parse(key)[0]
    if kind == "pose":
        return values.atPose3(key).retract(dx)
    if kind == "sensor_rotation":
        return values.atRot3(key).retract(dx)
    if kind == "view_calibration":
        return values.atCal3_S2(key).retract(dx)
    if kind in ("led", "lens_centre"):
        return values.atPoint3(key) + dx
    return values.atVector(key) + dx


DIMS = {"pose": 6, "view_calibration": 5, "led_coefficient": 1}


def _numeric(factor, values, h=1e-7):
    """Central differences of the (whitened) error w.r.t. every key's tangent."""
    out = []
    for key in factor.keys():
        kind = keys.parse(key)[0]
        dim = DIMS.get(kind, 3)
        step = h * (1e2 if kind == "view_calibration" else 1.0)
        J = np.zeros((factor.dim(), dim))
        for i in range(dim):
            dx = np.zeros(dim)
            dx[i] = step
            vp, vm = gtsam.Values(values), gtsam.Values(values)
            vp.update(key, _retract(values, key, dx))
            vm.update(key, _retract(values, key, -dx))
            J[:, i] = (factor.unwhitenedError(vp) - factor.unwhitenedError(vm)) / (2 * step)
        out.append(J)
    return out


def test_apparent_point_jacobians_and_in_plane_direction():
    rng = np.random.default_rng(0)
    p = rng.normal(0, 1, (5, 3))
    c = p + np.column_stack([rng.normal(0, 0.5, (5, 2)), -1.5 + rng.normal(0, 0.1, 5)])
    k = rng.normal(0, 2e-3, 5)
    ap = apparent_points(p, k, c, jacobians=True)
    d = (c - p) / np.linalg.norm(c - p, axis=1, keepdims=True)
    np.testing.assert_allclose(ap.a, p + k[:, None] * np.column_stack([d[:, :2], 0 * d[:, 2]]))
    np.testing.assert_allclose(in_plane_direction(p, c), ap.J_k)
    h = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        num_p = (apparent_points(p + e, k, c).a - apparent_points(p - e, k, c).a) / (2 * h)
        num_c = (apparent_points(p, k, c + e).a - apparent_points(p, k, c - e).a) / (2 * h)
        np.testing.assert_allclose(ap.J_p[:, :, i], num_p, atol=1e-8)
        np.testing.assert_allclose(ap.J_c[:, :, i], num_c, atol=1e-8)
    num_k = (apparent_points(p, k + h, c).a - apparent_points(p, k - h, c).a) / (2 * h)
    np.testing.assert_allclose(ap.J_k, num_k, atol=1e-8)


def test_project_rows_equals_the_goniometer_projection():
    rng = np.random.default_rng(1)
    for v in (0, 4, 13):
        q = hd.backproject(HEAD, [v] * 6, rng.uniform(-0.7, 0.7, (6, 2)))
        pts = q[0] + 1.3 * q[1]
        c, R = HEAD.lens_centres[hd.VIEW_LENS[v]], HEAD.sensor_rotations[hd.VIEW_SENSOR[v]]
        cal = np.array(HEAD.calibration(v))
        uv1, z1, J1 = project_revised(pts, c, R, cal, jacobians=True)
        uv2, z2, J2 = project_rows(
            pts, np.tile(c, (6, 1)), np.tile(R, (6, 1, 1)), np.tile(cal, (6, 1)), True
        )
        np.testing.assert_allclose(uv1, uv2, atol=1e-14)
        np.testing.assert_allclose(z1, z2, atol=1e-15)
        for a, b in (("p", "q"), ("c", "c"), ("R", "R"), ("cal", "cal")):
            np.testing.assert_allclose(J1[a], J2[b], atol=1e-12)
        np.testing.assert_allclose(uv2, hd.project_head(HEAD, [v] * 6, pts).uv, atol=1e-12)


def test_point_led_fixed_head_equals_gtsam_projection_factor():
    rng = np.random.default_rng(2)
    poses, slots, views = _scene(rng)
    p = np.array([0.4, 0.3, 0.0])
    uv = _predict(poses, slots, views, p, 0.0) + rng.normal(0, 3e-4, (len(views), 2))
    batch = _batch(poses, slots, views, uv)
    values = _values(poses, p + rng.normal(0, 1e-3, 3))
    f = led_sightings_factor(LED, batch, HEAD)
    cams = view_cameras(HEAD)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.full(2, 1.5e-4))
    e = f.unwhitenedError(values)
    lin = f.linearize(values)
    A = lin.jacobian()[0]
    for n in range(len(views)):
        g = projection_factor(cams, views[n], uv[n], noise, keys.X(slots[n]), LED)
        np.testing.assert_allclose(e[2 * n : 2 * n + 2], g.whitenedError(values), rtol=1e-9)
        Ag = g.linearize(values).jacobian()[0]
        np.testing.assert_allclose(A[2 * n : 2 * n + 2, :3], Ag[:, 6:], rtol=1e-7, atol=1e-3)
        col = 3 + 6 * slots[n]
        np.testing.assert_allclose(
            A[2 * n : 2 * n + 2, col : col + 6], Ag[:, :6], rtol=1e-7, atol=1e-3
        )
    np.testing.assert_allclose(2 * f.error(values), np.sum(e**2))


@pytest.mark.parametrize("k_true", [0.0, 2e-3])
def test_zero_error_at_the_truth(k_true):
    rng = np.random.default_rng(3)
    poses, slots, views = _scene(rng)
    p = np.array([0.4, 0.3, 0.0])
    uv = _predict(poses, slots, views, p, k_true)
    batch = _batch(poses, slots, views, uv)
    f = led_sightings_factor(LED, batch, HEAD, COEF, head_variables=True)
    e = f.unwhitenedError(_values(poses, p, k_true, HEAD))
    assert np.max(np.abs(e)) < 1e-7  # whitened: 1e-7 sigma
    # a point-LED fit of the same sightings sees the offset (~k/1.5 m over 9 µrad sigmas)
    f0 = led_sightings_factor(LED, batch, HEAD)
    e0 = f0.unwhitenedError(_values(poses, p))
    assert (np.max(np.abs(e0)) > 10) == (k_true > 0)


@pytest.mark.parametrize(
    ("robust", "head_variables", "with_k"),
    [
        ("none", False, True),
        ("none", True, True),
        ("huber", True, True),
        ("cauchy", False, True),
        ("none", True, False),
    ],
)
def test_jacobians_match_central_differences(robust, head_variables, with_k):
    rng = np.random.default_rng(4)
    poses, slots, views = _scene(rng, n_sightings=14)
    p = np.array([0.4, 0.3, 0.0])
    k = 3e-3 if with_k else None
    # measurements off by a few sigma so that the robust kernels are in their non-quadratic part
    uv = _predict(poses, slots, views, p, 1e-3) + rng.normal(0, 1e-3, (len(views), 2))
    batch = _batch(poses, slots, views, uv)
    head = hd.model_from_geometry(hd.nominal_geometry())
    f = led_sightings_factor(
        LED,
        batch,
        head,
        COEF if with_k else None,
        head_variables=head_variables,
        robust=robust,
        robust_threshold=2.0,
    )
    values = _values(poses, p + rng.normal(0, 5e-4, 3), k, head if head_variables else None)
    A = f.linearize(values).jacobian()[0]
    numeric = np.concatenate(_numeric(f, values), axis=1)
    scale = np.max(np.abs(numeric), axis=0)
    np.testing.assert_allclose(A / scale, numeric / scale, atol=2e-6)


def test_behind_the_lens_constant_error_and_zero_jacobian():
    rng = np.random.default_rng(5)
    poses, slots, views = _scene(rng, n_sightings=4, n_poses=2)
    p = np.array([0.4, 0.3, 0.0])
    uv = _predict(poses, slots, views, p, 0.0)
    batch = _batch(poses, slots, views, uv)
    f = led_sightings_factor(LED, batch, HEAD, COEF)
    low = np.array([0.4, 0.3, -5.0])  # below the heads: behind most of the views
    behind = np.array(
        [hd.project(HEAD, [v], *poses[i], low[None]).depth[0] <= 0 for i, v in zip(slots, views)]
    )
    assert behind.sum() >= 2
    values = _values(poses, low, 1e-3)
    e = f.unwhitenedError(values).reshape(-1, 2)
    np.testing.assert_allclose(
        e[behind], 2 * HEAD.fx[views[behind]][:, None] / 1.5e-4 * np.ones((1, 2))
    )
    A = f.linearize(values).jacobian()[0].reshape(len(views), 2, -1)
    assert np.all(A[behind] == 0) and np.any(A[~behind] != 0)


def test_tiny_graph_recovers_a_shared_coefficient_and_the_leds():
    """Noise-free sightings of 4 LEDs with k = 2 mm, each from 6 known poses (tight priors):
    started at k = 0 with the LEDs 2 mm off, the graph recovers k and the LEDs."""
    rng = np.random.default_rng(6)
    k_true = 2e-3
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    n_pose = 0
    leds = np.array([[0.0, 0.0, 0.0], [0.5, 0.1, 0.01], [0.2, 0.7, -0.01], [0.9, 0.6, 0.0]])
    for j, p in enumerate(leds):
        poses, slots, views = _scene(rng, n_sightings=10, n_poses=6, p=p)
        uv = _predict(poses, slots, views, p, k_true)
        batch = LedSightings(
            tuple(keys.X(n_pose + i) for i in range(len(poses))),
            slots,
            views,
            uv,
            np.full((len(views), 2), 1.5e-4),
        )
        graph.add(led_sightings_factor(keys.L(j), batch, HEAD, COEF))
        graph.add(gtsam.PriorFactorPoint3(keys.L(j), p, gtsam.noiseModel.Isotropic.Sigma(3, 0.01)))
        values.insert(keys.L(j), p + rng.normal(0, 2e-3, 3))
        for i, (R, t) in enumerate(poses):
            pose = gtsam.Pose3(gtsam.Rot3(R), gtsam.Point3(*t))
            noise = gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)
            graph.add(gtsam.PriorFactorPose3(keys.X(n_pose + i), pose, noise))
            values.insert(keys.X(n_pose + i), pose)
        n_pose += len(poses)
    graph.add(coefficient_prior(COEF, 0.01))
    values.insert(COEF, np.array([0.0]))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-16)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    assert abs(result.atVector(COEF)[0] - k_true) < 1e-8
    for j, p in enumerate(leds):
        np.testing.assert_allclose(result.atPoint3(keys.L(j)), p, atol=1e-8)


def test_tiny_graph_recovers_a_changed_lens_centre_through_the_head_prior():
    """Head variables: noise-free sightings through a head whose lens 0 moved 50 µm, known LEDs
    and poses: the graph, started from the unchanged head with a loose prior, finds the move."""
    rng = np.random.default_rng(7)
    true = hd.nominal_head()
    moved = true.lens_centres.copy()
    moved[0] += np.array([30e-6, -40e-6, 0.0])
    changed = hd.HeadModel(
        moved,
        true.sensor_rotations,
        true.alpha,
        true.beta,
        true.gamma,
        true.u0,
        true.v0,
        true.roll,
    )
    leds = np.array(
        [[x, y, 0.0] for x in np.linspace(-0.6, 0.6, 7) for y in np.linspace(-0.6, 0.6, 7)]
    )
    poses = [
        (so3_exp(rng.normal(0, 0.1, 3)), np.array([*rng.uniform(-0.3, 0.3, 2), -1.4]))
        for _ in range(12)
    ]
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for j, p in enumerate(leds):
        slots, views = [], []
        for i, (R, t) in enumerate(poses):
            q = R.T @ (p - t)
            for v in (0, 6, 7, 8):  # lens 0's views and a ring view
                pr = hd.project_head(changed, [v], q)
                if pr.depth[0] > 0 and np.all(np.abs(pr.uv) < 0.8):
                    slots.append(i)
                    views.append(v)
        if not views:
            continue
        slots, views = np.array(slots), np.array(views)
        uv = _predict(poses, slots, views, p, 0.0, changed)
        graph.add(
            led_sightings_factor(
                keys.L(j), _batch(poses, slots, views, uv), true, head_variables=True
            )
        )
        graph.add(gtsam.PriorFactorPoint3(keys.L(j), p, gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)))
        values.insert(keys.L(j), p)
    for i, (R, t) in enumerate(poses):
        pose = gtsam.Pose3(gtsam.Rot3(R), gtsam.Point3(*t))
        graph.add(
            gtsam.PriorFactorPose3(keys.X(i), pose, gtsam.noiseModel.Isotropic.Sigma(6, 1e-9))
        )
        values.insert(keys.X(i), pose)
    sig = HeadPriorSigmas(lens_m=1e-3, rotation_rad=1e-9, focal_rel=1e-9, skew=1e-9, principal=1e-9)
    graph.push_back(head_prior_factors(true, sig))
    insert_head_values(values, true)
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-16)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    refined = head_from_values(result, true, "refined")
    np.testing.assert_allclose(refined.lens_centres[0], moved[0], atol=1e-7)
    np.testing.assert_allclose(refined.lens_centres[1:], true.lens_centres[1:], atol=1e-7)

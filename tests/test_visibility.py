"""Visibility (thesis §4.3): the footprint search returns exactly the brute-force sightings.

Frames: W ceiling frame (z up, head below), poses world_from_head; metres, radians.
The reference is ``brute_force_sightings`` (every LED x every view, exact tests); the fast method
must return the same (pose, LED, view) set, with uv and depth equal to rounding (1e-12: both call
``head.project`` on the same inputs, only the batching differs).
"""

from __future__ import annotations

import numpy as np
import pytest

from hiball_graph.ceiling import EMISSION_HALF_ANGLE_RAD, CeilingLayout, nominal_map
from hiball_graph.geometry import rot_x, rot_y, rot_z, so3_exp
from hiball_graph.head import (
    N_VIEWS,
    HeadGeometry,
    model_from_geometry,
    nominal_geometry,
    nominal_head,
    project,
    sensor_corners,
)
from hiball_graph.visibility import (
    Sightings,
    brute_force_sightings,
    build_index,
    view_footprint,
    visible_sightings,
    visible_sightings_batch,
)

LAYOUT = CeilingLayout()


def _perturbed_head(rng: np.random.Generator):
    """Machining errors: 0.3 mm centres, 2 % axis scale, ~3 % axis tilt / non-orthogonality."""
    g = nominal_geometry()
    return model_from_geometry(
        HeadGeometry(
            g.lens_centres + 3e-4 * rng.standard_normal((6, 3)),
            g.sensor_centres + 3e-4 * rng.standard_normal((6, 3)),
            g.sensor_u_axes * (1 + 0.02 * rng.standard_normal((6, 1)))
            + 7e-5 * rng.standard_normal((6, 3)),
            g.sensor_v_axes * (1 + 0.02 * rng.standard_normal((6, 1)))
            + 7e-5 * rng.standard_normal((6, 3)),
        )
    )


def _perturbed_map(rng: np.random.Generator) -> np.ndarray:
    """Nominal map with every LED displaced uniformly within +-12 mm per axis (z included)."""
    return nominal_map(LAYOUT) + rng.uniform(-0.012, 0.012, (LAYOUT.n_leds, 3))


def _tilted(tilt_rad: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random yaw, then a tilt about a random horizontal axis: (P, 3, 3) world_from_head."""
    P = len(tilt_rad)
    az = rng.uniform(0, 2 * np.pi, P)
    axis = np.stack([np.cos(az), np.sin(az), np.zeros(P)], axis=1)
    yaw = np.array([rot_z(y) for y in rng.uniform(0, 2 * np.pi, P)])
    return so3_exp(axis * tilt_rad[:, None]) @ yaw


def _poses(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """200 ordinary poses, 16 near or beyond the edges, 16 strongly tilted (30-60 deg)."""
    ex, ey = LAYOUT.extent_m()
    n = 200
    t = np.stack([rng.uniform(0, ex, n), rng.uniform(0, ey, n), -rng.uniform(1.2, 1.8, n)], axis=1)
    R = _tilted(np.radians(rng.uniform(0, 30, n)), rng)
    corners = np.array([[0, 0], [ex, 0], [0, ey], [ex, ey], [ex / 2, 0], [0, ey / 2]])
    edge_xy = np.concatenate(
        [
            corners,
            corners + rng.uniform(-0.6, 0.6, corners.shape),
            rng.uniform([-0.5, -0.5], [ex + 0.5, ey + 0.5], (4, 2)),
        ]
    )
    t_edge = np.column_stack([edge_xy, -rng.uniform(1.2, 1.8, 16)])
    R_edge = _tilted(np.radians(rng.uniform(0, 30, 16)), rng)
    t_tilt = np.stack(
        [rng.uniform(0, ex, 16), rng.uniform(0, ey, 16), -rng.uniform(1.2, 1.8, 16)], axis=1
    )
    R_tilt = _tilted(np.radians(rng.uniform(30, 60, 16)), rng)
    return np.concatenate([R, R_edge, R_tilt]), np.concatenate([t, t_edge, t_tilt])


def _assert_same(fast: Sightings, ref: Sightings) -> None:
    assert fast.pairs() == ref.pairs()
    # Both are sorted by pose, view, LED, so equal sets align row by row.
    np.testing.assert_array_equal(fast.pose_index, ref.pose_index)
    np.testing.assert_array_equal(fast.views, ref.views)
    np.testing.assert_array_equal(fast.led_ids, ref.led_ids)
    np.testing.assert_allclose(fast.uv, ref.uv, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.depth, ref.depth, rtol=0, atol=1e-12)


@pytest.mark.parametrize("perturbed_head", [False, True])
def test_fast_equals_brute_force_on_random_poses(perturbed_head: bool):
    rng = np.random.default_rng(11 + perturbed_head)
    model = _perturbed_head(rng) if perturbed_head else nominal_head()
    leds = _perturbed_map(rng)
    R, t = _poses(rng)
    fast = visible_sightings_batch(model, R, t, leds, LAYOUT)
    ref = brute_force_sightings(model, R, t, leds)
    assert len(ref) > 50 * len(R)  # the comparison is not vacuous (~80 pairs per pose)
    _assert_same(fast, ref)
    assert np.all(fast.depth > 0)
    assert np.all(np.abs(fast.uv) <= model.usable_limit)
    # Every pose of the ordinary set sees something.
    assert np.all(np.bincount(fast.pose_index, minlength=len(R))[:200] > 0)


def test_tilted_offset_map_limit_and_range():
    """A map tilted by 0.5 deg and shifted by more than a grid cell (an estimated map in another
    frame: the grid deviation bound is then what keeps the search complete), a smaller usable
    square and a maximum range: still exactly the brute-force set."""
    rng = np.random.default_rng(5)
    model = nominal_head()
    leds = _perturbed_map(rng) @ (rot_x(np.radians(0.5)) @ rot_y(np.radians(-0.3))).T
    leds = leds + np.array([0.11, -0.25, 0.01])
    R, t = _poses(rng)
    R, t = R[::6], t[::6]
    for limit, max_range in [(None, None), (0.5, None), (None, 1.6), (0.95, 2.0)]:
        fast = visible_sightings_batch(model, R, t, leds, LAYOUT, limit, max_range)
        ref = brute_force_sightings(model, R, t, leds, limit, max_range)
        assert len(ref) > 0
        _assert_same(fast, ref)
    full = visible_sightings_batch(model, R, t, leds, LAYOUT)
    near = visible_sightings_batch(model, R, t, leds, LAYOUT, max_range_m=1.6)
    small = visible_sightings_batch(model, R, t, leds, LAYOUT, limit=0.5)
    assert near.pairs() < full.pairs() and small.pairs() < full.pairs()


def test_single_pose_matches_batch_and_index_reuse():
    rng = np.random.default_rng(3)
    model = nominal_head()
    leds = _perturbed_map(rng)
    R, t = _poses(rng)
    R, t = R[:5], t[:5]
    index = build_index(leds, LAYOUT)
    batch = visible_sightings_batch(model, R, t, leds, LAYOUT, index=index)
    for i in range(5):
        one = visible_sightings(model, R[i], t[i], leds, LAYOUT, index=index)
        assert np.all(one.pose_index == 0)
        sel = batch.pose_index == i
        np.testing.assert_array_equal(one.led_ids, batch.led_ids[sel])
        np.testing.assert_array_equal(one.views, batch.views[sel])
    # A subset of views (what a SCAAT step asks for) is the matching part of the full answer.
    subset = visible_sightings_batch(model, R, t, leds, LAYOUT, index=index, views=[20, 3, 7])
    ref = brute_force_sightings(model, R, t, leds, views=np.array([3, 7, 20]))
    _assert_same(subset, ref)
    assert subset.pairs() == {p for p in batch.pairs() if p[2] in (3, 7, 20)} != set()
    with pytest.raises(ValueError, match="another map"):
        visible_sightings(model, R[0], t[0], leds + 1e-3, LAYOUT, index=index)


def test_upright_central_pose_sees_a_plausible_number():
    """Thesis §4.2.3: about 150 LEDs per pose; here ~150 LED-view pairs, ~100 distinct LEDs."""
    model = nominal_head()
    ex, ey = LAYOUT.extent_m()
    s = visible_sightings(model, np.eye(3), [ex / 2, ey / 2, -1.35], nominal_map(LAYOUT), LAYOUT)
    assert 30 <= len(s) <= 400
    assert 20 <= len(np.unique(s.led_ids)) <= len(s)
    assert len(np.unique(s.views)) >= 20  # upright, most of the 26 views see the ceiling


def test_emission_cone_removes_grazing_leds():
    """Head 3 m beside the ceiling, 1 m below it, lens 0 aimed at the ceiling centre: the rays
    reach the LEDs 80 deg from the vertical, outside the 65 deg emission half-angle."""
    model = nominal_head()
    leds = nominal_map(LAYOUT)
    ex, ey = LAYOUT.extent_m()
    t = np.array([-3.0, ey / 2, -1.0])
    target = np.array([ex / 2, ey / 2, 0.0]) - t
    R = rot_y(np.arctan2(target[0], target[2]))  # head z axis toward the target
    n = len(leds)
    views = np.repeat(np.arange(N_VIEWS), n)
    ids = np.tile(np.arange(n), N_VIEWS)
    proj = project(model, views, R, t, leds[ids])
    geometric = (proj.depth > 0) & np.all(np.abs(proj.uv) <= model.usable_limit, axis=1)
    lens_W = R @ model.view_centres[views].T + t[:, None]
    to_lens = lens_W.T - leds[ids]
    angle = np.arccos(-to_lens[:, 2] / np.linalg.norm(to_lens, axis=1))
    assert geometric.sum() > 10 and np.all(angle[geometric] > EMISSION_HALF_ANGLE_RAD)
    assert len(brute_force_sightings(model, R, t, leds)) == 0
    assert len(visible_sightings(model, R, t, leds, LAYOUT)) == 0
    # Half as far: part of the footprint is now within the cone, and only that part is kept.
    t2 = np.array([-0.3, ey / 2, -1.0])
    R2 = rot_y(np.radians(55.0))
    proj = project(model, views, R2, t2, leds[ids])
    geometric = (proj.depth > 0) & np.all(np.abs(proj.uv) <= model.usable_limit, axis=1)
    to_lens = (R2 @ model.view_centres[views].T + t2[:, None]).T - leds[ids]
    inside = np.arccos(-to_lens[:, 2] / np.linalg.norm(to_lens, axis=1)) <= EMISSION_HALF_ANGLE_RAD
    fast = visible_sightings(model, R2, t2, leds, LAYOUT)
    assert (geometric & ~inside).sum() > 0 and (geometric & inside).sum() > 0
    assert fast.pairs() == {
        (0, int(j), int(v)) for j, v in zip(ids[geometric & inside], views[geometric & inside])
    }


def test_led_behind_the_lens_is_never_seen():
    """Head upside down under LED j: j is on lens 0's axis *behind* the lens. Its pinhole image
    falls inside the usable square (a mirrored point) and it emits toward the lens, so only the
    depth test rejects it."""
    model = nominal_head()
    leds = nominal_map(LAYOUT)
    j = int(LAYOUT.led_id(17, 40))
    R, t = rot_x(np.pi), leds[j] - np.array([0.0, 0.0, 1.35])
    proj = project(model, np.array([0]), R, t, leds[j][None])
    assert proj.depth[0] < 0 and np.all(np.abs(proj.uv) <= model.usable_limit)
    for s in (
        brute_force_sightings(model, R, t, leds),
        visible_sightings(model, R, t, leds, LAYOUT),
    ):
        assert len(s) == 0  # upside down, every view looks at the floor


def test_view_footprint_corners_project_to_sensor_corners():
    model = nominal_head()
    R, t = rot_z(0.4) @ rot_x(np.radians(12.0)), np.array([3.0, 3.5, -1.4])
    for view in (0, 3, 7, 20):
        quad = view_footprint(model, view, R, t, z_plane=0.0)
        assert quad is not None and quad.shape == (4, 2)
        p = np.column_stack([quad, np.zeros(4)])
        proj = project(model, np.full(4, view), R, t, p)
        np.testing.assert_allclose(proj.uv, sensor_corners(model.usable_limit), atol=1e-9)
        assert np.all(proj.depth > 0)
    assert view_footprint(model, 0, rot_x(np.pi), t) is None  # looking at the floor

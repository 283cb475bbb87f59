"""The bar module: placements, the bar metric (translation and rotation errors, in W), the scale
factor and its gradient (thesis §4.2.4, §5.2). Exact poses of a perfect bar give exact zeros;
injected errors come back exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hiball_graph.bar import bar_metric, format_bar_metric, placements
from hiball_graph.geometry import rot_x, rot_z

LENGTHS = {(a, b): 0.25 * (b - a) for a in range(4) for b in range(a + 1, 4)}


def _perfect_bar_poses(n_positions: int = 2):
    """Exact head poses of a perfect bar: stations 0.25 m apart, 4 orientations per position."""
    R, t, bp, st, ori = [], [], [], [], []
    for k in range(n_positions):
        yaw = 0.3 + 0.7 * k
        centre = np.array([1.0 + k, 2.0 - 0.5 * k, -1.5])
        along = rot_z(yaw)[:, 0]
        for o in (0, 90, 180, 270):
            for s in range(4):
                R.append(rot_z(yaw + math.radians(o)) @ rot_x(0.01 * k))
                t.append(centre + (s - 1.5) * 0.25 * along)
                bp.append(k)
                st.append(s)
                ori.append(o)
    return np.array(R), np.array(t), np.array(bp), np.array(st), np.array(ori)


def test_bar_metric_is_zero_on_exact_poses():
    R, t, bp, st, ori = _perfect_bar_poses()
    m = bar_metric(R, t, bp, st, ori, LENGTHS)
    assert m.n_pairs == 2 * 4 * 6
    assert m.incomplete == ()
    assert m.translation["max"] < 1e-12
    assert np.max(np.abs(m.rotation_rad)) < 1e-12


def test_bar_metric_detects_an_injected_millimetre_exactly():
    R, t, bp, st, ori = _perfect_bar_poses()
    i = int(np.flatnonzero((bp == 1) & (ori == 90) & (st == 3))[0])
    along = (t[i] - t[i - 1]) / np.linalg.norm(t[i] - t[i - 1])
    t[i] = t[i] + 1e-3 * along  # station 3 moved 1 mm outward along the bar
    m = bar_metric(R, t, bp, st, ori, LENGTHS)
    hit = (m.bar_position == 1) & (m.orientation_deg == 90) & (m.station_b == 3)
    assert hit.sum() == 3  # pairs (0,3), (1,3), (2,3)
    np.testing.assert_allclose(m.signed_error_m[hit], 1e-3, atol=1e-12)
    assert np.max(m.error_m[~hit]) < 1e-12
    assert m.translation["max"] == pytest.approx(1e-3, abs=1e-12)
    assert m.translation["rms"] == pytest.approx(1e-3 * math.sqrt(3 / 48), abs=1e-12)


def test_bar_metric_orientation_per_axis():
    R, t, bp, st, ori = _perfect_bar_poses()
    i = int(np.flatnonzero((bp == 0) & (ori == 0) & (st == 2))[0])
    angle = math.radians(0.05)
    R[i] = rot_z(angle) @ R[i]  # rotated 0.05 deg about W's z
    m = bar_metric(R, t, bp, st, ori, LENGTHS)
    np.testing.assert_allclose(np.degrees(m.orientation_axes_max_rad), [0, 0, 0.05], atol=1e-9)
    assert m.translation["max"] < 1e-12


def test_bar_metric_lists_incomplete_pairs_and_rejects_duplicates():
    R, t, bp, st, ori = _perfect_bar_poses(1)
    t[5] = np.nan  # orientation 90, station 1 failed
    m = bar_metric(R, t, bp, st, ori, LENGTHS)
    assert m.n_pairs == 4 * 6 - 3
    assert set(m.incomplete) == {(0, 90, 0, 1), (0, 90, 1, 2), (0, 90, 1, 3)}
    st[1] = 0
    with pytest.raises(ValueError, match="station 0"):
        bar_metric(R, t, bp, st, ori, LENGTHS)


def test_bar_rotation_error_is_in_w_not_in_the_body():
    """A station rotated about its own (body) z on a tilted plate: the error is that rotation
    seen from W, R_a e_z * angle, not e_z * angle (a body-frame error would be e_z)."""
    R, t, bp, st, ori = _perfect_bar_poses(1)
    tilt = rot_x(math.radians(90.0))  # the plate's z is W's -y
    R = tilt @ R
    i = int(np.flatnonzero((ori == 90) & (st == 3))[0])
    angle = 1e-3
    R[i] = R[i] @ rot_z(angle)  # about the station's own z axis
    m = bar_metric(R, t, bp, st, ori, LENGTHS)
    hit = (m.orientation_deg == 90) & (m.station_b == 3)
    expected = R[i - 3] @ np.array([0.0, 0.0, angle])  # its station-0 partner's z, in W
    assert np.allclose(expected, [0.0, -angle, 0.0], atol=1e-15)
    np.testing.assert_allclose(m.rotation_rad[hit], np.tile(expected, (3, 1)), atol=1e-12)
    assert np.max(np.abs(m.rotation_rad[~hit])) < 1e-12
    np.testing.assert_allclose(np.degrees(m.orientation_axes_max_rad)[1], math.degrees(angle))


def test_placements_group_by_position_and_orientation_in_pose_order():
    bp = np.array([1, 1, 0, -1, 1, 0])
    ori = np.array([90, 90, 0, -1, 0, 0])
    st = np.array([2, 0, 1, -1, 3, 0])
    groups = placements(bp, ori, st)
    assert groups == {(1, 90): {2: 0, 0: 1}, (0, 0): {1: 2, 0: 5}, (1, 0): {3: 4}}
    with pytest.raises(ValueError, match="poses 7 and 9"):
        placements(np.array([0, 0]), np.array([0, 0]), np.array([1, 1]), np.array([7, 9]))


def test_scale_factor_and_its_gradient_on_a_scaled_bar():
    """Poses 1 ppt too close together: eta = 1.001 exactly; the gradient matches central
    differences of eta (h = 1e-6 m: eta's curvature ~1/L² keeps the error ~1e-12)."""
    R, t, bp, st, ori = _perfect_bar_poses()
    t = t * (1 / 1.001)
    m = bar_metric(R, t, bp, st, ori, LENGTHS)
    assert m.scale_factor() == pytest.approx(1.001, rel=1e-12)
    grad = m.scale_factor_gradient(t)
    h = 1e-6
    for i, k in ((0, 0), (5, 1), (21, 2)):
        tp, tm = t.copy(), t.copy()
        tp[i, k] += h
        tm[i, k] -= h
        num = (
            bar_metric(R, tp, bp, st, ori, LENGTHS).scale_factor()
            - bar_metric(R, tm, bp, st, ori, LENGTHS).scale_factor()
        ) / (2 * h)
        assert grad[i, k] == pytest.approx(num, rel=1e-5, abs=1e-9)


def test_no_lengths_give_an_empty_metric_and_a_line():
    R, t, bp, st, ori = _perfect_bar_poses(1)
    m = bar_metric(R, t, bp, st, ori, {})
    assert m.n_pairs == 0 and m.max_m() is None and m.scale_factor() is None
    assert format_bar_metric(m) == ["bar metric: no complete station pair (0 incomplete)"]

"""The calibration bar (thesis §4.2.1, §5.2; docs/system.md: calibration): stations, orientations, imperfections.

A tripod holds a bar with 4 stations 250 mm apart (default); the HiBall plate mounts at a station in
4 orientations (0/90/180/270 deg about the vertical): 16 head poses per bar position. The bar's
known lengths are the nominal distances between stations. The real bar is imperfect (thesis tables
5.3-5.4): fixed rotation offsets between stations about the vertical (up to ~0.47 deg), a fixed
flatness error (~0.03 deg tilt per station), a play of ~0.2 deg about the vertical at every
placement, and a translation play of ~0.03 mm (peak to peak) at every placement.

Frames: the bar frame B has its origin at the bar centre, x along the bar, z up (parallel to W's
z). The head origin sits on the station's mounting axis, with the head's z axis up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hiball_graph.geometry import rot_x, rot_y, rot_z, so3_exp
from hiball_graph.simulate.ceiling_truth import uniform_in_ball

ORIENTATIONS_DEG = (0, 90, 180, 270)
N_STATIONS = 4


@dataclass(frozen=True)
class BarImperfections:
    """Magnitudes of the bar's defects (thesis §5.2). All angles in rad, lengths in m."""

    station_yaw_offset_max_rad: float = math.radians(0.47) / 2  # +- half: differences up to 0.47
    flatness_rad: float = math.radians(0.03)
    yaw_play_rad: float = math.radians(0.2)  # peak to peak, per placement
    translation_play_m: float = 0.03e-3  # peak to peak, per placement

    @classmethod
    def perfect(cls) -> BarImperfections:
        return cls(0.0, 0.0, 0.0, 0.0)

    def to_dict(self) -> dict:
        return {
            "station_yaw_offset_max_rad": self.station_yaw_offset_max_rad,
            "flatness_rad": self.flatness_rad,
            "yaw_play_rad": self.yaw_play_rad,
            "translation_play_m": self.translation_play_m,
        }


@dataclass(frozen=True)
class Bar:
    """A bar: station positions along x of B (m) and the fixed per-station defects."""

    station_x_m: np.ndarray  # (4,)
    station_yaw_rad: np.ndarray  # (4,) fixed mounting-hole yaw offsets
    station_tilt_rad: np.ndarray  # (4, 2) fixed flatness tilts about x and y
    imperfections: BarImperfections

    def known_lengths(self) -> list[tuple[int, int, float]]:
        """(station_a, station_b, nominal distance m) for every station pair."""
        out = []
        for a in range(N_STATIONS):
            for b in range(a + 1, N_STATIONS):
                out.append((a, b, float(abs(self.station_x_m[b] - self.station_x_m[a]))))
        return out


def make_bar(
    rng: np.random.Generator,
    spacing_m: float = 0.250,
    imperfections: BarImperfections | None = None,
) -> Bar:
    """A bar with 4 stations at ``spacing_m`` and random fixed defects."""
    imp = imperfections or BarImperfections()
    x = (np.arange(N_STATIONS) - (N_STATIONS - 1) / 2.0) * spacing_m
    yaw = rng.uniform(-1.0, 1.0, N_STATIONS) * imp.station_yaw_offset_max_rad
    tilt = rng.uniform(-1.0, 1.0, (N_STATIONS, 2)) * imp.flatness_rad
    return Bar(x, yaw, tilt, imp)


@dataclass(frozen=True)
class BarPlacement:
    """Where a bar stands: centre (x, y) in W (m), yaw of its x axis (rad), head height z (m)."""

    x: float
    y: float
    yaw_rad: float
    z: float


def bar_head_poses(
    bar: Bar, placement: BarPlacement, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """True world_from_head poses of the 16 mountings of one bar position.

    Returns R (16, 3, 3), t (16, 3), station (16,), orientation_deg (16,), in the thesis order:
    orientation 0 at stations 1-4, then 90, 180, 270.
    """
    imp = bar.imperfections
    R_wb = rot_z(placement.yaw_rad)
    t_wb = np.array([placement.x, placement.y, placement.z])
    Rs, ts, stations, orients = [], [], [], []
    for orient in ORIENTATIONS_DEG:
        for s in range(N_STATIONS):
            play = rng.uniform(-0.5, 0.5) * imp.yaw_play_rad
            R_station = rot_z(bar.station_yaw_rad[s]) @ rot_x(bar.station_tilt_rad[s, 0])
            R_station = R_station @ rot_y(bar.station_tilt_rad[s, 1])
            R = R_wb @ R_station @ rot_z(math.radians(orient) + play)
            t = t_wb + R_wb @ np.array([bar.station_x_m[s], 0.0, 0.0])
            t = t + uniform_in_ball(rng, 1, imp.translation_play_m / 2.0)[0]
            Rs.append(R)
            ts.append(t)
            stations.append(s)
            orients.append(orient)
    return np.array(Rs), np.array(ts), np.array(stations), np.array(orients)


def cross_positions(extent_xy: tuple[float, float], z: float) -> list[BarPlacement]:
    """The 14-position cross of thesis fig. 4.4: 7 along x through the centre (bar along x), 7
    along y (bar along y), leaving 0.6 m to the ends of the lines."""
    ex, ey = extent_xy
    cx, cy = ex / 2.0, ey / 2.0
    out = [BarPlacement(float(x), cy, 0.0, z) for x in np.linspace(0.6, ex - 0.6, 7)]
    ys = np.linspace(0.6, ey - 0.6, 8)
    ys = ys[np.argsort(np.abs(ys - cy))[1:]]  # drop the one nearest the centre (already there)
    out += [BarPlacement(cx, float(y), math.pi / 2, z) for y in np.sort(ys)]
    return out


def diagonal_positions(
    extent_xy: tuple[float, float], z: float, per_diagonal: int = 4
) -> list[BarPlacement]:
    """Positions on the two diagonals (thesis fig. 5.2), bar along the diagonal."""
    ex, ey = extent_xy
    out = []
    for sign in (1, -1):
        yaw = math.atan2(sign * ey, ex)
        for f in np.linspace(0.15, 0.85, per_diagonal + 1):
            if abs(f - 0.5) < 1e-9:
                continue  # the centre belongs to the cross
            x = f * ex
            y = f * ey if sign > 0 else (1 - f) * ey
            out.append(BarPlacement(float(x), float(y), yaw, z))
    return out[: 2 * per_diagonal]


def thesis_positions(extent_xy: tuple[float, float], z: float, n: int) -> list[BarPlacement]:
    """14 (cross), 22 (cross + 4 per diagonal) or 27 (plus 5 near the corners and centre)."""
    cross = cross_positions(extent_xy, z)
    if n == 14:
        return cross
    diag = diagonal_positions(extent_xy, z)
    if n == 22:
        return cross + diag
    if n == 27:
        ex, ey = extent_xy
        extra = [
            BarPlacement(0.9, 0.9, math.pi / 4, z),
            BarPlacement(ex - 0.9, 0.9, 3 * math.pi / 4, z),
            BarPlacement(0.9, ey - 0.9, -math.pi / 4, z),
            BarPlacement(ex - 0.9, ey - 0.9, math.pi / 4, z),
            BarPlacement(ex / 2 + 0.4, ey / 2 + 0.4, math.pi / 4, z),
        ]
        return cross + diag + extra
    raise ValueError(f"no predefined set of {n} bar positions (choose 14, 22 or 27)")


def planned_positions(
    layout,
    head_model,
    z: float,
    n: int,
    spacing_m: float = 0.250,
    start: str = "empty",
) -> list[BarPlacement]:
    """``n`` bar positions chosen by the campaign planner (``hiball_graph.planning``) on the
    *nominal* map with ``head_model`` (the head the user has), greedily from nothing
    (``start="empty"``, the default: it covers the edges better) or from the 14-position cross
    (``start="cross"``, needs n >= 14). Deterministic."""
    from hiball_graph.planning import PlanOptions, plan_campaign

    if start not in ("cross", "empty"):
        raise ValueError(f"start must be 'cross' or 'empty', not {start!r}")
    initial = []
    if start == "cross":
        initial = [(p.x, p.y, p.yaw_rad, p.z) for p in cross_positions(layout.extent_m(), z)]
        if n < len(initial):
            raise ValueError(f"a plan from the cross needs >= {len(initial)} positions, got {n}")
    opts = PlanOptions(n_positions=n, head_depth_m=-z, bar_spacing_m=spacing_m)
    plan = plan_campaign(head_model, layout, opts, initial=initial)
    return [BarPlacement(*map(float, row)) for row in plan.placements]


def edge_positions(
    extent_xy: tuple[float, float], z: float, n: int = 15, margin_m: float = 1.0
) -> list[BarPlacement]:
    """Validation bar positions near the edges (thesis §4.2.4, fig. 4.6): evenly spaced on the
    rectangle ``margin_m`` inside the edges, each bar lying along that rectangle's side with all
    its stations at least ``margin_m`` from the edges, so that every pose sees enough LEDs."""
    ex, ey = extent_xy
    half_bar = 0.375
    d = margin_m
    a, b = ex - 2 * d, ey - 2 * d
    if a <= 2 * half_bar or b <= 2 * half_bar:
        raise ValueError(f"ceiling {ex:.2f} x {ey:.2f} m too small for bars {margin_m} m inside")
    # bar centres on the rectangle, kept half a bar away from its corners
    ua, ub = a - 2 * half_bar, b - 2 * half_bar
    perimeter = 2 * (ua + ub)
    out = []
    for k in range(n):
        s = (k + 0.5) * perimeter / n
        if s < ua:
            x, y, yaw = d + half_bar + s, d, 0.0
        elif s < ua + ub:
            x, y, yaw = ex - d, d + half_bar + s - ua, math.pi / 2
        elif s < 2 * ua + ub:
            x, y, yaw = ex - d - half_bar - (s - ua - ub), ey - d, 0.0
        else:
            x, y, yaw = d, ey - d - half_bar - (s - 2 * ua - ub), math.pi / 2
        out.append(BarPlacement(float(x), float(y), yaw, z))
    return out


def random_validation_poses(
    rng: np.random.Generator,
    extent_xy: tuple[float, float],
    n: int = 1000,
    depth_m: float = 1.5,
    depth_jitter_m: float = 0.1,
    margin_m: float = 1.0,
    max_tilt_rad: float = math.radians(30.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Random head poses (thesis §4.3.1): ~1.5 m below the ceiling, >= 1 m from the edges, tilt
    <= 30 deg, any yaw. Returns R (n, 3, 3), t (n, 3)."""
    ex, ey = extent_xy
    x = rng.uniform(margin_m, ex - margin_m, n)
    y = rng.uniform(margin_m, ey - margin_m, n)
    z = -depth_m + rng.uniform(-depth_jitter_m, depth_jitter_m, n)
    yaw = rng.uniform(0, 2 * np.pi, n)
    # tilt uniform over the spherical cap of half-angle max_tilt
    cos_tilt = rng.uniform(np.cos(max_tilt_rad), 1.0, n)
    tilt = np.arccos(cos_tilt)
    azim = rng.uniform(0, 2 * np.pi, n)
    axis = np.stack([np.cos(azim), np.sin(azim), np.zeros(n)], axis=1)
    R = so3_exp(axis * tilt[:, None]) @ np.array([rot_z(a) for a in yaw])
    return R, np.stack([x, y, z], axis=1)

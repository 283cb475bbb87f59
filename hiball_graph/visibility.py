"""Which LEDs each view of the head sees from a pose (thesis §2.4.2, §4.3, eq. 4.30; docs/system.md: ceiling).

Definition ("seen", the reference implemented by ``brute_force_sightings``): LED j is seen by view
v from the head pose world_from_head (R, t) iff
  (a) its depth in the view's camera frame is > 0 (in front of the lens),
  (b) its pinhole projection ``head.project`` has |u| <= limit and |v| <= limit (the usable square,
      ``model.usable_limit`` = 0.8 by default; correction tables are not applied: this is the
      *ideal* sensor coordinate),
  (c) it emits toward the lens: the angle between the LED's emission axis (-z in W, straight down,
      ``ceiling.led_normals``) and the direction LED -> lens centre is <= 65 deg
      (``ceiling.EMISSION_HALF_ANGLE_RAD``, a 130 deg cone),
  (d) optionally, the LED-lens distance is <= ``max_range_m``.

Fast method (``visible_sightings``), after thesis §4.3: the four corners of each view's usable
square are backprojected to rays in W; the points that pass (a)-(b) form the pyramid they span
from the lens centre a. Its section at height s above the lens is A + s U (A = a_xy; U = the
section at unit height, i.e. the sensor corners "projected on the ceiling plane", eq. 2.16). U is
described by the pyramid's four facet planes, so it is defined whether or not every corner ray
points up; the emission cone (c) bounds it, because the ray lens -> LED must lie within 65 deg of
+z: U is clipped to |w| <= tan 65 deg. Real LEDs are not on z = 0 (installation tolerance
12.7 mm, tilted or estimated maps), so every height s between the map's lowest and highest LED
is covered: each edge half-plane of U is pushed out to the farther of its positions at s_lo and
s_hi, a conservative superset of every section in between. The region's bounding box is mapped to
row/column indices of the layout's nominal grid (col = x / pitch, row = y / row_spacing), widened
by the largest deviation of the map from that grid (measured on the map, not guessed), and the
LEDs of the box get the convex-polygon sign test of eq. 4.30 on their actual (x, y). Survivors
get the exact tests (a)-(d), so the result is exactly the brute-force set: the shortcut only ever
discards LEDs that provably fail (a)-(c).

Frames: W the ceiling frame (z up, head below, docs/system.md: frames), H the head frame, poses world_from_head.
Units: metres, radians; (u, v) normalized sensor coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hiball_graph.ceiling import EMISSION_HALF_ANGLE_RAD, CeilingLayout
from hiball_graph.head import N_VIEWS, HeadModel, backproject, project, sensor_corners

__all__ = [
    "LedGridIndex",
    "Sightings",
    "brute_force_sightings",
    "build_index",
    "seen_among",
    "view_footprint",
    "visible_sightings",
    "visible_sightings_batch",
]

# Slack added to the candidate polygon and box, m. It only has to exceed the rounding difference
# between backprojected corner rays and the forward projection (~1e-15 m here); being generous
# costs nothing because the exact tests follow.
_SLACK_M = 1e-7
# Poses per chunk in the batched form (bounds memory when many views fall back to the whole map).
_CHUNK_POSES = 128


@dataclass(frozen=True)
class Sightings:
    """All (pose, LED, view) triples seen, sorted by pose, then view, then LED.

    pose_index (N,) int, led_ids (N,) int (chain addresses), views (N,) int, uv (N, 2) ideal
    sensor coordinates, depth (N,) m (camera-frame z of the LED, > 0).
    """

    pose_index: np.ndarray
    led_ids: np.ndarray
    views: np.ndarray
    uv: np.ndarray
    depth: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.led_ids)
        for name in ("pose_index", "views", "depth"):
            if np.shape(getattr(self, name)) != (n,):
                raise ValueError(f"Sightings.{name}: expected shape ({n},)")
        if np.shape(self.uv) != (n, 2):
            raise ValueError(f"Sightings.uv: expected shape ({n}, 2)")

    def __len__(self) -> int:
        return len(self.led_ids)

    def pairs(self) -> set[tuple[int, int, int]]:
        """The set of (pose, led, view) triples (for comparisons and tests)."""
        return set(
            zip(self.pose_index.tolist(), self.led_ids.tolist(), self.views.tolist(), strict=True)
        )


@dataclass(frozen=True)
class LedGridIndex:
    """A map arranged on its layout's nominal row/column grid, for the footprint search.

    grid_ids[row, col] is the chain address of the LED nominally at (col * pitch, row * spacing).
    dev_x_m / dev_y_m bound |x - col * pitch| and |y - row * spacing| over the map; z_min_m and
    z_max_m bound its heights.
    """

    leds_W: np.ndarray  # (n, 3)
    grid_ids: np.ndarray  # (n_rows, n_cols) int
    pitch_m: float
    row_spacing_m: float
    dev_x_m: float
    dev_y_m: float
    z_min_m: float
    z_max_m: float

    @property
    def n_rows(self) -> int:
        return self.grid_ids.shape[0]

    @property
    def n_cols(self) -> int:
        return self.grid_ids.shape[1]


def build_index(leds_W: np.ndarray, layout: CeilingLayout) -> LedGridIndex:
    """Index a map (n_leds, 3) in W, indexed by chain address, on the layout's nominal grid."""
    leds_W = np.array(leds_W, dtype=float)
    if leds_W.shape != (layout.n_leds, 3) or not np.all(np.isfinite(leds_W)):
        raise ValueError(f"map has shape {leds_W.shape}, layout needs finite ({layout.n_leds}, 3)")
    leds_W.setflags(write=False)
    row, col = layout.row_col(np.arange(layout.n_leds))
    grid = np.empty((layout.n_rows, layout.leds_per_row), dtype=np.int64)
    grid[row, col] = np.arange(layout.n_leds)
    return LedGridIndex(
        leds_W,
        grid,
        float(layout.pitch_m),
        float(layout.row_spacing_m),
        float(np.max(np.abs(leds_W[:, 0] - col * layout.pitch_m))),
        float(np.max(np.abs(leds_W[:, 1] - row * layout.row_spacing_m))),
        float(leds_W[:, 2].min()),
        float(leds_W[:, 2].max()),
    )


def _as_poses(R_wh: np.ndarray, t_wh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R_wh, dtype=float).reshape(-1, 3, 3)
    t = np.asarray(t_wh, dtype=float).reshape(-1, 3)
    if len(R) != len(t):
        raise ValueError(f"{len(R)} rotations but {len(t)} translations")
    return R, t


def _limit(model: HeadModel, limit: float | None) -> float:
    lim = model.usable_limit if limit is None else float(limit)
    if not lim > 0:
        raise ValueError(f"usable limit must be > 0, got {lim}")
    return lim


def _empty() -> Sightings:
    i = np.zeros(0, dtype=np.int64)
    return Sightings(i, i.copy(), i.copy(), np.zeros((0, 2)), np.zeros(0))


def _exact(
    model: HeadModel,
    R: np.ndarray,
    t: np.ndarray,
    leds_W: np.ndarray,
    pose_idx: np.ndarray,
    views: np.ndarray,
    led_ids: np.ndarray,
    limit: float,
    max_range_m: float | None,
    emission_half_angle_rad: float = EMISSION_HALF_ANGLE_RAD,
) -> Sightings:
    """Tests (a)-(d) on explicit (pose, view, LED) candidates; keeps the input order."""
    p = leds_W[led_ids]
    Rp, tp = R[pose_idx], t[pose_idx]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = project(model, views, Rp, tp, p)
        uv, depth = proj.uv, proj.depth
        ok = (depth > 0) & (np.abs(uv[:, 0]) <= limit) & (np.abs(uv[:, 1]) <= limit)
    lens_W = np.einsum("nij,nj->ni", Rp, model.view_centres[views]) + tp
    to_lens = lens_W - p
    dist = np.linalg.norm(to_lens, axis=1)
    # angle(-z, lens - LED) <= half angle  <=>  (-z) . (lens - LED) >= cos(half angle) |lens - LED|
    ok &= -to_lens[:, 2] >= math.cos(emission_half_angle_rad) * dist
    if max_range_m is not None:
        ok &= dist <= max_range_m
    return Sightings(pose_idx[ok], led_ids[ok], views[ok], uv[ok], depth[ok])


def seen_among(
    model: HeadModel,
    R_wh: np.ndarray,
    t_wh: np.ndarray,
    leds_W: np.ndarray,
    led_ids: np.ndarray,
    views: np.ndarray,
    limit: float | None = None,
    max_range_m: float | None = None,
) -> Sightings:
    """The exact tests (a)-(d) on explicit candidates: candidate i is LED ``led_ids[i]`` through
    view ``views[i]`` from pose i (R (N, 3, 3), t (N, 3)). Returns the ones seen, in input
    order, with ``pose_index`` = the candidate's row (e.g. for a simulated sensor that is asked
    about one LED at a time)."""
    R, t = _as_poses(R_wh, t_wh)
    led_ids = np.asarray(led_ids, dtype=np.int64)
    views = np.asarray(views, dtype=np.int64)
    if not (len(R) == len(led_ids) == len(views)):
        raise ValueError("seen_among: one pose, LED and view per candidate")
    rows = np.arange(len(led_ids))
    return _exact(
        model,
        R,
        t,
        np.asarray(leds_W, dtype=float),
        rows,
        views,
        led_ids,
        _limit(model, limit),
        max_range_m,
    )


def brute_force_sightings(
    model: HeadModel,
    R_wh: np.ndarray,
    t_wh: np.ndarray,
    leds_W: np.ndarray,
    limit: float | None = None,
    max_range_m: float | None = None,
    views: np.ndarray | None = None,
) -> Sightings:
    """Reference: tests every LED (n, 3) in W against every view (or the subset ``views``), for
    one pose (R (3,3), t (3,)) or many (R (P,3,3), t (P,3)). Sorted by pose, view, LED."""
    R, t = _as_poses(R_wh, t_wh)
    leds_W = np.asarray(leds_W, dtype=float)
    lim = _limit(model, limit)
    n = len(leds_W)
    sel = _view_subset(views)
    all_views = np.repeat(sel, n)
    led_ids = np.tile(np.arange(n), len(sel))
    parts = [
        _exact(
            model, R, t, leds_W, np.full(len(all_views), i), all_views, led_ids, lim, max_range_m
        )
        for i in range(len(R))
    ]
    return _concat(parts)


def _concat(parts: list[Sightings]) -> Sightings:
    if not parts:
        return _empty()
    return Sightings(
        np.concatenate([s.pose_index for s in parts]).astype(np.int64),
        np.concatenate([s.led_ids for s in parts]).astype(np.int64),
        np.concatenate([s.views for s in parts]).astype(np.int64),
        np.concatenate([s.uv for s in parts]).reshape(-1, 2),
        np.concatenate([s.depth for s in parts]),
    )


def _view_subset(views: np.ndarray | None) -> np.ndarray:
    if views is None:
        return np.arange(N_VIEWS)
    v = np.unique(np.asarray(views, dtype=np.int64))
    if v.size and (v[0] < 0 or v[-1] >= N_VIEWS):
        raise ValueError(f"views must lie in 0..{N_VIEWS - 1}")
    return v


def _corner_rays_H(model: HeadModel, limit: float, views: np.ndarray) -> np.ndarray:
    """Unit directions (V, 4, 3) in H of the usable-square corners of the given views."""
    _, d = backproject(model, np.repeat(views, 4), np.tile(sensor_corners(limit), (len(views), 1)))
    return d.reshape(len(views), 4, 3)


def view_footprint(
    model: HeadModel,
    view: int,
    R_wh: np.ndarray,
    t_wh: np.ndarray,
    z_plane: float = 0.0,
    limit: float | None = None,
) -> np.ndarray | None:
    """The usable-square corners of a view projected on the plane z = z_plane of W (eq. 2.16):
    (4, 2) xy points in m, in sensor-corner order (a convex quadrilateral), or None when a corner
    ray does not reach the plane in front of the lens."""
    R, t = _as_poses(R_wh, t_wh)
    d_H = _corner_rays_H(model, _limit(model, limit), np.array([view]))[0]
    d = d_H @ R[0].T
    a = R[0] @ model.view_centres[view] + t[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (z_plane - a[2]) / d[:, 2]
    if not np.all(np.isfinite(s) & (s > 0)):
        return None
    return a[:2] + s[:, None] * d[:, :2]


def _section_lines(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edge lines of the unit-height section of the view pyramids with corner rays d (..., 4, 3).

    Facet k of the pyramid is the plane through the apex spanned by rays k and k+1, with inward
    normal N_k = +-(d_k x d_{k+1}) (the sign that puts the mean ray inside). A direction (w, 1)
    lies in the pyramid iff n_k . w >= c_k for all k, with n_k = N_k,xy / |N_k,xy| and
    c_k = -N_k,z / |N_k,xy|: (..., 4, 2) unit normals and (..., 4) offsets, valid whether or not
    every ray points up.
    """
    N = np.cross(d, np.roll(d, -1, axis=-2))
    sign = np.sign(np.einsum("...ki,...i->...k", N, d.sum(axis=-2)))
    N = N * np.where(sign == 0, 1.0, sign)[..., None]
    norm = np.maximum(np.linalg.norm(N[..., :2], axis=-1), 1e-300)
    return N[..., :2] / norm[..., None], -N[..., 2] / norm


def _section_boxes(n: np.ndarray, c: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Bounding boxes (lo, hi) (..., 2) of {w : n_k . w >= c_k} clipped to the square
    |w|_inf <= half; NaN where that polygon is empty. The polygon's vertices are among the
    pairwise intersections of its 8 edge lines: keep the feasible ones."""
    sq_n = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    ln = np.concatenate([n, np.broadcast_to(sq_n, n.shape)], axis=-2)  # (..., 8, 2)
    lc = np.concatenate([c, np.full(c.shape, -half)], axis=-1)  # (..., 8)
    i, j = np.triu_indices(8, 1)
    a1, a2, b1, b2 = ln[..., i, 0], ln[..., i, 1], ln[..., j, 0], ln[..., j, 1]
    det = a1 * b2 - a2 * b1
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        x = (lc[..., i] * b2 - a2 * lc[..., j]) / det
        y = (a1 * lc[..., j] - lc[..., i] * b1) / det
        pts = np.stack([x, y], axis=-1)  # (..., 28, 2)
        # Tolerance in w units (tan of angles ~ 1): far above rounding, far below a cell.
        ok = np.all(
            np.einsum("...lj,...pj->...pl", ln, pts) >= lc[..., None, :] - 1e-9, axis=-1
        ) & (np.abs(det) > 1e-12)
    lo = np.where(ok[..., None], pts, np.inf).min(axis=-2)
    hi = np.where(ok[..., None], pts, -np.inf).max(axis=-2)
    nothing = ~np.any(ok, axis=-1)[..., None]
    return np.where(nothing, np.nan, lo), np.where(nothing, np.nan, hi)


def _candidates(
    model: HeadModel,
    R: np.ndarray,
    t: np.ndarray,
    index: LedGridIndex,
    views: np.ndarray,
    d_H: np.ndarray,
    max_range_m: float | None,
    emission_half_angle_rad: float = EMISSION_HALF_ANGLE_RAD,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pose, view, LED) candidates of the footprint search for poses R (P,3,3), t (P,3).

    A seen LED p lies in the view's pyramid (tests a-b), emits toward the lens (test c: the ray
    lens -> LED is within 65 deg of +z, so p is above the lens, s = p_z - a_z > 0, and
    (p_xy - A) / s lies in the disc of radius tan 65 deg) and in the map's slab
    z_min <= p_z <= z_max. So (p_xy - A) / s is in U = (pyramid's unit-height section) clipped to
    the square |w| <= tan 65 deg, and s in [s_lo, s_hi]: p_xy lies in the union of A + s U.
    """
    P, V = len(R), len(views)
    a = np.einsum("pij,vj->pvi", R, model.view_centres[views]) + t[:, None, :]  # (P, V, 3) lenses
    d = np.einsum("pij,vkj->pvki", R, d_H)  # (P, V, 4, 3) corner rays in W
    s_hi = index.z_max_m - a[..., 2]  # height of the highest LED above the lens
    if max_range_m is not None:
        s_hi = np.minimum(s_hi, max_range_m)  # an LED within range is at most that far above
    s_lo = np.clip(index.z_min_m - a[..., 2], 0.0, None)
    n, c = _section_lines(d)
    w_lo, w_hi = _section_boxes(n, c, math.tan(emission_half_angle_rad))
    empty = (s_hi <= 0) | np.isnan(w_lo[..., 0])
    s_hi = np.where(empty, 0.0, s_hi)
    w_lo, w_hi = np.nan_to_num(w_lo), np.nan_to_num(w_hi)
    # Bounding box of the union of A + s U, s in [s_lo, s_hi] (linear in s: check both ends),
    # widened by the map's deviation from the nominal grid, then mapped to columns and rows.
    A = a[..., :2]
    ends = np.stack(
        [
            s_lo[..., None] * w_lo,
            s_hi[..., None] * w_lo,
            s_lo[..., None] * w_hi,
            s_hi[..., None] * w_hi,
        ],
        axis=-1,
    )
    slack = _SLACK_M + 1e-9 * s_hi[..., None]
    dev = np.array([index.dev_x_m, index.dev_y_m])
    lo = A + ends.min(axis=-1) - slack - dev
    hi = A + ends.max(axis=-1) + slack + dev
    cell = np.array([index.pitch_m, index.row_spacing_m])
    size = np.array([index.n_cols, index.n_rows])
    i0 = np.maximum(np.floor(np.clip(lo / cell, -1, size)).astype(np.int64), 0)
    i1 = np.minimum(np.ceil(np.clip(hi / cell, -1, size)).astype(np.int64), size - 1)
    extent = np.where(empty[..., None], 0, np.maximum(i1 - i0 + 1, 0)).reshape(-1, 2)
    i0 = i0.reshape(-1, 2)
    nc, nr = extent[:, 0], extent[:, 1]
    counts = nc * nr
    pair = np.repeat(np.arange(P * V), counts)
    local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    nc_p = nc[pair]
    led = index.grid_ids[i0[pair, 1] + local // nc_p, i0[pair, 0] + local % nc_p]

    # Convex-polygon test (eq. 4.30) on the actual (x, y): the sign of the cross product of an
    # edge with (point - edge start), i.e. n_k . (p_xy - A) >= s c_k for the section at height s.
    # Over s in [s_lo, s_hi] the weakest bound is min(s_lo c_k, s_hi c_k).
    bound = np.minimum(s_lo[..., None] * c, s_hi[..., None] * c) - _SLACK_M
    rel = index.leds_W[led, :2] - A.reshape(-1, 2)[pair]
    inside = np.all(
        np.einsum("nkj,nj->nk", n.reshape(-1, 4, 2)[pair], rel) >= bound.reshape(-1, 4)[pair],
        axis=1,
    )
    pair, led = pair[inside], led[inside]
    return pair // V, views[pair % V], led


def _check_index(index: LedGridIndex | None, leds_W: np.ndarray, layout: CeilingLayout):
    if index is None:
        return build_index(leds_W, layout)
    if index.leds_W.shape != np.shape(leds_W) or not np.array_equal(index.leds_W, leds_W):
        raise ValueError("index was built from another map")
    return index


def visible_sightings_batch(
    model: HeadModel,
    R_wh: np.ndarray,
    t_wh: np.ndarray,
    leds_W: np.ndarray,
    layout: CeilingLayout,
    limit: float | None = None,
    max_range_m: float | None = None,
    index: LedGridIndex | None = None,
    views: np.ndarray | None = None,
    emission_half_angle_rad: float = EMISSION_HALF_ANGLE_RAD,
) -> Sightings:
    """Every (pose, LED, view) seen from poses world_from_head R (P,3,3), t (P,3), by the
    footprint search; the same set as ``brute_force_sightings``. ``leds_W`` (n_leds, 3) in W is
    indexed by chain address; ``index`` (from ``build_index(leds_W, layout)``) saves rebuilding
    it on every call; ``views`` restricts the search to a subset of the 26 views (default all);
    ``emission_half_angle_rad`` replaces the LEDs' 65 deg cone (test c; < 90 deg), e.g. to
    predict generously on a map whose LED positions are uncertain. Sorted by pose, view, LED."""
    R, t = _as_poses(R_wh, t_wh)
    index = _check_index(index, leds_W, layout)
    lim = _limit(model, limit)
    sel = _view_subset(views)
    d_H = _corner_rays_H(model, lim, sel)
    parts = []
    for start in range(0, len(R), _CHUNK_POSES):
        Rc, tc = R[start : start + _CHUNK_POSES], t[start : start + _CHUNK_POSES]
        pose, view, led = _candidates(
            model, Rc, tc, index, sel, d_H, max_range_m, emission_half_angle_rad
        )
        s = _exact(
            model, Rc, tc, index.leds_W, pose, view, led, lim, max_range_m, emission_half_angle_rad
        )
        order = np.lexsort((s.led_ids, s.views, s.pose_index))
        parts.append(
            Sightings(
                s.pose_index[order] + start,
                s.led_ids[order],
                s.views[order],
                s.uv[order],
                s.depth[order],
            )
        )
    return _concat(parts)


def visible_sightings(
    model: HeadModel,
    R_wh: np.ndarray,
    t_wh: np.ndarray,
    leds_W: np.ndarray,
    layout: CeilingLayout,
    limit: float | None = None,
    max_range_m: float | None = None,
    index: LedGridIndex | None = None,
    views: np.ndarray | None = None,
    emission_half_angle_rad: float = EMISSION_HALF_ANGLE_RAD,
) -> Sightings:
    """Every (LED, view) seen from one pose world_from_head R (3,3), t (3,) (pose_index all 0);
    see ``visible_sightings_batch``. Sorted by view, then LED."""
    R = np.asarray(R_wh, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"visible_sightings takes one pose; R has shape {R.shape}")
    return visible_sightings_batch(
        model, R, t_wh, leds_W, layout, limit, max_range_m, index, views, emission_half_angle_rad
    )

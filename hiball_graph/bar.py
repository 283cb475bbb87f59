"""The calibration bar: stations, placements, the bar metric and the scale factor (thesis §4.2).

A tripod bar carries the HiBall plate at 4 *stations* (0..3, the thesis's 1..4; default spacing
0.25 m), in 4 plate *orientations* (0/90/180/270 deg), at each *bar position*: a *placement* is
one (bar position, orientation) and its up to four station poses. The bar's known lengths are
{(station_a, station_b): m} with a < b (a dataset's ``bar`` table). Poses off the bar have
bar_position = station = orientation_deg = -1.

- ``placements``: the grouping {(bar position, orientation): {station: pose index}} (the only
  place that groups poses by station).
- ``bar_metric`` (thesis §4.2.4): for every placement and every station pair (a, b) with a known
  length, the translation error |known − estimated distance| between the head origins at the two
  stations, and the orientation error: the relative rotation R_b R_a^T between the two station
  poses (world_from_head), the identity for a perfect bar, as a rotation vector in W (x, y, z of
  the ceiling, so the three axes mean the same thing for every orientation). The thesis keeps
  the maximum; ``BarMetric`` also gives the RMS, median, 95th percentile and the per-pair table.
  The orientation figures are meaningful only with a perfect bar: a real bar's stations are
  rotated by up to ~0.5° (thesis §5.2).
- ``BarMetric.scale_factor``: eta = mean(known / estimated), the free-bar scale (thesis §5.2),
  and ``scale_factor_gradient`` its derivative with respect to every head translation.

SI units (m, rad); ``format_bar_metric`` prints mm and degrees.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from hiball_graph.geometry import so3_log

__all__ = [
    "REQUIREMENT_ORIENTATION_RAD",
    "REQUIREMENT_POSITION_M",
    "BarMetric",
    "bar_lengths_from_table",
    "bar_metric",
    "format_bar_metric",
    "placements",
    "stats",
    "verdict",
]

REQUIREMENT_POSITION_M = 0.5e-3  # thesis table 1.1: max position error
REQUIREMENT_ORIENTATION_RAD = math.radians(0.1)  # thesis table 1.1: max orientation error


def stats(x: np.ndarray) -> dict[str, float]:
    """max, rms, median, p95 of non-negative magnitudes x (NaN when empty)."""
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        nan = float("nan")
        return {"max": nan, "rms": nan, "median": nan, "p95": nan}
    return {
        "max": float(np.max(x)),
        "rms": float(np.sqrt(np.mean(x**2))),
        "median": float(np.median(x)),
        "p95": float(np.percentile(x, 95)),
    }


def placements(
    bar_position: np.ndarray,
    orientation_deg: np.ndarray,
    station: np.ndarray,
    names: np.ndarray | None = None,
) -> dict[tuple[int, int], dict[int, int]]:
    """{(bar_position, orientation_deg): {station: pose index}} of the poses on the bar (P,)
    labels; both levels in pose-index order. Two poses in the same slot raise ValueError (named
    by ``names``, default their index)."""
    bp = np.asarray(bar_position, dtype=np.int64)
    ori = np.asarray(orientation_deg, dtype=np.int64)
    st = np.asarray(station, dtype=np.int64)
    names = np.arange(len(bp)) if names is None else np.asarray(names)
    groups: dict[tuple[int, int], dict[int, int]] = {}
    for i in np.flatnonzero(bp >= 0):
        slot = groups.setdefault((int(bp[i]), int(ori[i])), {})
        s = int(st[i])
        if s in slot:
            raise ValueError(
                f"bar: poses {names[slot[s]]} and {names[i]} are both bar position {bp[i]}, "
                f"orientation {ori[i]}, station {s}"
            )
        slot[s] = int(i)
    return groups


def bar_lengths_from_table(bar_table: Mapping[str, np.ndarray]) -> dict[tuple[int, int], float]:
    """{(station_a, station_b): length_m} from a dataset's ``bar`` table columns."""
    return {
        (int(a), int(b)): float(length)
        for a, b, length in zip(
            bar_table["station_a"], bar_table["station_b"], bar_table["length_m"]
        )
    }


def _as_lengths(lengths) -> dict[tuple[int, int], float]:
    """Known lengths from {(a, b): m}, rows (a, b, m) or a ``bar`` table's columns."""
    if isinstance(lengths, Mapping) and "station_a" in lengths:
        return bar_lengths_from_table(lengths)
    items: Iterable = (
        ((a, b, v) for (a, b), v in lengths.items()) if isinstance(lengths, Mapping) else lengths
    )
    return {(int(min(a, b)), int(max(a, b))): float(v) for a, b, v in items}


@dataclass(frozen=True)
class BarMetric:
    """Bar metric of thesis §4.2.4, one entry per (bar position, orientation, station pair).

    bar_position, orientation_deg, station_a, station_b (K,); index_a, index_b (K,) the pose
    indices at the two stations and pose_a, pose_b (K,) their names (pose ids, or the indices);
    known_m, estimated_m (K,) the known and estimated distances between the head origins;
    rotation_rad (K, 3) the rotation vector of R_b R_a^T in W. incomplete: (bar position,
    orientation, station a, station b) pairs with a known length that could not be measured
    (a pose failed or is absent).
    """

    bar_position: np.ndarray
    orientation_deg: np.ndarray
    station_a: np.ndarray
    station_b: np.ndarray
    index_a: np.ndarray
    index_b: np.ndarray
    pose_a: np.ndarray
    pose_b: np.ndarray
    known_m: np.ndarray
    estimated_m: np.ndarray
    rotation_rad: np.ndarray
    incomplete: tuple[tuple[int, int, int, int], ...] = ()

    @property
    def n_pairs(self) -> int:
        return len(self.known_m)

    @property
    def signed_error_m(self) -> np.ndarray:
        """estimated − known (K,), m."""
        return self.estimated_m - self.known_m

    @property
    def error_m(self) -> np.ndarray:
        """|known − estimated| (K,), m."""
        return np.abs(self.signed_error_m)

    @property
    def translation(self) -> dict[str, float]:
        """max (the thesis's figure), rms, median, p95 of ``error_m``, m."""
        return stats(self.error_m)

    def max_m(self) -> float | None:
        """The thesis's figure, max |known − estimated| (m); None without pairs."""
        return float(self.error_m.max()) if self.n_pairs else None

    def rms_m(self) -> float | None:
        return float(np.sqrt(np.mean(self.error_m**2))) if self.n_pairs else None

    @property
    def orientation_axes_max_rad(self) -> np.ndarray:
        """Max |rotation error| per W axis x, y, z (3,), rad (the thesis's figures)."""
        if self.n_pairs == 0:
            return np.full(3, np.nan)
        return np.max(np.abs(self.rotation_rad), axis=0)

    @property
    def orientation_axes_rms_rad(self) -> np.ndarray:
        if self.n_pairs == 0:
            return np.full(3, np.nan)
        return np.sqrt(np.mean(self.rotation_rad**2, axis=0))

    @property
    def orientation_angle(self) -> dict[str, float]:
        """Statistics of the relative rotation angle |rotvec| (rad)."""
        return stats(np.linalg.norm(self.rotation_rad, axis=1))

    def scale_factor(self) -> float | None:
        """eta = mean(known / estimated) (1 if perfect); None without bar pairs."""
        return float(np.mean(self.known_m / self.estimated_m)) if self.n_pairs else None

    def scale_factor_gradient(self, t: np.ndarray) -> np.ndarray:
        """(P, 3) derivative of eta (``scale_factor`` over these pairs, with estimated distances
        ||t_a − t_b||) with respect to every head translation ``t`` (P, 3), m^-1 (zero off the
        bar; zeros without bar pairs)."""
        grad = np.zeros_like(np.asarray(t, dtype=float))
        for ia, ib, length in zip(self.index_a, self.index_b, self.known_m):
            d = t[ia] - t[ib]
            r = float(np.linalg.norm(d))
            g = -length / r**3 * d / self.n_pairs  # d(length / r) / d t_a
            grad[ia] += g
            grad[ib] -= g
        return grad

    def per_pair(self) -> list[dict]:
        """Per station pair: known length, count, max and RMS error, mean signed error (m)."""
        out = []
        for a, b in sorted(set(zip(self.station_a.tolist(), self.station_b.tolist()))):
            m = (self.station_a == a) & (self.station_b == b)
            e = self.error_m[m]
            out.append(
                {
                    "stations": [a, b],
                    "known_m": float(self.known_m[m][0]),
                    "n": int(m.sum()),
                    "max_m": float(e.max()),
                    "rms_m": float(np.sqrt(np.mean(e**2))),
                    "mean_signed_m": float(np.mean(self.estimated_m[m] - self.known_m[m])),
                }
            )
        return out

    def summary_dict(self) -> dict:
        """JSON-ready summary (SI units) with the per-pair table."""
        return {
            "n_pairs": self.n_pairs,
            "n_incomplete": len(self.incomplete),
            "incomplete": [list(x) for x in self.incomplete],
            "translation_error_m": self.translation,
            "orientation_axes_max_rad": self.orientation_axes_max_rad.tolist(),
            "orientation_axes_rms_rad": self.orientation_axes_rms_rad.tolist(),
            "orientation_angle_rad": self.orientation_angle,
            "orientation_note": (
                "relative rotation between the stations' poses vs identity, rotation vector in W; "
                "meaningful only with a perfect bar (a real bar's stations differ by up to ~0.5°)"
            ),
            "pairs": [
                {
                    "bar_position": int(self.bar_position[k]),
                    "orientation_deg": int(self.orientation_deg[k]),
                    "station_a": int(self.station_a[k]),
                    "station_b": int(self.station_b[k]),
                    "pose_a": int(self.pose_a[k]),
                    "pose_b": int(self.pose_b[k]),
                    "known_m": float(self.known_m[k]),
                    "estimated_m": float(self.estimated_m[k]),
                    "rotation_rad": self.rotation_rad[k].tolist(),
                }
                for k in range(self.n_pairs)
            ],
        }


def bar_metric(
    R: np.ndarray,
    t: np.ndarray,
    bar_position: np.ndarray,
    station: np.ndarray,
    orientation_deg: np.ndarray,
    lengths,
    valid: np.ndarray | None = None,
    pose_ids: np.ndarray | None = None,
) -> BarMetric:
    """Bar metric (thesis §4.2.4) of poses R (P, 3, 3), t (P, 3) (world_from_head, m).

    bar_position, station, orientation_deg (P,) label each pose (-1: not on the bar, ignored).
    lengths: known station spacings, {(a, b): m}, rows (a, b, m), or a ``bar`` table's columns
    (none: an empty metric). valid (P,): poses to use (default: finite R and t). pose_ids (P,)
    name the poses in the result (default: their index). Every pair (a, b) with a known length
    at every placement gives one entry, placements and pairs in sorted order; pairs whose pose
    is missing or invalid are listed in ``incomplete``. Two poses in the same slot raise
    ValueError.
    """
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    bp = np.asarray(bar_position, dtype=np.int64)
    st = np.asarray(station, dtype=np.int64)
    ori = np.asarray(orientation_deg, dtype=np.int64)
    P = len(t)
    if R.shape != (P, 3, 3) or t.shape != (P, 3) or not (bp.shape == st.shape == ori.shape == (P,)):
        raise ValueError("bar_metric: expected R (P, 3, 3), t (P, 3) and (P,) labels")
    ok = np.all(np.isfinite(t), axis=1) & np.all(np.isfinite(R), axis=(1, 2))
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    names = np.arange(P) if pose_ids is None else np.asarray(pose_ids, dtype=np.int64)
    known = _as_lengths(lengths)
    rows: list[tuple] = []
    incomplete: list[tuple[int, int, int, int]] = []
    for (b, o), slot in sorted(placements(bp, ori, st, names).items()):
        for (a, c), length in sorted(known.items()):
            ia, ic = slot.get(a), slot.get(c)
            if ia is None or ic is None or not ok[ia] or not ok[ic]:
                incomplete.append((b, o, a, c))
                continue
            rows.append((b, o, a, c, ia, ic, names[ia], names[ic], length))
    cols = list(zip(*rows)) if rows else [()] * 9
    ia = np.array(cols[4], dtype=np.int64)
    ic = np.array(cols[5], dtype=np.int64)
    if rows:
        est = np.linalg.norm(t[ic] - t[ia], axis=1)
        rot = so3_log(R[ic] @ np.swapaxes(R[ia], 1, 2))
    else:
        est, rot = np.zeros(0), np.zeros((0, 3))
    return BarMetric(
        np.array(cols[0], dtype=np.int64),
        np.array(cols[1], dtype=np.int64),
        np.array(cols[2], dtype=np.int64),
        np.array(cols[3], dtype=np.int64),
        ia,
        ic,
        np.array(cols[6], dtype=np.int64),
        np.array(cols[7], dtype=np.int64),
        np.array(cols[8], dtype=float),
        est,
        rot.reshape(-1, 3),
        tuple(incomplete),
    )


def verdict(ok: bool) -> str:
    """The verdict on a requirement: 'meets' or 'does NOT meet'."""
    return "meets" if ok else "does NOT meet"


def format_bar_metric(m: BarMetric) -> list[str]:
    """Human summary lines (mm, degrees) of a bar metric, with the requirement of table 1.1."""
    if m.n_pairs == 0:
        return [f"bar metric: no complete station pair ({len(m.incomplete)} incomplete)"]
    tr = m.translation
    ax = np.degrees(m.orientation_axes_max_rad)
    axr = np.degrees(m.orientation_axes_rms_rad)
    n_groups = len(set(zip(m.bar_position.tolist(), m.orientation_deg.tolist())))
    return [
        f"bar metric: {m.n_pairs} station pairs over {n_groups} (bar position, orientation)"
        + (f", {len(m.incomplete)} pairs incomplete (a pose failed)" if m.incomplete else ""),
        f"  translation |known - estimated|: max {tr['max'] * 1e3:.4f} mm, RMS "
        f"{tr['rms'] * 1e3:.4f} mm, median {tr['median'] * 1e3:.4f} mm, 95% "
        f"{tr['p95'] * 1e3:.4f} mm",
        f"  orientation between stations, max per axis x/y/z (W): {ax[0]:.4f} / {ax[1]:.4f} / "
        f"{ax[2]:.4f} deg (RMS {axr[0]:.4f} / {axr[1]:.4f} / {axr[2]:.4f} deg)",
        "    (meaningful only with a perfect bar: a real bar's stations are rotated by up to "
        "~0.5 deg)",
        f"  requirement (thesis table 1.1, max <= 0.5 mm): {verdict(tr['max'] <= REQUIREMENT_POSITION_M)}",
    ]

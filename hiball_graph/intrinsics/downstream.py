"""Head models compared where the tracker uses them: LEDs at tracking distances (1.3-2.5 m).

The goniometer sees its LED at 0.6-1.4 m, and correction tables fitted there absorb much of a
wrong model's error at those distances (a model without the goniometer's axis offset moves the
lens centres by 0.1-0.2 mm and still fits). Under the ceiling the LEDs are 1.3-2.5 m away, and
there the models part. ``tracking_points`` samples each view's usable window at those distances
(a grid of sensor points back-projected through a reference head, m in the head frame H);
``predicted_uv`` is what a head model predicts the LEPD reports there (projection, then the
correction tables, interpolated in distance); ``compare_at_tracking_distances`` gives, per model,
the differences to the reference model and, when a true measurement function is given (a
simulation's truth, passed in by the caller), to the truth:
- in normalized sensor units, RMS per axis and max of |delta (u, v)|;
- in mm at the LED: the lateral offset of the LED that would explain the difference,
  depth x |delta (x_n, y_n)| with (x_n, y_n) the normalized image coordinates of the view;
- against ``lepd.reading_sigma`` there, the noise of one tracking sighting (a difference of the
  order of it biases every sighting of that view by a whole sigma).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hiball_graph.head import N_VIEWS, VIEW_LENS, HeadModel, backproject, project_head
from hiball_graph.lepd import reading_sigma

__all__ = [
    "TRACKING_DISTANCES_M",
    "Difference",
    "TrackingPoints",
    "compare_at_tracking_distances",
    "predicted_uv",
    "tracking_distance_markdown",
    "tracking_points",
]

TRACKING_DISTANCES_M = (1.3, 1.9, 2.5)
"""LED distances under the ceiling: 1.35-1.65 m below it, up to ~30 deg off the vertical."""

MeasureFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class TrackingPoints:
    """LED positions p_H (N, 3) m in H, the view (N,) that sees each, its distance (N,) m."""

    views: np.ndarray
    p_H: np.ndarray
    distance_m: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.views)
        if self.p_H.shape != (n, 3) or self.distance_m.shape != (n,) or n == 0:
            raise ValueError("TrackingPoints: views (N,), p_H (N, 3), distance_m (N,), N > 0")


def tracking_points(
    reference: HeadModel,
    distances_m: tuple[float, ...] = TRACKING_DISTANCES_M,
    grid: int = 5,
    half_width: float = 0.7,
    views: tuple[int, ...] | None = None,
) -> TrackingPoints:
    """A grid x grid square of sensor points within +-``half_width`` of every view (or of
    ``views``), back-projected through ``reference`` to each distance from the lens centre."""
    if grid < 2 or not 0 < half_width <= 1 or not distances_m or min(distances_m) <= 0:
        raise ValueError("tracking_points: grid >= 2, 0 < half_width <= 1, distances > 0")
    g = np.linspace(-half_width, half_width, grid)
    uv = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    chosen = np.arange(N_VIEWS) if views is None else np.asarray(views, dtype=np.int64)
    views = np.repeat(chosen, len(uv))
    origins, dirs = backproject(reference, views, np.tile(uv, (len(chosen), 1)))
    d = np.asarray(distances_m, dtype=float)
    p = origins[None] + d[:, None, None] * dirs[None]
    return TrackingPoints(np.tile(views, len(d)), p.reshape(-1, 3), np.repeat(d, len(views)))


def predicted_uv(head: HeadModel, views: np.ndarray, p_H: np.ndarray) -> np.ndarray:
    """What ``head`` predicts the LEPD reports (N, 2): the projection, then the inverse of its
    correction tables at the LED's distance from the lens centre."""
    uv = project_head(head, views, p_H).uv
    if not head.tables:
        return uv
    dist = np.linalg.norm(p_H - head.lens_centres[VIEW_LENS[views]], axis=1)
    return head.measured_from_ideal(views, uv, dist)


@dataclass(frozen=True)
class Difference:
    """Differences of predicted (u, v) over tracking points: RMS per axis and max of the norm
    (sensor units), the same as a lateral LED offset (mm), the RMS over the sighting sigma there,
    and the RMS per axis per distance {m: sensor units}."""

    rms_uv: float
    max_uv: float
    rms_mm: float
    max_mm: float
    rms_over_sigma: float
    per_distance_rms_uv: dict[float, float]

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["per_distance_rms_uv"] = {f"{k:g}": v for k, v in self.per_distance_rms_uv.items()}
        return d


def _difference(
    head: HeadModel, pts: TrackingPoints, uv_a: np.ndarray, uv_b: np.ndarray
) -> Difference:
    delta = uv_a - uv_b
    v = pts.views
    dy = delta[:, 1] / head.fy[v]
    dx = (delta[:, 0] - head.skew[v] * dy) / head.fx[v]
    depth = project_head(head, v, pts.p_H).depth
    mm = depth * np.hypot(dx, dy) * 1e3
    norm = np.linalg.norm(delta, axis=1)
    sigma = reading_sigma(pts.distance_m, np.ones(len(v)))
    per_d = {
        float(d): float(np.sqrt(np.mean(delta[pts.distance_m == d] ** 2)))
        for d in np.unique(pts.distance_m)
    }
    return Difference(
        float(np.sqrt(np.mean(delta**2))),
        float(norm.max()),
        float(np.sqrt(np.mean(mm**2))),
        float(mm.max()),
        float(np.sqrt(np.mean((delta / sigma[:, None]) ** 2))),
        per_d,
    )


def compare_at_tracking_distances(
    heads: dict[str, HeadModel],
    reference: str,
    truth: MeasureFn | None = None,
    points: TrackingPoints | None = None,
) -> dict[str, dict[str, Difference]]:
    """{"vs_reference": {model: Difference}, "vs_truth": {model: Difference}} over
    ``points`` (default: ``tracking_points(heads[reference])``); ``truth(views, p_H)`` is the
    true measurement (noise-free), when known. The reference model itself is left out of
    "vs_reference"."""
    if reference not in heads:
        raise ValueError(f"reference model {reference!r} is not among {sorted(heads)}")
    pts = points or tracking_points(heads[reference])
    pred = {m: predicted_uv(h, pts.views, pts.p_H) for m, h in heads.items()}
    ref = heads[reference]
    out: dict[str, dict[str, Difference]] = {
        "vs_reference": {
            m: _difference(ref, pts, pred[m], pred[reference]) for m in heads if m != reference
        },
        "vs_truth": {},
    }
    if truth is not None:
        true_uv = truth(pts.views, pts.p_H)
        out["vs_truth"] = {m: _difference(ref, pts, pred[m], true_uv) for m in heads}
    return out


def tracking_distance_markdown(
    check: dict[str, dict[str, Difference]], reference: str, labels: dict[str, str] | None = None
) -> str:
    """Report section: the differences at tracking distances, per model."""
    labels = labels or {}
    dists = sorted({d for g in check.values() for x in g.values() for d in x.per_distance_rms_uv})
    lines = [
        f"## At tracking distances ({', '.join(f'{d:g}' for d in dists)} m)",
        "",
        "Predicted (u, v) of LEDs over every view's usable window (projection, then the tables "
        "at the LED's distance), compared between the models and, when the truth is known, with "
        "it. RMS per axis and max in 1e-4 sensor units; the same as a lateral offset of the LED "
        "in mm; RMS over the σ of one tracking sighting there. A difference of the order of "
        "that σ biases every sighting: the models cannot both be right.",
        "",
        "| compared | RMS / max (1e-4) | per distance RMS (1e-4) | at the LED RMS / max (mm) "
        "| RMS / sighting σ |",
        "|---|---|---|---|---|",
    ]
    for group, what in (
        ("vs_reference", f"vs {labels.get(reference, reference)}"),
        ("vs_truth", "vs truth"),
    ):
        for m, x in check.get(group, {}).items():
            per_d = ", ".join(f"{v * 1e4:.3f}" for _, v in sorted(x.per_distance_rms_uv.items()))
            lines.append(
                f"| {labels.get(m, m)} {what} | {x.rms_uv * 1e4:.3f} / {x.max_uv * 1e4:.3f} | "
                f"{per_d} | {x.rms_mm:.3f} / {x.max_mm:.3f} | {x.rms_over_sigma:.3f} |"
            )
    return "\n".join(lines) + "\n"

"""Plots and rerun recording of the intrinsic calibration report (thesis §5.3, docs/intrinsics.md).

Units: residuals are predicted - measured (or, with tables, predicted - ideal) in *normalized
sensor units* (1 = the LEPD half-width, 2.2 mm nominal), shown as 1e-4 of these units
(1e-4 = 0.22 µm on the sensor). Positions in m, head frame H.

- ``plot_residual_fields``: one quiver panel per view (6 x 5 grid, 26 used) of the residuals
  averaged in 12 x 12 bins over the sensor; arrows magnified by a factor printed in the title,
  chosen from the 95th percentile of the bin means (one bad bin does not shrink the others);
  colour = bin RMS on a scale clipped at its 98th percentile. ``distance`` restricts it to the
  readings at one LED distance.
- ``write_rerun``: an .rrd with the head drawn in place (lenses, boresights, sensors on their
  faces), the goniometer LED directions coloured by residual, the per-view residual fields at
  each LED distance (one 2-D view per distance: the 26 sensors side by side, binned mean
  residual arrows), the per-view RMS (bars and a series on a ``view`` timeline), a text panel
  with the units and the worst views, and the blueprint laying it out.

matplotlib via a bare ``Figure`` (Agg, no pyplot state); all rerun calls live in ``viz``.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from hiball_graph.fileio import atomic_write_bytes
from hiball_graph.head import HALF_WIDTH_M, N_VIEWS, VIEWS, HeadModel
from hiball_graph.viz.scales import robust_limits

__all__ = ["plot_residual_fields", "write_rerun"]

UNIT = 1e-4  # residuals are shown in 1e-4 normalized sensor units
UNIT_TEXT = (
    f"1e-4 normalized sensor units (1 unit = LEPD half-width {HALF_WIDTH_M * 1e3:.1f} mm, so "
    f"1e-4 = {UNIT * HALF_WIDTH_M * 1e6:.2f} µm on the sensor)"
)
GRID_PITCH = 2.4  # 2-D field views: view v's sensor drawn at ((v % 6), (v // 6)) * pitch


def _save(fig: Figure, path: str | Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def _binned(uv: np.ndarray, res: np.ndarray, bins: int = 12, limit: float = 0.8):
    edges = np.linspace(-limit, limit, bins + 1)
    iu = np.clip(np.digitize(uv[:, 0], edges) - 1, 0, bins - 1)
    iv = np.clip(np.digitize(uv[:, 1], edges) - 1, 0, bins - 1)
    idx = iv * bins + iu
    n = np.bincount(idx, minlength=bins * bins)
    mean = np.stack([np.bincount(idx, res[:, k], bins * bins) for k in range(2)], 1)
    sq = np.bincount(idx, np.sum(res**2, axis=1) / 2, bins * bins)
    ok = n > 0
    mean[ok] /= n[ok, None]
    rms = np.sqrt(np.where(ok, sq / np.maximum(n, 1), np.nan))
    centres = 0.5 * (edges[:-1] + edges[1:])
    cu, cv = np.meshgrid(centres, centres)
    return cu.ravel()[ok], cv.ravel()[ok], mean[ok], rms[ok]


def binned_fields(views: np.ndarray, uv: np.ndarray, residual: np.ndarray, limit: float = 0.8):
    """Per view: (bin centres u, v, mean residual (K, 2), RMS (K,)) or None without readings."""
    out = []
    for v in range(N_VIEWS):
        m = views == v
        out.append(_binned(uv[m], residual[m], limit=limit) if np.any(m) else None)
    return out


def _scales(binned) -> tuple[float, tuple[float, float]]:
    """(arrow magnification: p95 bin mean ~ one bin long, colour limits of the bin RMS)."""
    means = [np.linalg.norm(b[2], axis=1) for b in binned if b is not None and len(b[2])]
    rms = [b[3] for b in binned if b is not None and len(b[3])]
    if not means:
        return 1.0, (0.0, 1.0)
    p95 = float(np.percentile(np.concatenate(means), 95))
    _, hi = robust_limits(np.concatenate(rms) / UNIT)
    return (0.12 / p95 if p95 > 0 else 1.0), (0.0, hi)


def plot_residual_fields(
    views: np.ndarray,
    uv: np.ndarray,
    residual: np.ndarray,
    path: str | Path,
    title: str,
    limit: float = 0.8,
    distance: np.ndarray | None = None,
    at_distance_m: float | None = None,
) -> Path:
    """Quiver of each view's binned residual field (module docstring); with ``distance`` and
    ``at_distance_m`` only the readings at that LED distance."""
    if at_distance_m is not None and distance is not None:
        m = np.isclose(distance, at_distance_m)
        views, uv, residual = views[m], uv[m], residual[m]
        title = f"{title}, LED at {at_distance_m:g} m"
    fig = Figure(figsize=(15, 17))
    axes = fig.subplots(6, 5).ravel()
    binned = binned_fields(views, uv, residual, limit)
    scale, clim = _scales(binned)
    for v, ax in enumerate(axes):
        if v >= N_VIEWS:
            ax.set_visible(False)
            continue
        lens, sensor = VIEWS[v]
        b = binned[v]
        if b is not None and len(b[0]):
            cu, cv, mean, rms = b
            q = ax.quiver(
                cu,
                cv,
                mean[:, 0] * scale,
                mean[:, 1] * scale,
                rms / UNIT,
                angles="xy",
                scale_units="xy",
                scale=1.0,
                cmap="viridis",
                clim=clim,
            )
            fig.colorbar(q, ax=ax, fraction=0.046, pad=0.02, extend="max")
            total = float(np.sqrt(np.mean(residual[views == v] ** 2)))
            ax.set_title(f"view {v} ({lens}→{sensor}) RMS {total / UNIT:.2f}", fontsize=9)
        else:
            ax.set_title(f"view {v} ({lens}→{sensor}): no data", fontsize=9)
        ax.set_xlim(-1, 1)
        ax.set_ylim(-1, 1)
        ax.set_aspect("equal")
        ax.set_xlabel("u (normalized)", fontsize=7)
        ax.set_ylabel("v (normalized)", fontsize=7)
        ax.tick_params(labelsize=7)
    fig.suptitle(
        f"{title}\narrows: binned mean residual ×{scale:.0f} (p95 bin ≈ one bin long); colour: "
        f"bin RMS, clipped at p98 = {clim[1]:.3g}\nunits: {UNIT_TEXT}",
        fontsize=12,
    )
    return _save(fig, path)


def intrinsics_blueprint(distances: list[float]):
    import rerun.blueprint as rrb

    fields = [
        rrb.Spatial2DView(origin=f"fields/{_dname(d)}", name=f"residual fields, LED at {d:g} m")
        for d in distances
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="head", name="head (H, m) and LED directions"),
                rrb.Tabs(rrb.TextDocumentView(origin="review/summary", name="units, worst views")),
            ),
            rrb.Vertical(
                rrb.Tabs(*fields),
                rrb.Tabs(
                    rrb.BarChartView(origin="bars/rms_per_view", name="RMS per view"),
                    rrb.TimeSeriesView(origin="plots/rms_per_view", name="RMS per view (series)"),
                ),
                row_shares=[2, 1],
            ),
            column_shares=[1, 1.4],
        ),
        collapse_panels=True,
    )


def _dname(d: float) -> str:
    return f"d_{round(d * 1000):04d}mm"


def write_rerun(
    head: HeadModel,
    led_positions_H: np.ndarray,
    residual: np.ndarray,
    per_view_rms: dict[str, np.ndarray],
    path: str | Path,
    views: np.ndarray | None = None,
    uv: np.ndarray | None = None,
    distance: np.ndarray | None = None,
    max_points: int = 30000,
) -> Path:
    """Write a rerun recording (.rrd) of the calibrated head and its residuals (module
    docstring). ``views``, ``uv``, ``distance``: per reading, for the residual fields."""
    import rerun as rr

    from hiball_graph.viz.recording import Recording, log_head, markdown_table, view_annotations

    distances = [] if distance is None else sorted(float(d) for d in np.unique(distance))
    with Recording("hiball-intrinsics", intrinsics_blueprint(distances)) as recording:
        rec = recording.rec
        rec.log("head", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("head", view_annotations(), static=True)
        log_head(rec, "head", head, boresight_m=0.03)
        n = len(led_positions_H)
        idx = np.linspace(0, n - 1, min(n, max_points)).astype(np.int64)
        mag = np.linalg.norm(residual[idx], axis=1) / UNIT
        _, hi = robust_limits(mag)
        from hiball_graph.viz.scales import rgb

        p = led_positions_H[idx]
        p = p / np.linalg.norm(p, axis=1, keepdims=True) * 0.1  # directions on a 10 cm sphere
        rec.log(
            "head/led_directions",
            rr.Points3D(p, colors=rgb(mag, 0.0, hi, "viridis"), radii=0.0004),
            rr.AnyValues(residual_1e4=mag),
            static=True,
        )
        fields_text = []
        if views is not None and uv is not None and distance is not None:
            fields_text = _log_fields(rec, views, uv, residual, distance, distances)
        names = list(per_view_rms)
        for model, rms in per_view_rms.items():
            name = model.replace("+", "_")  # an entity path part
            rec.log(
                f"bars/rms_per_view/{name}", rr.BarChart(np.nan_to_num(rms) / UNIT), static=True
            )
            rec.log(f"plots/rms_per_view/{name}", rr.SeriesLines(names=model), static=True)
            rec.send_columns(
                f"plots/rms_per_view/{name}",
                indexes=[rr.TimeColumn("view", sequence=np.arange(N_VIEWS))],
                columns=rr.Scalars.columns(scalars=np.nan_to_num(rms) / UNIT),
            )
        first = per_view_rms[names[0]] if names else np.full(N_VIEWS, np.nan)
        order = np.argsort(-np.nan_to_num(first, nan=-1.0))
        text = [
            "# Intrinsic calibration",
            f"Residual units: {UNIT_TEXT}. Bars and series: RMS per view of predicted - "
            "measured, without tables; x = view.",
            "",
            f"LED directions (`head/led_directions`, 10 cm sphere around H): colour = residual, "
            f"viridis 0..{hi:.3g} (p98).",
            "",
            *fields_text,
            "",
            f"## Worst views ({names[0] if names else '-'})",
            markdown_table(
                ["view", "lens -> sensor", *[f"RMS {m}" for m in names]],
                [
                    [
                        int(v),
                        f"{VIEWS[v][0]} -> {VIEWS[v][1]}",
                        *[float(per_view_rms[m][v] / UNIT) for m in names],
                    ]
                    for v in order[:10]
                ],
            ),
        ]
        rec.log(
            "review/summary",
            rr.TextDocument("\n".join(text), media_type=rr.MediaType.MARKDOWN),
            static=True,
        )
        return recording.save(path)


def _log_fields(rec, views, uv, residual, distance, distances) -> list[str]:
    """Per LED distance: the 26 sensors side by side (usable square, label) and each view's
    binned mean residual as 2-D arrows (one magnification for all, stated)."""
    import rerun as rr

    per_d = {
        d: binned_fields(
            views[np.isclose(distance, d)],
            uv[np.isclose(distance, d)],
            residual[np.isclose(distance, d)],
        )
        for d in distances
    }
    scale, clim = _scales([b for bs in per_d.values() for b in bs])
    from hiball_graph.viz.scales import rgb

    # 2-D views are y-down: a sensor's v is drawn upward (-y), rows of views go down
    offsets = np.array([[(v % 6) * GRID_PITCH, (v // 6) * GRID_PITCH] for v in range(N_VIEWS)])
    flip = np.array([1.0, -1.0])
    for d, bs in per_d.items():
        base = f"fields/{_dname(d)}"
        rec.log(
            f"{base}/sensors",
            rr.Boxes2D(
                centers=offsets,
                half_sizes=np.full((N_VIEWS, 2), 0.8),
                labels=[f"view {v:02d} ({VIEWS[v][0]}->{VIEWS[v][1]})" for v in range(N_VIEWS)],
                colors=[160, 160, 160],
            ),
            static=True,
        )
        for v, b in enumerate(bs):
            if b is None or not len(b[0]):
                continue
            cu, cv, mean, rms = b
            rec.log(
                f"{base}/view_{v:02d}",
                rr.Arrows2D(
                    origins=np.stack([cu, cv], 1) * flip + offsets[v],
                    vectors=mean * scale * flip,
                    colors=rgb(rms / UNIT, clim[0], clim[1], "viridis"),
                ),
                rr.AnyValues(
                    mean_u_1e4=mean[:, 0] / UNIT, mean_v_1e4=mean[:, 1] / UNIT, rms_1e4=rms / UNIT
                ),
                static=True,
            )
    return [
        f"Residual fields (`fields/d_XXXXmm`, one 2-D view per LED distance): the 26 sensors "
        f"side by side (u right, v up, usable square |u|, |v| <= 0.8), 12 x 12 bins; arrows = "
        f"binned mean residual x{scale:.0f} (same for every distance); colour = bin RMS, "
        f"viridis 0..{clim[1]:.3g} (p98, {UNIT_TEXT.split(' (')[0]})."
    ]

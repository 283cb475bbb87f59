"""Plots and rerun recording of a tracking run (all tracking visualization lives here).

- ``plot_errors``: position (mm) and orientation (deg) error vs time, with the tracker's reported
  1-sigma (PNG);
- ``plot_latency``: histogram of the per-sighting processing time (ms, log scale) (PNG);
- ``plot_innovation``: whitened innovation size sqrt(d2) of the tested sightings vs time
  (accepted and gated apart, untested never drawn), the gate, the losses and
  re-initializations, and the per-view whitened RMS per 1 s window (PNG);
- ``TrackRecorder``: rerun 0.41 recording (``viz.recording.Recording``), also streamed live
  with ``--spawn``/``--connect``: the map (LEDs coloured by their innovation RMS on the fixed
  0..5 sigma scale, with ids and counts as ``Led:*`` components), the estimated trajectory with
  its 1-sigma and, with truth, the true one; the head and its 3-sigma position ellipsoid
  (x100) on the ``time`` timeline; per tested sighting its whitened innovation size (one series
  per view, ``plots/innovation/view_VV``; untested sightings are not logged); the gated ones
  with their reason; per-view and per-LED (the worst) statistics per 1 s window; the losses and
  re-initializations (text log and 3-D markers); latency and, with truth, errors; a text panel
  of the worst views and LEDs and the blueprint laying it out.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["TrackRecorder", "plot_errors", "plot_innovation", "plot_latency", "tracking_blueprint"]


def plot_errors(
    path: str | Path,
    t: np.ndarray,
    e_pos_m: np.ndarray,
    e_rot_rad: np.ndarray,
    sigma_p: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """Error vs time (two panels) as a PNG."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 5.5), constrained_layout=True)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ax1.plot(t, e_pos_m * 1e3, lw=0.6, label="|p error|")
    if sigma_p is not None and len(sigma_p):
        ax1.plot(
            t,
            np.linalg.norm(sigma_p, axis=1) * 1e3,
            lw=0.6,
            alpha=0.8,
            label="reported 1-sigma (norm)",
        )
    ax1.set_ylabel("position error (mm)")
    ax1.legend(loc="upper right")
    ax1.grid(alpha=0.3)
    ax2.plot(t, np.degrees(e_rot_rad), lw=0.6, color="C2")
    ax2.set_ylabel("orientation error (deg)")
    ax2.set_xlabel("time (s)")
    ax2.grid(alpha=0.3)
    if title:
        ax1.set_title(title)
    fig.savefig(path, dpi=110)
    return Path(path)


def plot_latency(path: str | Path, latency_s: np.ndarray, title: str = "") -> Path:
    """Histogram of per-sighting latency (ms) with p50/p99 marks, as a PNG."""
    from matplotlib.figure import Figure

    ms = np.asarray(latency_s) * 1e3
    fig = Figure(figsize=(7, 4), constrained_layout=True)
    ax = fig.subplots()
    lo = max(ms.min(), 1e-4) if len(ms) else 1e-4
    hi = max(ms.max(), lo * 10) if len(ms) else 1.0
    ax.hist(ms, bins=np.logspace(np.log10(lo), np.log10(hi), 80))
    ax.set_xscale("log")
    ax.set_yscale("log")
    for q, c in ((50, "k"), (99, "r")):
        if len(ms):
            v = np.percentile(ms, q)
            ax.axvline(v, color=c, ls="--", lw=1, label=f"p{q} = {v:.3f} ms")
    ax.set_xlabel("latency per sighting (ms)")
    ax.set_ylabel("sightings")
    ax.legend()
    if title:
        ax.set_title(title)
    fig.savefig(path, dpi=110)
    return Path(path)


WINDOW_S = 1.0  # statistics windows
ELLIPSOID_SIGMAS = 3.0
ELLIPSOID_MAGNIFY = 100.0
N_WORST_LEDS = 10
REVISION_LAG = 64  # sightings a tracker may still revise (> burst, > a state's second test)


def plot_innovation(path: str | Path, decisions, gate_chi2: float, title: str = "") -> Path:
    """Whitened innovation of the tested sightings over time and per-view RMS (PNG)."""
    from matplotlib.figure import Figure

    from hiball_graph.head import N_VIEWS
    from hiball_graph.tracking.decisions import Reason

    d = decisions
    t, w = d.t[: d.n], d.whitened
    r = d.reason[: d.n]
    fig = Figure(figsize=(10, 7), constrained_layout=True)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    acc = d.accepted
    gated = d.rejected
    flagged = r == Reason.LED_FLAGGED
    ax1.plot(t[acc], w[acc], ",", color="C0", alpha=0.5, label=f"used ({acc.sum()})")
    ax1.plot(t[gated], w[gated], "x", ms=3, color="tab:red", label=f"rejected ({gated.sum()})")
    if flagged.any():
        ax1.plot(
            t[flagged],
            w[flagged],
            ".",
            ms=2,
            color="tab:purple",
            label=f"LED flagged, not used ({flagged.sum()})",
        )
    ax1.axhline(np.sqrt(gate_chi2), color="k", ls="--", lw=0.8, label=f"gate sqrt({gate_chi2:.3g})")
    for e in d.events:
        if e.kind in ("initialized", "reinitialized", "lost"):
            ax1.axvline(e.t, color="tab:orange" if e.kind != "lost" else "tab:red", lw=0.8)
    ax1.set_yscale("log")
    ax1.set_ylabel("whitened innovation sqrt(d2) (sigma)")
    untested = int(np.sum(~d.tested))
    ax1.set_title(
        (title + ": " if title else "")
        + f"tested sightings only ({untested} untested not drawn); vertical lines: "
        "orange (re)initialization, red loss"
    )
    ax1.legend(loc="upper right", fontsize=8)
    tw, _, _, rms = d.windowed(d.view, N_VIEWS, WINDOW_S)
    if len(tw):
        im = ax2.imshow(
            rms.T,
            aspect="auto",
            origin="lower",
            cmap="plasma",
            vmin=0,
            vmax=5,
            extent=(tw[0], tw[-1] + WINDOW_S, -0.5, N_VIEWS - 0.5),
            interpolation="nearest",
        )
        fig.colorbar(im, ax=ax2, label="whitened RMS per axis (sigma), fixed 0..5", extend="max")
    ax2.set_ylabel("view")
    ax2.set_xlabel("time (s)")
    ax2.set_title(
        f"per view, per {WINDOW_S:g} s window: whitened innovation RMS (blank: none tested)"
    )
    fig.savefig(path, dpi=110)
    return Path(path)


def tracking_blueprint():
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="ceiling, trajectory, head"),
            rrb.Vertical(
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="plots/innovation", name="innovation per view"),
                    rrb.TimeSeriesView(origin="stats/view", name="per-view RMS per window"),
                    rrb.TimeSeriesView(origin="stats/led", name="worst LEDs per window"),
                    rrb.TimeSeriesView(origin="plots/sigma_mm", name="reported sigma"),
                    rrb.TimeSeriesView(origin="plots/error", name="error vs truth"),
                    rrb.TimeSeriesView(origin="plots/latency_ms", name="latency"),
                ),
                rrb.Tabs(
                    rrb.BarChartView(origin="bars/view_rms_whitened", name="RMS per view"),
                    rrb.BarChartView(origin="bars/view_gated", name="gated per view"),
                ),
                rrb.Tabs(
                    rrb.TextDocumentView(origin="review/summary", name="worst views and LEDs"),
                    rrb.TextLogView(origin="events", name="losses, re-initializations"),
                    rrb.DataframeView(
                        origin="review/worst_leds",
                        name="worst LEDs",
                        query=rrb.archetypes.DataframeQuery(timeline="rank"),
                    ),
                ),
                row_shares=[1.4, 1, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class TrackRecorder:
    """Logs a tracking run to a ``viz.recording.Recording``: ``start`` (the map, the head),
    ``observe`` (a ``run_tracker`` observer: what arrived since the last call), ``finish``
    (the trajectories, statistics, events and the text panel)."""

    def __init__(self, recording, max_poses: int = 2000) -> None:
        self.recording = recording
        self.rec = recording.rec
        self._n = 0  # sightings logged
        self._m = 0  # estimates logged
        self._events = 0
        self.max_poses = max_poses

    def start(self, leds_W: np.ndarray, head=None) -> None:
        import rerun as rr

        from hiball_graph.viz.recording import log_head, view_annotations

        rec = self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("world", view_annotations(), static=True)
        rec.log("world/leds", rr.Points3D(leds_W, radii=0.004, colors=[150, 150, 150]), static=True)
        if head is not None:
            log_head(rec, "world/head", head)
        for v in range(26):
            rec.log(
                f"plots/innovation/view_{v:02d}",
                rr.SeriesPoints(names=f"view {v:02d}", marker_sizes=1.5),
                static=True,
            )
        rec.log(
            "plots/gated",
            rr.SeriesPoints(names="gated", markers="cross", marker_sizes=3, colors=[255, 0, 0]),
            static=True,
        )

    def observe(self, run, final: bool = False) -> None:
        """Log the sightings and estimates of ``run`` not logged yet (a ``run_tracker``
        observer). The last ``REVISION_LAG`` sightings wait until the next call (or the end,
        ``final``): a tracker may still revise them (a burst uses them, a second test takes a
        gated one back)."""
        import rerun as rr

        rec = self.rec
        d = run.decisions
        n, m = len(run.t_sighting), len(run.t)
        if d is not None and not final:
            n = max(self._n, n - REVISION_LAG)
        if d is not None and n > self._n:
            sl = slice(self._n, n)
            t = d.t[sl]
            w = d.whitened[sl]
            view = d.view[sl]
            tested = np.isfinite(w)
            for v in np.unique(view[tested]):
                k = tested & (view == v)
                rec.send_columns(
                    f"plots/innovation/view_{v:02d}",
                    indexes=[rr.TimeColumn("time", duration=t[k])],
                    columns=rr.Scalars.columns(scalars=w[k]),
                )
            g = d.rejected[sl]
            if np.any(g):
                rec.send_columns(
                    "plots/gated",
                    indexes=[rr.TimeColumn("time", duration=t[g])],
                    columns=[
                        *rr.Scalars.columns(scalars=np.nan_to_num(w[g], nan=0.0)),
                        *rr.DynamicArchetype.columns(
                            archetype="Decision",
                            components={
                                "view": view[g].astype(np.int64),
                                "led_id": d.led_id[sl][g].astype(np.int64),
                                "chi2": d.d2[sl][g],
                                "reason": [
                                    d.record(self._n + int(i)).reason_text
                                    for i in np.flatnonzero(g)
                                ],
                            },
                        ),
                    ],
                )
            for e in d.events[self._events :]:
                rec.set_time("time", duration=e.t)
                rec.log(
                    "events",
                    rr.TextLog(
                        f"{e.kind}: {e.cause} (sighting {e.index})",
                        level="WARN" if e.kind in ("lost", "led_flagged") else "INFO",
                    ),
                )
            self._events = len(d.events)
            self._n = n
        if m > self._m:
            sl = slice(self._m, m)
            step = max(1, len(run.t) // self.max_poses) if self._m == 0 else 1
            idx = np.arange(self._m, m, step)
            time = [rr.TimeColumn("time", duration=run.t[idx])]
            rec.send_columns(
                "world/head",
                indexes=time,
                columns=rr.Transform3D.columns(translation=run.p[idx], mat3x3=run.R[idx]),
            )
            rec.send_columns(
                "world/head_sigma",
                indexes=time,
                columns=rr.Ellipsoids3D.columns(
                    centers=run.p[idx],
                    half_sizes=ELLIPSOID_SIGMAS
                    * ELLIPSOID_MAGNIFY
                    * np.nan_to_num(run.sigma_p[idx]),
                ),
            )
            time = [rr.TimeColumn("time", duration=run.t[sl])]
            for k, ax in enumerate("xyz"):
                rec.send_columns(
                    f"plots/sigma_mm/{ax}",
                    indexes=time,
                    columns=rr.Scalars.columns(scalars=1e3 * run.sigma_p[sl, k]),
                )
            self._m = m

    def finish(
        self,
        run,
        leds_W,
        truth_p=None,
        e_pos_m=None,
        e_rot_rad=None,
        gate_chi2: float = float("nan"),
    ) -> None:
        import rerun as rr

        from hiball_graph.head import N_VIEWS, VIEWS
        from hiball_graph.tracking.decisions import Reason
        from hiball_graph.viz.recording import markdown_table
        from hiball_graph.viz.scales import WHITENED_MAX, whitened_rgb

        self.observe(run, final=True)
        rec = self.rec
        if len(run.p):
            rec.log(
                "world/trajectory/estimated",
                rr.LineStrips3D([run.p], colors=[[60, 120, 255]], radii=0.001),
                static=True,
            )
        if truth_p is not None and len(truth_p):
            rec.log(
                "world/trajectory/true",
                rr.LineStrips3D([truth_p], colors=[[255, 160, 0]], radii=0.001),
                static=True,
            )
        if len(run.t_sighting):
            rec.send_columns(
                "plots/latency_ms",
                indexes=[rr.TimeColumn("time", duration=run.t_sighting)],
                columns=rr.Scalars.columns(scalars=run.latency_s * 1e3),
            )
        if e_pos_m is not None and len(run.t):
            idx = [rr.TimeColumn("time", duration=run.t)]
            rec.send_columns(
                "plots/error/pos_mm", indexes=idx, columns=rr.Scalars.columns(scalars=e_pos_m * 1e3)
            )
            rec.send_columns(
                "plots/error/rot_deg",
                indexes=idx,
                columns=rr.Scalars.columns(scalars=np.degrees(e_rot_rad)),
            )
        d = run.decisions
        if d is None:
            return
        # events in 3-D: at the last estimate before each
        ev_p = []
        track_ev = [e for e in d.events if e.kind in ("initialized", "reinitialized", "lost")]
        for e in track_ev:
            k = np.searchsorted(run.t, e.t, side="right") - 1
            ev_p.append(run.p[max(k, 0)] if len(run.p) else np.zeros(3))
        if track_ev:
            rec.log(
                "world/events",
                rr.Points3D(
                    np.array(ev_p),
                    radii=0.03,
                    colors=[[255, 0, 0] if e.kind == "lost" else [255, 160, 0] for e in track_ev],
                    labels=[f"{e.kind} at {e.t:.3f} s: {e.cause}" for e in track_ev],
                ),
                static=True,
            )
        led_ev = [e for e in d.events if e.led_id >= 0 and e.led_id < len(leds_W)]
        if led_ev:  # flagged (red), healed (green), re-estimated (blue), at the LED
            col = {"led_flagged": [255, 0, 0], "led_healed": [0, 200, 0]}
            rec.log(
                "world/led_events",
                rr.Points3D(
                    np.array([leds_W[e.led_id] for e in led_ev]),
                    radii=0.012,
                    colors=[col.get(e.kind, [0, 120, 255]) for e in led_ev],
                    labels=[f"{e.kind} at {e.t:.3f} s: {e.cause}" for e in led_ev],
                ),
                static=True,
            )
        # per view and per LED, over time and overall
        tw, cnt, gcnt, rms = d.windowed(d.view, N_VIEWS, WINDOW_S)
        time = [rr.TimeColumn("time", duration=tw)]
        for v in range(N_VIEWS):
            if cnt[:, v].any():
                ok = cnt[:, v] > 0
                rec.send_columns(
                    f"stats/view/rms_whitened/view_{v:02d}",
                    indexes=[rr.TimeColumn("time", duration=tw[ok])],
                    columns=rr.Scalars.columns(scalars=rms[ok, v]),
                )
        rec.send_columns(
            "stats/gated_fraction",
            indexes=time,
            columns=rr.Scalars.columns(scalars=gcnt.sum(1) / np.maximum(cnt.sum(1), 1)),
        )
        tested = d.tested
        w2 = np.where(tested & np.isfinite(d.d2[: d.n]), d.d2[: d.n], 0.0)
        n_leds = len(leds_W)
        led = d.led_id[: d.n].astype(np.int64)
        led_n = np.bincount(led[tested], minlength=n_leds)
        led_g = np.bincount(led[d.rejected], minlength=n_leds)
        led_f = np.bincount(led[d.reason[: d.n] == Reason.LED_FLAGGED], minlength=n_leds)
        with np.errstate(invalid="ignore", divide="ignore"):
            led_rms = np.where(
                led_n > 0,
                np.sqrt(np.bincount(led[tested], w2[tested], n_leds) / np.maximum(2 * led_n, 1)),
                np.nan,
            )
        view = d.view[: d.n].astype(np.int64)
        view_n = np.bincount(view[tested], minlength=N_VIEWS)
        view_g = np.bincount(view[d.rejected], minlength=N_VIEWS)
        with np.errstate(invalid="ignore", divide="ignore"):
            view_rms = np.where(
                view_n > 0,
                np.sqrt(np.bincount(view[tested], w2[tested], N_VIEWS) / np.maximum(2 * view_n, 1)),
                np.nan,
            )
        col = whitened_rgb(led_rms)
        col[led_n == 0] = 150
        rec.log(
            "world/leds",
            rr.Points3D(leds_W, radii=0.004, colors=col),
            rr.DynamicArchetype(
                "Led",
                components={
                    "led_id": np.arange(n_leds),
                    "n_tested": led_n,
                    "n_gated": led_g,
                    "n_flagged_not_used": led_f,
                    "rms_whitened": led_rms,
                },
            ),
            static=True,
        )
        rec.log("bars/view_rms_whitened", rr.BarChart(np.nan_to_num(view_rms)), static=True)
        rec.log("bars/view_gated", rr.BarChart(view_g.astype(float)), static=True)
        key = np.where(led_n >= 5, np.nan_to_num(led_rms, nan=-1.0), -1.0)
        worst = np.argsort(-key)[:N_WORST_LEDS]
        worst = worst[key[worst] >= 0]
        lw, lcnt, _, lrms = _led_windows(d, worst)
        for i, j in enumerate(worst):
            ok = lcnt[:, i] > 0
            if ok.any():
                rec.send_columns(
                    f"stats/led/led_{j:04d}",
                    indexes=[rr.TimeColumn("time", duration=lw[ok])],
                    columns=rr.Scalars.columns(scalars=lrms[ok, i]),
                )
        ranks = [rr.TimeColumn("rank", sequence=np.arange(1, len(worst) + 1))]
        rec.send_columns(
            "review/worst_leds",
            indexes=ranks,
            columns=rr.DynamicArchetype.columns(
                archetype="WorstLed",
                components={
                    "led_id": worst.astype(np.int64),
                    "rms_whitened": led_rms[worst],
                    "n_tested": led_n[worst],
                    "n_gated": led_g[worst],
                },
            ),
        )
        counts = d.counts()
        order = np.argsort(-np.nan_to_num(view_rms, nan=-1.0))
        text = [
            "# Tracking review",
            f"{d.n} sightings: " + ", ".join(f"{k} {v}" for k, v in counts.items()) + ".",
            "",
            "## Legend",
            f"- Innovation (`plots/innovation/view_VV`): whitened size sqrt(d2) of each *tested* "
            f"sighting (d2 = chi-square of the innovation, 2 dof; gate d2 <= {gate_chi2:.3g}). "
            "Sightings not tested (waiting for a start-up burst, or in the burst) are not "
            "plotted. Gated ones: red crosses (`plots/gated`, with view, LED, chi2, reason).",
            f"- Colours (LEDs: RMS of their sightings' innovation): fixed scale 0..{WHITENED_MAX:g}"
            " sigma (plasma); grey = never tested.",
            f"- Statistics per {WINDOW_S:g} s window: per view (`stats/view`), for the "
            f"{N_WORST_LEDS} worst LEDs (`stats/led`), the gated fraction.",
            f"- Head (`world/head`) and its {ELLIPSOID_SIGMAS:g}-sigma position ellipsoid "
            f"(`world/head_sigma`, W axes, drawn {ELLIPSOID_MAGNIFY:g} times larger) on the "
            "`time` timeline; trajectories estimated (blue) and true (orange, with truth).",
            "",
            f"## Events ({len(d.events)})",
            markdown_table(
                ["time s", "sighting", "event", "cause"],
                [[f"{e.t:.4f}", e.index, e.kind, e.cause] for e in d.events[:50]],
            ),
            "",
            "## Views (whitened RMS per axis of the tested sightings, worst first)",
            markdown_table(
                ["view", "lens -> sensor", "RMS sigma", "tested", "gated"],
                [
                    [
                        int(v),
                        f"{VIEWS[v][0]} -> {VIEWS[v][1]}",
                        float(view_rms[v]),
                        int(view_n[v]),
                        int(view_g[v]),
                    ]
                    for v in order[:10]
                ],
            ),
            "",
            f"## {len(worst)} worst LEDs (at least 5 tested sightings)",
            markdown_table(
                ["LED", "RMS sigma", "tested", "gated"],
                [[int(j), float(led_rms[j]), int(led_n[j]), int(led_g[j])] for j in worst],
            ),
        ]
        rec.log(
            "review/summary",
            rr.TextDocument("\n".join(text), media_type=rr.MediaType.MARKDOWN),
            static=True,
        )


def _led_windows(d, leds: np.ndarray):
    """Per window statistics of the sightings of ``leds`` only (columns in their order)."""
    sel = np.isin(d.led_id[: d.n], leds)
    group = np.full(d.n, len(leds), dtype=np.int64)
    pos = {int(j): i for i, j in enumerate(leds)}
    group[sel] = [pos[int(j)] for j in d.led_id[: d.n][sel]]
    tw, cnt, g, rms = d.windowed(group, len(leds) + 1, WINDOW_S)
    return tw, cnt[:, :-1], g[:, :-1], rms[:, :-1]

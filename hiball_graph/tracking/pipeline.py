"""Build a tracker by name, run it over a stream, summarize the run (throughput, latency, memory,
errors vs truth).

Used by ``hiball track`` (``track_stream``: one call, a ``TrackReport``) and
``tools/bench_tracking.py``. ``summarize_run`` compares with a truth trajectory only when the
caller gives one (reports may compare; estimators never read truth). Errors exclude the first
``settle_s`` seconds after the first estimate (initial convergence).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hiball_graph.head import HeadModel
from hiball_graph.tracking.common import LedMap, iter_sightings
from hiball_graph.tracking.diagnosis import diagnose
from hiball_graph.tracking.evaluate import TruthTrajectory, error_stats, latency_stats, pose_errors
from hiball_graph.tracking.isam2 import Isam2Options, Isam2Tracker
from hiball_graph.tracking.runner import TrackRun, run_tracker
from hiball_graph.tracking.scaat import ScaatOptions, ScaatTracker

__all__ = [
    "METHODS",
    "TrackReport",
    "make_tracker",
    "summarize_run",
    "track_stream",
    "tracker_options",
]

METHODS = ("isam2", "scaat")


def make_tracker(method: str, model: HeadModel, leds: LedMap, **options):
    """A fresh tracker: 'isam2' (``Isam2Options``) or 'scaat' (``ScaatOptions``)."""
    if method == "isam2":
        return Isam2Tracker(model, leds, Isam2Options(**options))
    if method == "scaat":
        return ScaatTracker(model, leds, ScaatOptions(**options))
    raise ValueError(f"unknown tracking method {method!r} (one of: {', '.join(METHODS)})")


def summarize_run(
    run: TrackRun, duration_s: float, truth: TruthTrajectory | None = None, settle_s: float = 0.5
) -> tuple[dict, tuple | None]:
    """(JSON-able summary, (e_pos_m, e_rot_rad) per estimate or None without truth)."""
    out = {
        "sightings": len(run.latency_s),
        "estimates": len(run.t),
        "wall_s": run.wall_s,
        "throughput_sightings_per_s": run.throughput,
        "real_time_factor": (duration_s / run.wall_s) if run.wall_s > 0 else float("nan"),
        "latency": latency_stats(run.latency_s),
        "memory_mb": {
            "start": float(run.memory_mb[0]),
            "end": float(run.memory_mb[-1]),
            "max": float(run.memory_mb.max()),
        },
    }
    errors = None
    if truth is not None and len(run.t):
        lo, hi = truth.t[0], truth.t[-1]
        inside = (run.t >= lo) & (run.t <= hi)
        ep, er = pose_errors(truth, run.t[inside], run.R[inside], run.p[inside])
        keep = run.t[inside] >= run.t[0] + settle_s
        out["errors_vs_truth"] = {
            "settle_s": settle_s,
            **error_stats(ep[keep], er[keep]).to_dict(),
        }
        e_pos = run.t * float("nan")
        e_rot = run.t * float("nan")
        e_pos[inside], e_rot[inside] = ep, er
        errors = (e_pos, e_rot)
    return out, errors


def tracker_options(
    method: str,
    q_v: float,
    q_omega: float,
    sightings_per_state: int = 0,
    lag_s: float = 0.05,
    refine_map: bool = False,
    relinearize: bool = False,
    autocalibrate: bool = False,
    motion_model: str = "cv",
) -> dict:
    """The options of ``make_tracker(method, ...)`` from the command's settings. The map
    refinement (re-estimation of flagged and suspect LEDs) is ``refine_map`` for iSAM2 and
    ``autocalibrate`` for SCAAT; either flag turns it on for either method. ``motion_model``
    (iSAM2 only): "cv" or "ca"; ``sightings_per_state`` 0: the motion model's (``Isam2Options``)."""
    opts: dict = {"q_v": q_v, "q_omega": q_omega}
    if method == "isam2":
        opts.update(sightings_per_state=sightings_per_state, lag_s=lag_s)
        opts.update(motion_model=motion_model)
        if refine_map:
            opts.update(refine_map=True)
        if relinearize:
            opts.update(relinearize=True)
    else:
        if refine_map or autocalibrate:  # SCAAT's form of the map refinement
            opts.update(autocalibrate=True)
    return opts


@dataclass(frozen=True)
class TrackReport:
    """A tracked stream: the tracker (its summary, map changes, refined map), the run (estimates,
    latencies), the JSON-ready ``summary`` (``summary.json``), the errors (e_pos_m, e_rot_rad)
    per estimate and the true positions at the estimate times (None without truth)."""

    method: str
    tracker: object
    run: TrackRun
    summary: dict
    errors: tuple[np.ndarray, np.ndarray] | None
    truth_positions: np.ndarray | None

    def lines(self) -> list[str]:
        """The printed summary (ms, MB, mm, degrees)."""
        s, run = self.summary, self.run
        lat = s["latency"]
        out = [
            f"{self.method}: {s['sightings']} sightings in {run.wall_s:.1f} s = "
            f"{run.throughput:.0f} sightings/s (real-time x{s['real_time_factor']:.2f}); "
            f"latency p50 {lat['p50_ms']:.3f} / p99 {lat['p99_ms']:.3f} / max "
            f"{lat['max_ms']:.2f} ms; memory {s['memory_mb']['start']:.0f} -> "
            f"{s['memory_mb']['end']:.0f} MB"
        ]
        ts = s["tracker"]
        out.append(
            f"accepted {ts['accepted']}, gated {ts['gated']}, initializations {ts['initializations']}"
        )
        e = s.get("errors_vs_truth")
        if e and math.isfinite(e["rms_pos_mm"]):
            out.append(
                f"vs truth: position RMS {e['rms_pos_mm']:.3f} mm (max {e['max_pos_mm']:.3f}), "
                f"orientation RMS {e['rms_rot_deg']:.4f} deg (max {e['max_rot_deg']:.4f})"
            )
        elif s.get("truth") is not None:
            out.append("vs truth: no estimate after the settling time to compare")
        d = s.get("diagnosis")
        if d:
            out.append(
                f"rejected {100 * d['rejected_share']:.2f} % of {d['tested']} tested; median "
                f"whitened innovation {d['median_whitened']:.3f} (expected "
                f"{d['expected_median_whitened']:.3f}); {d['losses']} losses, "
                f"{d['no_track_s']:.3f} s without a confirmed track; "
                f"{len(d['leds_flagged'])} LEDs flagged"
            )
            out += [f"why: {f}" for f in d["findings"]]
        return out

    @property
    def usable(self) -> bool:
        return bool(self.summary["tracker"]["usable"])

    @property
    def gate(self) -> float:
        """The tracker's chi-square gate (NaN if it has none)."""
        return float(getattr(self.tracker.options, "gate_chi2", float("nan")))


def track_stream(
    method: str,
    model: HeadModel,
    leds: LedMap,
    table: dict,
    options: dict,
    truth: TruthTrajectory | None = None,
    names: dict | None = None,
    bars: bool = False,
    input_warnings: list[dict] | None = None,
    progress: Callable[[str], None] | None = None,
    observer: Callable | None = None,
) -> TrackReport:
    """Run ``method`` (``make_tracker(method, model, leds, **options)``) over a
    ``trajectory_sightings`` table's columns (t, led_id, view, u, v, sigma), recording every
    sighting's decision (``tracking.decisions``), and summarize it; ``names`` (dataset,
    ceiling, head, truth) go into the summary as given, with the inputs' plausibility
    warnings; ``bars``: a progress bar; ``progress``: a line at the start; ``observer``: see
    ``runner.run_tracker`` (e.g. a live viewer)."""
    if len(table["led_id"]) and int(table["led_id"].max()) >= len(leds.positions):
        raise ValueError(
            f"{(names or {}).get('ceiling', 'map')}: the map has {len(leds.positions)} LEDs but "
            f"the dataset sights LED {int(table['led_id'].max())}"
        )
    tracker = make_tracker(method, model, leds, **options)
    uv = np.column_stack([table["u"], table["v"]])
    if progress:
        progress(f"track: {(names or {}).get('dataset', '')}: {len(uv)} sightings, method {method}")
    run = run_tracker(
        tracker,
        iter_sightings(table["t"], table["led_id"], table["view"], uv, table["sigma"]),
        progress=bars,
        total=len(uv),
        decisions=True,
        observer=observer,
    )
    duration = float(table["t"][-1] - table["t"][0]) if len(uv) else 0.0
    stats, errors = summarize_run(run, duration, truth)
    summary = {
        "method": method,
        **(names or {}),
        "options": options,
        "tracker": dict(tracker.summary().__dict__),
        "input_warnings": list(input_warnings or []),
        **stats,
        "decisions": {
            **run.decisions.counts(),
            "events": [e.__dict__ for e in run.decisions.events],
        },
    }
    diag = diagnose(run.decisions, float(table["t"][-1]) if len(uv) else 0.0)
    summary["diagnosis"] = diag
    summary["led_health"] = {
        "flagged_now": [int(j) for j in np.flatnonzero(tracker.health.counts()["flagged"])],
        "flags": [e.__dict__ for e in run.decisions.events if e.kind == "led_flagged"],
    }
    if diag["map_does_not_fit"]:
        summary["tracker"]["usable"] = False
        summary["tracker"]["message"] = next(
            f for f in diag["findings"] if f.startswith("the map does not fit")
        )
    if options.get("refine_map") or options.get("autocalibrate"):
        changes = tracker.map_changes
        done = [c for c in changes if c.kind == "reestimated"]
        summary["map_refinement"] = {
            "changes": len(changes),
            "leds_reestimated": len(done),
            "leds_unfinished": len(changes) - len(done),
            "max_move_mm": max(
                (float(np.linalg.norm(c.delta)) * 1e3 for c in changes), default=0.0
            ),
        }
    truth_p = truth.at(run.t)[1] if truth is not None and len(run.t) else None
    return TrackReport(method, tracker, run, summary, errors, truth_p)

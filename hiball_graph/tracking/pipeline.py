"""Build a tracker by name and summarize a run (throughput, latency, memory, errors vs truth).

Used by ``hiball track`` and ``tools/bench_tracking.py``. ``summarize_run`` compares with a truth
trajectory only when the caller gives one (reports may compare; estimators never read truth).
Errors exclude the first ``settle_s`` seconds after the first estimate (initial convergence).
"""

from __future__ import annotations

from hiball_graph.head import HeadModel
from hiball_graph.tracking.common import LedMap
from hiball_graph.tracking.evaluate import TruthTrajectory, error_stats, latency_stats, pose_errors
from hiball_graph.tracking.isam2 import Isam2Options, Isam2Tracker
from hiball_graph.tracking.runner import TrackRun
from hiball_graph.tracking.scaat import ScaatOptions, ScaatTracker

__all__ = ["METHODS", "make_tracker", "summarize_run"]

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

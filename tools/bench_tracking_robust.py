"""Robustness benchmark of both trackers: start-up with reflections, agile motion, hand-held
motion, moved LEDs (with and without map refinement).

    taskset -c 0 .venv/bin/python tools/bench_tracking_robust.py --case startup --seeds 101-120
    taskset -c 0 .venv/bin/python tools/bench_tracking_robust.py --case agile --seeds 201-204
    ... --case handheld | moved | moved-refine   [--generator sinusoid|jerk] [--duration S]

Streams come from ``simulate.trajectory`` with conditions the trackers were not tuned on: pick
report seeds apart from the tuning seeds (docs/tracking.md names both), and ``--generator jerk``
uses the second, differently built motion generator (``simulate.jerk_motion``) so the figures do
not depend on the simulator the process noise was tuned on. Every case runs SCAAT and iSAM2 on
the same stream, in this process, one after the other (CPU = thread time; the machine may be
shared: compare the two columns of one run, not runs).

Figures (position errors in W against the truth; "sigma" the tracker's reported 1-sigma per axis):
- ``startup`` (3 % reflections, 2 of them in the first burst; ``--duration`` 3 s): per seed the
  time the track is declared tracking, the worst error norm within 1 s of it (target <= 1 mm),
  and the number of estimates declared tracking whose error norm exceeds 3 times the norm of the
  reported sigma (target: none);
- ``agile`` (2.5 m/s, 5 pi rad/s) and ``handheld`` (1 m/s, pi rad/s): losses, RMS and max
  position error after 0.5 s, orientation RMS, the share of estimates with
  sum_k (e_k / sigma_k)^2 <= 9 (inside the 3-sigma ellipsoid of the diagonal covariance: 97.1 %
  for an honest Gaussian; target 95-99.5 %) and per axis |e_k| <= 3 sigma_k (99.73 %);
- ``moved`` / ``moved-refine`` (20 LEDs moved 5 mm after the map was made): per moved LED the
  delay from its first sighting to its flag, the same counting only the time over the LED
  (intervals between its sightings of at most 0.5 s; target <= 10 s), the sightings it took,
  the other LEDs flagged (target: none); with refinement (``moved-refine``) the distance of each moved LED from its new place at
  the end (target <= 0.5 mm within 60 s), the honesty of their refined sigma (mean of
  sum_k (e_k / sigma_k)^2, 3 if honest; share inside 3 sigma), the LEDs still unfinished at the
  end, and the CPU throughput (target >= 2,000 sightings/s). ``scaat:joint_leds=0`` runs SCAAT's
  earlier refinement (each LED updated alone, its correlation with the pose dropped) side by side.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

CASES = ("startup", "agile", "handheld", "moved", "moved-refine")


def _seeds(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def case_options(case: str, seed: int, duration: float, generator: str):
    from hiball_graph.simulate.trajectory import TrajectoryOptions

    motion = "jerk" if generator == "jerk" else "handheld"
    kw: dict = {"duration_s": duration, "seed": seed}
    if case == "startup":
        kw.update(reflections=0.03, reflections_first_burst=2)
    elif case == "agile":
        kw.update(max_speed_mps=2.5 / 0.98, max_rate_rad_s=5 * math.pi / 0.98)
        motion = "jerk" if generator == "jerk" else "agile"
    elif case in ("moved", "moved-refine"):
        kw.update(moved_leds=20, moved_displacement_m=0.005)
    if motion != "handheld":  # (left out otherwise: an older simulator runs the plain cases)
        kw["motion"] = motion
    return TrajectoryOptions(**kw)


def method_options(method: str) -> tuple[str, dict]:
    """ "isam2-ca" / "isam2-cv" (iSAM2 with the constant-acceleration model or the
    constant-velocity one, its default) or "NAME:key=value,..." (tracker options, numbers as floats, "a/b"
    pairs, "adaptive.KEY" the adaptation's) -> (tracker name, options)."""
    name, _, spec = method.partition(":")
    opts: dict = {}
    if name in ("isam2-ca", "isam2-cv"):
        name, opts["motion_model"] = "isam2", name.removeprefix("isam2-")
    adaptive: dict = {}
    for item in filter(None, spec.split(",")):
        k, _, v = item.partition("=")
        try:  # numbers as floats, "a/b" as a pair of floats
            x: float | str | tuple = tuple(float(y) for y in v.split("/")) if "/" in v else float(v)
        except ValueError:
            x = v
        if k.startswith("adaptive."):  # the process-noise adaptation's settings
            adaptive[k.removeprefix("adaptive.")] = x
        else:
            opts[k] = x
    if adaptive:
        from hiball_graph.tracking.adaptive import AdaptiveOptions

        opts["adaptive"] = AdaptiveOptions(**adaptive)
    return name, opts


def run_case(case: str, seed: int, duration: float, generator: str, methods: list[str]) -> dict:
    from hiball_graph.simulate.trajectory import simulate_trajectory
    from hiball_graph.tracking.common import LedMap, iter_sightings
    from hiball_graph.tracking.evaluate import TruthTrajectory
    from hiball_graph.tracking.pipeline import make_tracker
    from hiball_graph.tracking.runner import run_tracker

    sim = simulate_trajectory(case_options(case, seed, duration, generator))
    R, p, v, w = sim.truth_samples()
    truth = TruthTrajectory(sim.truth_t, R, p, v)
    leds = LedMap(sim.reference_map, sim.reference_sigma)
    s = sim.stream
    out = {
        "seed": seed,
        "sightings": len(s),
        "peak_speed_mps": float(np.linalg.norm(v, axis=1).max()),
        "peak_rate_rad_s": float(np.linalg.norm(w, axis=1).max()),
        "reflections": int(np.sum(getattr(sim, "reflected", []))),
        "reflections_first_30": int(np.sum(getattr(sim, "reflected", [])[:30])),
    }
    for method in methods:
        name, opts = method_options(method)
        if case == "moved-refine":
            opts.update({"refine_map": True} if name == "isam2" else {"autocalibrate": True})
        tracker = make_tracker(name, sim.head_model, leds, **opts)
        c0 = time.thread_time()
        run = run_tracker(
            tracker, iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma), total=len(s)
        )
        cpu = time.thread_time() - c0
        r = {"cpu_s": cpu, "cpu_sightings_per_s": len(s) / cpu if cpu > 0 else float("nan")}
        r.update(_pose_figures(run, truth))
        summ = tracker.summary()
        r["initializations"] = summ.initializations
        r["losses"] = int(getattr(summ, "losses", max(summ.initializations - 1, 0)))
        if case in ("moved", "moved-refine"):
            r.update(_led_figures(tracker, sim, case == "moved-refine"))
        out[method] = r
    return out


def _pose_figures(run, truth) -> dict:
    """Errors of the estimates against the truth (module docstring)."""
    inside = (run.t >= truth.t[0]) & (run.t <= truth.t[-1])
    t, P, sig = run.t[inside], run.p[inside], run.sigma_p[inside]
    st = run.status[inside]
    Rt, pt = truth.at(t)
    from hiball_graph.geometry import angle_between_rotations

    e = P - pt
    en = np.linalg.norm(e, axis=1)
    er = angle_between_rotations(Rt, run.R[inside])
    trk = (st == "tracking") | (st == "init")  # (an older tracker's first estimates: "init")
    out: dict = {"estimates": len(t), "estimates_tracking": int(trk.sum())}
    if trk.any():
        t0 = t[trk][0]
        first = trk & (t <= t0 + 1.0)
        out["t_declared_s"] = float(t0)
        out["startup_max_err_mm"] = float(en[first].max() * 1e3)
        out["startup_err_at_declared_mm"] = float(en[trk][0] * 1e3)
        sn = np.linalg.norm(sig, axis=1)
        out["over_3sigma_norm"] = int(np.sum(trk & (en > 3 * sn)))
    late = trk & (t >= t[0] + 0.5) if len(t) else trk
    if late.any():
        z2 = np.sum((e[late] / sig[late]) ** 2, axis=1)
        out.update(
            rms_pos_mm=float(np.sqrt(np.mean(en[late] ** 2)) * 1e3),
            max_pos_mm=float(en[late].max() * 1e3),
            rms_rot_deg=float(np.degrees(np.sqrt(np.mean(er[late] ** 2)))),
            inside_3sigma_3d=float(np.mean(z2 <= 9.0)),
            inside_3sigma_axis=float(np.mean(np.abs(e[late]) <= 3 * sig[late])),
            n_late=int(late.sum()),
        )
    # time without an estimate (lost / initializing), beyond 20 ms gaps between estimates
    gaps = np.diff(np.concatenate([[truth.t[0]], run.t, [truth.t[-1]]]))
    out["no_output_s"] = float(np.sum(gaps[gaps > 0.02]))
    return out


def _led_figures(tracker, sim, refine: bool) -> dict:
    """Flag delays of the moved LEDs, false flags, and (refine) their final distance."""
    health = getattr(tracker, "health", None)
    s = sim.stream
    moved = [int(j) for j in sim.moved_leds]
    out: dict = {"moved": len(moved)}
    if health is None:
        out["flagging"] = "tracker has no LED health"
        return out
    flags = health.first_flag_times()  # {led: t}
    delays, in_view, counts, unseen = [], [], [], 0
    for j in moved:
        ts = s.t[s.led_id == j]
        if len(ts) == 0:
            unseen += 1
        if j not in flags or len(ts) == 0:
            continue
        before = ts[ts <= flags[j]]
        delays.append(flags[j] - ts[0])
        # time over the LED: intervals between its sightings, those over 0.5 s (out of view)
        # not counted
        gaps = np.diff(before)
        in_view.append(float(np.sum(gaps[gaps <= 0.5])))
        counts.append(len(before))
    out["moved_flagged"] = len(delays)
    out["moved_not_sighted"] = unseen
    out["flag_delay_max_s"] = float(max(delays)) if delays else math.nan
    out["flag_delay_in_view_max_s"] = float(max(in_view)) if in_view else math.nan
    out["flag_sightings_max"] = int(max(counts)) if counts else -1
    out["false_flags"] = len([j for j in flags if j not in moved])
    if refine:
        ref = tracker.refined_map()
        d = np.linalg.norm(ref.positions[moved] - sim.leds_true[moved], axis=1)
        out["moved_final_err_mm"] = [float(x * 1e3) for x in d]
        out["moved_final_err_max_mm"] = float(d.max() * 1e3)
        # honesty of the refined map's sigma: z2 = sum_k (e_k / sigma_k)^2 per moved LED (mean 3
        # and 97.1 % under 9, i.e. inside 3 sigma, for an honest Gaussian)
        z2 = np.sum(((ref.positions[moved] - sim.leds_true[moved]) / ref.sigma[moved]) ** 2, 1)
        out["moved_final_z2"] = [float(x) for x in z2]
        out["moved_final_z2_mean"] = float(z2.mean())
        out["moved_inside_3sigma"] = float(np.mean(z2 <= 9.0))
        out["moved_unfinished"] = sum(c.kind == "unfinished" for c in tracker.map_changes)
        others = np.setdiff1d(np.arange(len(sim.leds_true)), moved)
        dm = np.linalg.norm(ref.positions[others] - sim.reference_map[others], axis=1)
        out["others_moved_max_mm"] = float(dm.max() * 1e3)
    return out


def _print(case: str, rows: list[dict], methods: list[str]) -> None:
    keys = {
        "startup": [
            "t_declared_s",
            "startup_err_at_declared_mm",
            "startup_max_err_mm",
            "over_3sigma_norm",
            "losses",
        ],
        "agile": [
            "losses",
            "no_output_s",
            "rms_pos_mm",
            "max_pos_mm",
            "rms_rot_deg",
            "inside_3sigma_3d",
            "inside_3sigma_axis",
            "cpu_sightings_per_s",
        ],
        "moved": [
            "moved_flagged",
            "flag_delay_max_s",
            "flag_delay_in_view_max_s",
            "flag_sightings_max",
            "false_flags",
            "rms_pos_mm",
            "losses",
        ],
        "moved-refine": [
            "moved_flagged",
            "flag_delay_max_s",
            "false_flags",
            "moved_final_err_max_mm",
            "moved_final_z2_mean",
            "moved_inside_3sigma",
            "moved_unfinished",
            "others_moved_max_mm",
            "rms_pos_mm",
            "cpu_sightings_per_s",
        ],
    }.get(case)
    if keys is None:
        keys = ["losses", "rms_pos_mm", "max_pos_mm", "rms_rot_deg", "inside_3sigma_3d"]
        keys.append("cpu_sightings_per_s")
    w = 12
    print(f"\ncase {case}: one row per seed; columns per method ({' | '.join(methods)})")
    print(f"{'seed':>5s} " + " ".join(f"{k[:w]:>{w}s}" * 1 for k in keys for _ in methods))
    for r in rows:
        cells = []
        for k in keys:
            for m in methods:
                x = r.get(m, {}).get(k, float("nan"))
                cells.append(f"{x:>{w}.4g}" if isinstance(x, (int, float)) else f"{x!s:>{w}s}")
        print(f"{r['seed']:>5d} " + " ".join(cells))
    for m in methods:
        parts = []
        for k in keys:
            v = [r[m][k] for r in rows if isinstance(r[m].get(k), (int, float))]
            if v:
                worst = k.startswith(WORST_OF)
                agg = max(v) if worst else float(np.mean(v))
                parts.append(f"{k} {'max' if worst else 'mean'} {agg:.4g}")
        print(f"  {m}: " + ", ".join(parts))


# figures summarized by their worst value over the seeds (the others by their mean)
WORST_OF = ("max", "startup", "over", "flag", "false", "moved_final", "others", "losses", "no_")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=CASES, required=True)
    ap.add_argument("--seeds", default="101-104", help="e.g. 101-120 or 1,3,5")
    ap.add_argument("--duration", type=float, help="s (default: startup 3, moved 60, else 30)")
    ap.add_argument("--generator", choices=("sinusoid", "jerk"), default="sinusoid")
    ap.add_argument(
        "--methods",
        default="scaat,isam2",
        help="comma-separated (scaat, isam2, isam2-ca, isam2-cv), or ';'-separated with tracker options: "
        "'isam2;isam2-ca:q_jerk_v=50,q_jerk_omega=200'",
    )
    ap.add_argument("--json", help="write the figures to this JSON file")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    duration = args.duration or {"startup": 3.0, "moved": 60.0, "moved-refine": 60.0}.get(
        args.case, 30.0
    )
    methods = args.methods.split(";") if ";" in args.methods else args.methods.split(",")
    print(
        f"case {args.case}, generator {args.generator}, {duration:g} s, seeds {args.seeds}, pid "
        f"{os.getpid()} on CPUs {sorted(os.sched_getaffinity(0))}",
        flush=True,
    )
    rows = []
    for seed in _seeds(args.seeds):
        rows.append(run_case(args.case, seed, duration, args.generator, methods))
        print(f"  seed {seed} done", file=sys.stderr, flush=True)
    _print(args.case, rows, methods)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())

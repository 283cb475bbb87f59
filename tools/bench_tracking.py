"""Benchmark both trackers on the same simulated stream (the vendor targets of docs/system.md: tracking).

    taskset -c 0 .venv/bin/python tools/bench_tracking.py [--duration 60] [--rate 2000] [--seed 1]

Simulates one stream (truth first, then noise; ``hiball_graph.simulate.trajectory``), runs SCAAT
and iSAM2 on it in this process, one after the other, single-threaded, on the truth-noise
reference map (the true map + 0.05 mm independent noise per axis: the stream's
``reference_map``, not a calibrated map), and prints a side-by-side table:
- throughput (sightings/s) in wall time and in thread CPU time (targets: iSAM2 >= 2,000 and
  real-time factor >= 1, SCAAT >= 20,000). On a shared machine the wall figures include the time
  other processes held the core; the CPU figures are what a core of its own gives;
- latency per sighting p50/p95/p99/p99.9/max, wall and CPU (goal p99 <= 1 ms);
- resident memory (psutil) at the start and the end of the tracking loop (records are
  preallocated, so growth is the tracker's), and the smoother's variable count (bounded);
- RMS / max position (mm) and orientation (deg) errors vs truth after 0.5 s (target: iSAM2 at or
  below SCAAT). Every reported estimate for time t uses only sightings up to t.
Extras (``--extras``, separate runs on the same stream, after the table's): iSAM2's lagged
(smoothed) output, each state re-read just before it leaves the lag (uses sightings up to
``lag`` later: not an online figure; ``LaggedIsam2Tracker`` below, not a library option), and
iSAM2 with relinearization on and without the second gate test.
Paired check (always): SCAAT re-run untimed with an estimate at every sighting, its errors at
exactly iSAM2's estimate times next to iSAM2's. Each method's own RMS uses its own estimate
times (SCAAT every 4th processed sighting, iSAM2 every 4th accepted): that sampling alone moves
an RMS by up to ~0.2 %, more than the difference between the methods.
``--json PATH`` also writes the figures.
``--maps``: instead, the cost of the map: iSAM2 on maps that ``hiball calibrate`` produced for the
same world (thesis and planned designs) beside the reference map (``tools/bench_world.py``,
world seed ``--seed``, stream ``--duration``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections import deque

import numpy as np

from hiball_graph.keys import X as pose_key
from hiball_graph.tracking.isam2 import Isam2Options, Isam2Tracker


class LaggedIsam2Tracker(Isam2Tracker):
    """iSAM2 that also keeps each state's estimate just before it leaves the lag (a lagged,
    smoothed output using sightings up to ``lag_s`` after the state: not an online figure)."""

    def __init__(self, *args, **kwargs) -> None:
        self._window_states: deque = deque()  # (index, t) of the states in the window
        self._lagged: list[tuple] = []
        super().__init__(*args, **kwargs)

    def _add_state(self):
        t_prev = self.t_state if self.t_state > -math.inf else self.pending[0][0].t
        est = super()._add_state()
        if est is not None:  # read the states the next update will marginalize
            j, t_new = self.i, self.t_state
            self._window_states.append((j, t_new))
            horizon = t_new + max(t_new - t_prev, 1e-6) - self.options.lag_s
            while self._window_states and self._window_states[0][1] < horizon:
                k, t_k = self._window_states.popleft()
                try:
                    Xk = self.smoother.calculateEstimatePose3(pose_key(k))
                except (RuntimeError, IndexError):  # already marginalized
                    continue
                self._lagged.append((t_k, Xk.rotation().matrix(), Xk.translation()))
        return est

    def _lost(self, *args, **kwargs) -> None:
        super()._lost(*args, **kwargs)
        self._window_states.clear()

    def lagged_estimates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t (M,), R (M, 3, 3), p (M, 3)) of the lagged estimates."""
        if not self._lagged:
            return np.zeros(0), np.zeros((0, 3, 3)), np.zeros((0, 3))
        t, R, p = zip(*self._lagged)
        return np.array(t), np.array(R), np.array(p)


def _lat(ms: np.ndarray) -> dict:
    p50, p95, p99, p999 = np.percentile(ms, [50, 95, 99, 99.9])
    return {"p50": p50, "p95": p95, "p99": p99, "p99.9": p999, "max": float(ms.max())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=2000.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--q-v", type=float, default=0.03, help="(m/s)^2/s, both methods")
    ap.add_argument("--q-omega", type=float, default=0.05, help="(rad/s)^2/s, both methods")
    ap.add_argument("--sightings-per-state", type=int, default=4)
    ap.add_argument("--lag", type=float, default=0.05)
    ap.add_argument(
        "--extras", action="store_true", help="lagged output, relinearization on, no 2nd test"
    )
    ap.add_argument("--json", help="write the figures to this JSON file")
    ap.add_argument(
        "--maps",
        action="store_true",
        help="the cost of the map: tracking on calibrated maps of one world (tools/bench_world.py)",
    )
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if args.maps:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        import bench_world

        world = ["--world", str(args.seed), "--duration", str(args.duration)]
        return bench_world.main(world + (["--json", args.json] if args.json else []))

    from hiball_graph.simulate.trajectory import TrajectoryOptions, simulate_trajectory
    from hiball_graph.tracking.common import LedMap, iter_sightings
    from hiball_graph.tracking.evaluate import TruthTrajectory, error_stats, pose_errors
    from hiball_graph.tracking.pipeline import make_tracker, summarize_run
    from hiball_graph.tracking.runner import run_tracker

    print(
        f"simulating {args.duration:g} s at {args.rate:g} sightings/s (seed {args.seed}) ...",
        flush=True,
    )
    sim = simulate_trajectory(
        TrajectoryOptions(duration_s=args.duration, rate_hz=args.rate, seed=args.seed),
        progress=sys.stderr.isatty(),
    )
    R, p, v, _ = sim.truth_samples()
    truth = TruthTrajectory(sim.truth_t, R, p, v)
    leds = LedMap(sim.reference_map, sim.reference_sigma)
    s = sim.stream
    common = {"q_v": args.q_v, "q_omega": args.q_omega}
    isam = {**common, "sightings_per_state": args.sightings_per_state, "lag_s": args.lag}
    configs = {"scaat": ("scaat", common), "isam2": ("isam2", isam)}
    if args.extras:
        configs["isam2 lagged"] = ("isam2 lagged", isam)
        configs["isam2 relin."] = ("isam2", {**isam, "relinearize": True})
        configs["isam2 no regate"] = ("isam2", {**isam, "regate": False})
    res = {}
    runs = {}
    for name, (method, opts) in configs.items():
        print(f"running {name} ...", flush=True)
        if method == "isam2 lagged":
            tracker = LaggedIsam2Tracker(sim.head_model, leds, Isam2Options(**opts))
        else:
            tracker = make_tracker(method, sim.head_model, leds, **opts)
        run = run_tracker(
            tracker,
            iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma),
            progress=sys.stderr.isatty(),
            total=len(s),
            cpu_latency=True,
        )
        summ, _ = summarize_run(run, args.duration, truth)
        summ["tracker"] = dict(tracker.summary().__dict__)
        summ["cpu_throughput_sightings_per_s"] = run.cpu_throughput
        summ["wall_latency_ms"] = _lat(run.latency_s * 1e3)
        summ["cpu_latency_ms"] = _lat(run.cpu_latency_s * 1e3)
        summ["options"] = opts
        summ["memory_series_mb"] = {"at": run.memory_at.tolist(), "rss": run.memory_mb.tolist()}
        if name == "isam2 lagged":
            t, Rs, ps = tracker.lagged_estimates()
            keep = (t >= run.t[0] + 0.5) & (t <= truth.t[-1])
            ep, er = pose_errors(truth, t[keep], Rs[keep], ps[keep])
            summ["errors_vs_truth"] = {"settle_s": 0.5, **error_stats(ep, er).to_dict()}
        res[name] = summ
        runs[name] = run

    # Paired check: SCAAT's estimate at exactly the times iSAM2 reports (SCAAT re-run untimed
    # with one estimate per sighting; it is deterministic, so these are the same filter states).
    # The table's RMS are over each method's own estimate times (SCAAT: every 4th processed
    # sighting, iSAM2: every 4th accepted), which moves the RMS by ~0.1 % on its own.
    sc1 = run_tracker(
        make_tracker("scaat", sim.head_model, leds, **common, output_every=1),
        iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma),
    )
    paired = {}
    for name, run in runs.items():
        if not name.startswith("isam2") or name == "isam2 lagged":
            continue
        k = np.minimum(np.searchsorted(sc1.t, run.t), len(sc1.t) - 1)
        ok = (sc1.t[k] == run.t) & (run.t >= run.t[0] + 0.5) & (run.t <= truth.t[-1])
        a = error_stats(*pose_errors(truth, run.t[ok], sc1.R[k[ok]], sc1.p[k[ok]]))
        b = error_stats(*pose_errors(truth, run.t[ok], run.R[ok], run.p[ok]))
        paired[name] = {"n": int(ok.sum()), "scaat": a.to_dict(), "isam2": b.to_dict()}

    def f(fmt, *path):
        def get(r):
            x = r
            for k in path:
                x = x[k]
            return fmt.format(x)

        return get

    rows = [
        ("throughput wall (sightings/s)", f("{:.0f}", "throughput_sightings_per_s")),
        ("throughput CPU (sightings/s)", f("{:.0f}", "cpu_throughput_sightings_per_s")),
        ("real-time factor (wall)", f("{:.2f}", "real_time_factor")),
        *[
            (
                f"latency {q} wall / CPU (ms)",
                lambda r, q=q: "{:.3f} / {:.3f}".format(
                    r["wall_latency_ms"][q], r["cpu_latency_ms"][q]
                ),
            )
            for q in ("p50", "p95", "p99", "p99.9", "max")
        ],
        ("RSS loop start (MB)", f("{:.1f}", "memory_mb", "start")),
        ("RSS loop end (MB)", f("{:.1f}", "memory_mb", "end")),
        ("smoother variables (max)", lambda r: str(r["tracker"].get("max_window_variables", "-"))),
        ("RMS position (mm)", f("{:.5f}", "errors_vs_truth", "rms_pos_mm")),
        ("max position (mm)", f("{:.3f}", "errors_vs_truth", "max_pos_mm")),
        ("RMS orientation (deg)", f("{:.6f}", "errors_vs_truth", "rms_rot_deg")),
        ("max orientation (deg)", f("{:.4f}", "errors_vs_truth", "max_rot_deg")),
        ("estimates", f("{}", "errors_vs_truth", "n")),
        ("gated sightings", f("{}", "tracker", "gated")),
        ("initializations", f("{}", "tracker", "initializations")),
    ]
    names = list(res)
    w = 18
    print(
        f"\n{len(s)} sightings, {args.duration:g} s, seed {args.seed}, q_v {args.q_v:g}, "
        f"q_omega {args.q_omega:g}, pid {os.getpid()} on CPUs {sorted(os.sched_getaffinity(0))}"
    )
    print(f"{'':32s}" + "".join(f"{n:>{w}s}" for n in names))
    for label, get in rows:
        print(f"{label:32s}" + "".join(f"{get(res[n]):>{w}s}" for n in names))
    a, b = res["scaat"]["errors_vs_truth"], res["isam2"]["errors_vs_truth"]
    print(
        f"\niSAM2 RMS position {b['rms_pos_mm']:.5f} vs SCAAT {a['rms_pos_mm']:.5f} mm: "
        f"{'at or below' if b['rms_pos_mm'] <= a['rms_pos_mm'] else 'ABOVE'}; orientation "
        f"{b['rms_rot_deg']:.6f} vs {a['rms_rot_deg']:.6f} deg: "
        f"{'at or below' if b['rms_rot_deg'] <= a['rms_rot_deg'] else 'ABOVE'}"
    )
    print("\npaired (SCAAT at the same estimate times): RMS position mm, orientation deg")
    for name, d in paired.items():
        a, b = d["scaat"], d["isam2"]
        print(
            f"  {name:18s} n {d['n']}: SCAAT {a['rms_pos_mm']:.5f} / {a['rms_rot_deg']:.6f}, "
            f"iSAM2 {b['rms_pos_mm']:.5f} / {b['rms_rot_deg']:.6f}"
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({**res, "paired": paired}, fh, indent=2, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())

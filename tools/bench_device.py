"""Benchmark: the simulated controller feeding live tracking at 2,000 readings/s.

For each method (SCAAT, iSAM2) in one run, side by side: a simulated rig (``--device sim``;
hand-held motion of ``hiball simulate trajectory``, the head held still 3 s to acquire), its
controller in real time on the simulated USB bus, the closed-loop ``DeviceSource``, the tracker and
the OSC pose stream to a local UDP port, exactly as ``hiball track --device sim``. Measured over
``--seconds`` of device time after the acquisition:

- real-time factor: device time covered / wall time (>= 1: keeps up), and sightings per second;
- end-to-end latency from a frame's arrival on the host to its pose handed to the network (OSC
  ``sendto`` returned): p50, p90, p99, p99.9, max;
- tracker ``process`` time per sighting; CPU seconds of the whole process (the simulated
  controller runs in the same process and on the same core: its cost is included);
- resident memory every second (flat = the end minus the value 5 s into tracking);
- accuracy against the rig's truth (RMS position and orientation, after 0.5 s).

``--clock virtual`` instead runs the device as fast as the host reads: the factor is then the
capacity (how much faster than real time the whole chain, simulated device included, can go).
Run pinned to one core: ``taskset -c 0 python tools/bench_device.py``. The machine's load is
printed before and after: figures taken while other processes run are noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import time

import numpy as np

from hiball_graph.device.controller import Controller
from hiball_graph.device.usb import UsbTransport
from hiball_graph.geometry import so3_log
from hiball_graph.simulate.rig import motion_rig
from hiball_graph.tracking.common import LedMap
from hiball_graph.tracking.live import run_live
from hiball_graph.tracking.pipeline import make_tracker
from hiball_graph.tracking.publish import OscPoseStream
from hiball_graph.tracking.sources import DeviceSource


class _Poses:
    """Keeps (t, p, R) of every pose in preallocated arrays (allocated before the run)."""

    def __init__(self, n: int) -> None:
        self.t = np.full(n, np.nan)
        self.p = np.full((n, 3), np.nan)
        self.R = np.full((n, 3, 3), np.nan)
        self.k = 0

    def pose(self, seq, e, flags) -> None:
        if self.k < len(self.t):
            self.t[self.k], self.p[self.k], self.R[self.k] = e.t, e.p, e.R
            self.k += 1

    def gap(self, g) -> None:
        pass

    def close(self) -> None:
        pass


def run_one(method: str, seconds: float, seed: int, realtime: bool) -> dict:
    rig = motion_rig(seed, realtime=realtime)
    c = Controller(UsbTransport(rig.vid, rig.pid, backend=rig.backend))
    c.connect()
    pos, sig = rig.user_map
    leds = LedMap(pos, sig)
    tracker = make_tracker(method, rig.user_head, leds)
    src = DeviceSource(c, rig.user_head, leds, rig.layout)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    osc = OscPoseStream("127.0.0.1", rx.getsockname()[1])
    keep = _Poses(int(seconds * 600) + 1000)
    s = run_live(tracker, src, [osc, keep], [], duration_s=seconds)
    c.close()
    osc.close()
    rx.close()
    t, p, R = keep.t[: keep.k], keep.p[: keep.k], keep.R[: keep.k]
    if len(t) == 0:
        return {"failed": "no pose", **s.to_dict()}
    Rt, pt = rig.world.pose(t)
    ok = t > t[0] + 0.5
    e_pos = np.linalg.norm(p - pt, axis=1)[ok]
    e_rot = np.linalg.norm(so3_log(np.swapaxes(R, 1, 2) @ Rt), axis=1)[ok]
    d = s.to_dict()
    mem = d["memory_mb"]["every_1s"]
    acq = int(np.ceil(s.wall_s - s.tracking_wall_s))
    d["memory_mb"]["growth_after_5s"] = mem[-1] - mem[min(acq + 5, len(mem) - 1)]
    d["errors_vs_truth"] = {
        "rms_pos_mm": float(np.sqrt(np.mean(e_pos**2)) * 1e3),
        "max_pos_mm": float(e_pos.max() * 1e3),
        "rms_rot_deg": float(np.degrees(np.sqrt(np.mean(e_rot**2)))),
    }
    d["controller"] = dict(c.counters)
    d["source"] = dict(src.counters)
    d["osc"] = {"sent": osc.sent, "errors": osc.errors}
    return d


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--methods", default="scaat,isam2")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--clock", choices=("realtime", "virtual"), default="realtime")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args()
    env = {
        "cpus_allowed": sorted(os.sched_getaffinity(0)),
        "load_before": os.getloadavg(),
        "clock": args.clock,
        "seconds": args.seconds,
        "seed": args.seed,
    }
    results = {}
    for m in args.methods.split(","):
        t0 = time.perf_counter()
        results[m] = run_one(m, args.seconds, args.seed, args.clock == "realtime")
        results[m]["bench_wall_s"] = time.perf_counter() - t0
    env["load_after"] = os.getloadavg()
    print(f"cores {env['cpus_allowed']}, clock {args.clock}, load {env['load_before']} -> "
          f"{env['load_after']}")  # fmt: skip
    head = (f"{'method':7} {'sightings/s':>11} {'RTF':>5} {'lat p50':>8} {'p90':>7} {'p99':>7} "
            f"{'p99.9':>7} {'max':>7} {'proc p99':>8} {'CPU/wall':>8} {'mem MB':>12} "
            f"{'+after 5s':>9} {'RMS mm':>7} {'deg':>7} gaps")  # fmt: skip
    print(head)
    for m, d in results.items():
        if "failed" in d:
            print(f"{m:7} failed: {d['failed']} ({d['gaps_by_cause']})")
            continue
        lat, pr, mem, err = (
            d["latency_frame_to_pose"],
            d["tracker_process"],
            d["memory_mb"],
            d["errors_vs_truth"],
        )
        print(
            f"{m:7} {d['sightings_per_s']:11.0f} {d['real_time_factor']:5.2f} "
            f"{lat['p50_ms']:7.3f}m {lat['p90_ms']:6.3f}m {lat['p99_ms']:6.3f}m "
            f"{lat['p999_ms']:6.3f}m {lat['max_ms']:6.2f}m {pr['p99_ms']:7.3f}m "
            f"{d['cpu_s'] / d['wall_s']:8.2f} {mem['start']:5.0f}->{mem['end']:<5.0f} "
            f"{mem['growth_after_5s']:9.1f} {err['rms_pos_mm']:7.3f} {err['rms_rot_deg']:7.4f} "
            f"{d['gaps_by_cause']}"
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"environment": env, "results": results}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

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

Variants (``--variants``, side by side in one run, each a fresh rig of the same seed):

- ``scaat``, ``isam2``: the live loop as ``hiball track --device sim`` runs it (iSAM2 with its
  default constant-acceleration states); ``isam2-cv``: the same with the constant-velocity
  states (``--motion-model cv``);
- ``isam2-before``: iSAM2 in the loop as it was before the latency work (every pose sink before
  the latency is taken, the generic OSC encoder, no ``gc.freeze``, always 48 readings in
  flight): the baseline;
- ``isam2-noguard``: today's loop without the latency guard (always 48 readings in flight);
- ``isam2+predict``: ``--predict``: a predicted pose published the moment each read returns
  (the latest estimate extrapolated to the newest frame's time; it does not include the frames
  read), the tracker's estimate after it as usual. Both latencies and accuracies are reported.

``--repeat N`` runs the variants N times in turn (A B C D A B C D ...: the machine's load drifts
alike for all) and prints every run and each variant's median.

Besides the latency from the read's return (``arrival``), the latency from when the frame was
ready on the controller (``ready``: the device clock's lower envelope, docs/live_tracking.md) is
given: it includes the time frames wait unread while the host is busy.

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
from hiball_graph.osc import encode_message
from hiball_graph.simulate.rig import motion_rig
from hiball_graph.tracking.common import LedMap
from hiball_graph.tracking.live import FLAG_PREDICTED, run_live
from hiball_graph.tracking.pipeline import make_tracker
from hiball_graph.tracking.publish import POSE_ADDRESS, POSE_TYPES, OscPoseStream, quaternion
from hiball_graph.tracking.sources import DeviceSource, DeviceSourceOptions

NO_GUARD = {"max_unread_s": None}  # always 48 readings in flight
TRACKER_OPTIONS = {"isam2-cv": {"motion_model": "cv"}}  # the earlier constant-velocity states
VARIANTS = {  # name: (method, predict, before, DeviceSourceOptions overrides)
    "scaat": ("scaat", False, False, {}),
    "isam2-before": ("isam2", False, True, NO_GUARD),
    "isam2-noguard": ("isam2", False, False, NO_GUARD),
    "isam2": ("isam2", False, False, {}),
    "isam2-cv": ("isam2", False, False, {}),
    "isam2+predict": ("isam2", True, False, {}),
}


class _GenericOsc(OscPoseStream):
    """The pose stream with the generic OSC encoder (as before the latency work)."""

    def pose(self, seq, e, flags) -> None:
        q = quaternion(e.R)
        self._send(
            encode_message(
                POSE_ADDRESS,
                POSE_TYPES,
                seq & 0x7FFFFFFF,
                float(e.t),
                *(float(x) for x in e.p),
                *(float(x) for x in q),
                *(float(x) for x in e.sigma_p),
                *(float(x) for x in e.sigma_r),
                int(flags),
            )
        )


class _Poses:
    """Keeps (t, p, R) of every pose in preallocated arrays (allocated before the run): the
    tracker's, or (``predicted``) the predicted ones."""

    network = False

    def __init__(self, n: int, predicted: bool = False) -> None:
        self.t = np.full(n, np.nan)
        self.p = np.full((n, 3), np.nan)
        self.R = np.full((n, 3, 3), np.nan)
        self.k = 0
        self.predicted = predicted

    def pose(self, seq, e, flags) -> None:
        if bool(flags & FLAG_PREDICTED) != self.predicted:
            return
        if self.k < len(self.t):
            self.t[self.k], self.p[self.k], self.R[self.k] = e.t, e.p, e.R
            self.k += 1

    def gap(self, g) -> None:
        pass

    def close(self) -> None:
        pass


def _errors(rig, keep: _Poses) -> dict | None:
    t, p, R = keep.t[: keep.k], keep.p[: keep.k], keep.R[: keep.k]
    if len(t) == 0:
        return None
    Rt, pt = rig.world.pose(t)
    ok = t > t[0] + 0.5
    e_pos = np.linalg.norm(p - pt, axis=1)[ok]
    e_rot = np.linalg.norm(so3_log(np.swapaxes(R, 1, 2) @ Rt), axis=1)[ok]
    return {
        "rms_pos_mm": float(np.sqrt(np.mean(e_pos**2)) * 1e3),
        "max_pos_mm": float(e_pos.max() * 1e3),
        "rms_rot_deg": float(np.degrees(np.sqrt(np.mean(e_rot**2)))),
    }


def run_one(variant: str, seconds: float, seed: int, realtime: bool, hold_s: float = 3.0) -> dict:
    method, predict, before, source_options = VARIANTS[variant]
    rig = motion_rig(seed, realtime=realtime, hold_s=hold_s)
    c = Controller(UsbTransport(rig.vid, rig.pid, backend=rig.backend))
    c.connect()
    pos, sig = rig.reference_map  # the truth-reference map: a benchmark of the loop, not the map
    leds = LedMap(pos, sig)
    tracker = make_tracker(method, rig.user_head, leds, **TRACKER_OPTIONS.get(variant, {}))
    if not realtime:  # the guard measures wall-clock waits: meaningless on a virtual clock
        source_options = {**source_options, **NO_GUARD}
    src = DeviceSource(c, rig.user_head, leds, rig.layout, DeviceSourceOptions(**source_options))
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    osc = (_GenericOsc if before else OscPoseStream)("127.0.0.1", rx.getsockname()[1])
    keep = _Poses(int(seconds * 600) + 1000)
    keep_pred = _Poses(int(seconds * 2200) + 1000, predicted=True) if predict else None
    if before:  # every sink inside the latency, as before
        keep.network = True
    sinks = [osc, keep] + ([keep_pred] if keep_pred is not None else [])
    s = run_live(tracker, src, sinks, [], duration_s=seconds, predict=predict, freeze_gc=not before)
    c.close()
    osc.close()
    rx.close()
    err = _errors(rig, keep)
    if err is None:
        return {"failed": "no pose", **s.to_dict()}
    d = s.to_dict()
    mem = d["memory_mb"]["every_1s"]
    acq = int(np.ceil(s.wall_s - s.tracking_wall_s))
    d["memory_mb"]["growth_after_5s"] = mem[-1] - mem[min(acq + 5, len(mem) - 1)]
    d["errors_vs_truth"] = err
    if keep_pred is not None:
        d["errors_vs_truth_predicted"] = _errors(rig, keep_pred)
    d["controller"] = dict(c.counters)
    d["source"] = dict(src.counters)
    d["osc"] = {"sent": osc.sent, "errors": osc.errors}
    d["variant"] = {"method": method, "predict": predict, "before": before}
    return d


def _row(name: str, d: dict, realtime: bool) -> str:
    if "failed" in d:
        return f"{name:15} failed: {d['failed']} ({d['gaps_by_cause']})"
    lat, rd, parts, mem, err = (
        d["latency_frame_to_pose"],
        d["latency_ready_to_pose"],
        d["latency_parts"],
        d["memory_mb"],
        d["errors_vs_truth"],
    )
    pr = d["latency_frame_to_predicted"] if d["predicted_poses"] else None
    pe = d.get("errors_vs_truth_predicted")
    ready = f"{rd['p50_ms']:9.3f} {rd['p99_ms']:6.2f} " if realtime else f"{'-':>9} {'-':>6} "
    return (
        f"{name:15} {d['sightings_per_s']:7.0f} {d['real_time_factor']:4.2f} "
        f"{lat['p50_ms']:8.3f} {lat['p99_ms']:6.2f} {lat['p999_ms']:6.2f} "
        + ready
        + f"{parts['wait']['p99_ms']:8.2f} {parts['process']['p99_ms']:8.2f} "
        f"{parts['publish']['p99_ms']:7.3f} "
        + (f"{pr['p50_ms']:8.3f} {pr['p99_ms']:6.2f} " if pr else f"{'-':>8} {'-':>6} ")
        + f"{d['cpu_s'] / d['wall_s']:4.2f} {mem['start']:4.0f}->{mem['end']:<4.0f} "
        f"{mem['growth_after_5s']:4.1f} {err['rms_pos_mm']:6.3f} "
        + (f"{pe['rms_pos_mm']:7.3f}" if pe else f"{'-':>7}")
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", "--duration", type=float, default=60.0)
    ap.add_argument(
        "--variants", "--methods", default="scaat,isam2-before,isam2-noguard,isam2,isam2+predict"
    )
    ap.add_argument("--repeat", type=int, default=1, help="run the variants this many times")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--hold", type=float, default=3.0, help="s the head is held still at start")
    ap.add_argument("--clock", choices=("realtime", "virtual"), default="realtime")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args()
    realtime = args.clock == "realtime"
    variants = args.variants.split(",")
    for m in variants:
        if m not in VARIANTS:
            raise SystemExit(f"--variants: unknown {m!r} (one of {', '.join(VARIANTS)})")
    env = {
        "cpus_allowed": sorted(os.sched_getaffinity(0)),
        "load_before": os.getloadavg(),
        "clock": args.clock,
        "seconds": args.seconds,
        "seed": args.seed,
    }
    results: dict[str, list] = {m: [] for m in variants}
    for _ in range(args.repeat):
        for m in variants:
            t0 = time.perf_counter()
            d = run_one(m, args.seconds, args.seed, realtime, args.hold)
            d["bench_wall_s"] = time.perf_counter() - t0
            d["load_after"] = os.getloadavg()
            results[m].append(d)
    env["load_after"] = os.getloadavg()
    print(f"cores {env['cpus_allowed']}, clock {args.clock}, load {env['load_before']} -> "
          f"{env['load_after']}")  # fmt: skip
    head = (f"{'variant':15} {'sight/s':>7} {'RTF':>4} {'pose p50':>8} {'p99':>6} {'p99.9':>6} "
            f"{'ready p50':>9} {'p99':>6} {'wait p99':>8} {'proc p99':>8} {'pub p99':>7} "
            f"{'pred p50':>8} {'p99':>6} {'CPU':>4} {'mem MB':>9} {'+5s':>4} {'RMS mm':>6} "
            f"{'pred mm':>7}")  # fmt: skip
    print(head)
    for k in range(args.repeat):
        for m in variants:
            print(_row(f"{m} #{k + 1}" if args.repeat > 1 else m, results[m][k], realtime))
    if args.repeat > 1:
        print("medians over the runs (ms): pose p50 / p99, ready p50 / p99, predicted p50 / p99")
        for m in variants:
            ok = [d for d in results[m] if "failed" not in d]
            if not ok:
                print(f"  {m:15} every run failed")
                continue

            def med(key, q, ok=ok):
                v = [d[key][q] for d in ok if d[key].get("n")]
                return float(np.median(v)) if v else float("nan")

            print(
                f"  {m:15} {med('latency_frame_to_pose', 'p50_ms'):6.3f} / "
                f"{med('latency_frame_to_pose', 'p99_ms'):6.2f}   "
                f"{med('latency_ready_to_pose', 'p50_ms'):6.3f} / "
                f"{med('latency_ready_to_pose', 'p99_ms'):6.2f}   "
                f"{med('latency_frame_to_predicted', 'p50_ms'):6.3f} / "
                f"{med('latency_frame_to_predicted', 'p99_ms'):6.2f}   ({len(ok)} runs)"
            )
    print("latencies in ms: pose = frame read -> the tracker's pose handed to the network; "
          "ready = frame ready on the controller -> same; pred = frame read -> its predicted "
          "pose (--predict)")  # fmt: skip
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"environment": env, "results": results}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The live tracking loop: sightings from a source, a tracker, poses out as they are made.

A ``SightingSource`` yields ``LiveSighting`` (a sighting, the host time its frame arrived, and
its raw reading when there is one) and ``Gap`` records in time order; a live device
(``tracking.sources.DeviceSource``) also takes the tracker's estimates back (``feedback``) to
choose the next LEDs. The same loop runs a device, a recording replayed at its own pace or as
fast as possible (``ReplaySource``): only the source differs.

For each sighting: ``tracker.process``; if it returns a pose, the network sinks (``network =
True``: the stream to applications) publish it first and the end-to-end latency is taken then:
from the arrival of the frame that completed the pose to the pose having been handed to the
network; the other pose sinks (a file, the viewer, the status line) and the sighting sinks (a
recorder) come after, outside the latency. Gaps go to every sink. The latency is split into its
parts: ``wait`` (arrival to the start of ``process``: the frames before it in the same read,
and the source's own work on them), ``process`` (the tracker) and ``publish`` (the network
sinks). A device source also says when each frame was ready on the controller (``ready_s``,
from the device clock: see ``tracking.sources``), so the latency is also given from there
(``latency_ready_to_pose``: it includes the time frames waited unread while the host was busy).

With ``predict`` (device sources, which announce every read with a ``FramesRead``), a pose is
also published the moment each read returns, before the tracker has seen its frames: the latest
estimate extrapolated at constant velocity (and constant body rate) to the time of the read's
newest frame, flagged ``FLAG_PREDICTED``, with the estimate's 1-sigma (not grown: the
extrapolation spans a few ms). It carries no information from the frames just read; the
tracker's own estimate follows as usual when its update is done. The latency of these poses
(read returned -> predicted pose handed to the network) is ``latency_frame_to_predicted``;
``latency_frame_to_pose`` stays that of the tracker's.

Memory is sampled every second. Everything kept per sighting is a fixed-size histogram, so a run
of any length holds constant memory. The objects alive when the loop starts (the map, the
tracker, the source's tables) are frozen out of Python's cyclic garbage collector for the run
(``gc.freeze``, undone at the end): its full collections, which traverse them, took ~20 ms each
in the middle of a stream; the young generations are collected as usual.
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np
import psutil

from hiball_graph.device.controller import Gap
from hiball_graph.tracking.common import PoseEstimate, Sighting

__all__ = [
    "FLAG_AFTER_GAP",
    "FLAG_INIT",
    "FLAG_PREDICTED",
    "FramesRead",
    "LatencyHistogram",
    "LiveSighting",
    "LiveSummary",
    "PoseSink",
    "SightingSink",
    "SightingSource",
    "run_live",
]


class LiveSighting(NamedTuple):
    """A sighting with the host time (perf_counter s) its frame arrived, and its raw reading:
    a FRAME_DTYPE record (with the device packet number in ``seq``) or None."""

    sighting: Sighting
    arrival_s: float
    raw: object = None
    seq: int = -1
    ready_s: float = math.nan  # host time the frame was ready on the controller (estimate)


class FramesRead(NamedTuple):
    """Announces the frames of one read, before their sightings follow: device times (s),
    the host time the read returned, and the estimated host times each frame was ready."""

    t: tuple
    arrival_s: float
    ready_s: tuple


class SightingSource(Protocol):
    def events(self) -> Iterator[LiveSighting | Gap | FramesRead]: ...

    def feedback(self, estimate: PoseEstimate) -> None: ...

    def stop(self) -> None: ...


class PoseSink(Protocol):
    def pose(self, seq: int, estimate: PoseEstimate, flags: int) -> None: ...

    def gap(self, gap: Gap) -> None: ...

    def close(self) -> None: ...


class SightingSink(Protocol):
    def sighting(self, s: LiveSighting) -> None: ...

    def gap(self, gap: Gap) -> None: ...

    def close(self) -> None: ...


class LatencyHistogram:
    """Latencies in 1 us bins up to ``max_s`` (beyond: the last bin); exact to 1 us."""

    def __init__(self, max_s: float = 0.2) -> None:
        self.counts = np.zeros(int(max_s * 1e6) + 1, dtype=np.int64)
        self.max_seen = 0.0
        self.n = 0

    def add(self, seconds: float) -> None:
        k = int(seconds * 1e6)
        self.counts[min(max(k, 0), len(self.counts) - 1)] += 1
        self.n += 1
        if seconds > self.max_seen:
            self.max_seen = seconds

    def quantile(self, q: float) -> float:
        if self.n == 0:
            return float("nan")
        c = np.cumsum(self.counts)
        return float(np.searchsorted(c, q * self.n)) * 1e-6

    def stats_ms(self) -> dict:
        return {
            "n": self.n,
            "p50_ms": self.quantile(0.5) * 1e3,
            "p90_ms": self.quantile(0.9) * 1e3,
            "p99_ms": self.quantile(0.99) * 1e3,
            "p999_ms": self.quantile(0.999) * 1e3,
            "max_ms": self.max_seen * 1e3,
        }


#: status flags of a published pose
FLAG_INIT = 1  # the tracker is (re)initializing: first estimates after a start or a loss
FLAG_AFTER_GAP = 2  # the first pose after a gap in the sightings
FLAG_PREDICTED = 4  # extrapolated from the latest estimate to a frame just read (``predict``)


def extrapolate(e: PoseEstimate, t: float) -> PoseEstimate:
    """The estimate ``e`` carried to time t at constant velocity and body rate (same 1-sigma):
    R(t) = R Exp(omega dt), p(t) = p + v dt (Rodrigues in plain Python: one 3-vector)."""
    dt = t - e.t
    wx, wy, wz = (float(w) * dt for w in e.omega)
    th2 = wx * wx + wy * wy + wz * wz
    if th2 < 1e-12:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    # Exp(w) = I + a [w]x + b [w]x^2
    E = np.array(
        [
            [1.0 - b * (wy * wy + wz * wz), -a * wz + b * wx * wy, a * wy + b * wx * wz],
            [a * wz + b * wx * wy, 1.0 - b * (wx * wx + wz * wz), -a * wx + b * wy * wz],
            [-a * wy + b * wx * wz, a * wx + b * wy * wz, 1.0 - b * (wx * wx + wy * wy)],
        ]
    )
    return e._replace(t=t, R=e.R @ E, p=e.p + np.asarray(e.v) * dt, status="predicted")


@dataclass
class LiveSummary:
    sightings: int = 0
    poses: int = 0
    gaps: int = 0
    lost: int = 0
    gaps_by_cause: dict = field(default_factory=dict)
    wall_s: float = 0.0
    tracking_wall_s: float = 0.0  # from the first sighting's arrival to the end
    cpu_s: float = 0.0
    t_first: float = float("nan")
    t_last: float = float("nan")
    predicted: int = 0
    latency: dict = field(default_factory=dict)
    latency_ready: dict = field(default_factory=dict)
    latency_predicted: dict = field(default_factory=dict)
    process: dict = field(default_factory=dict)
    wait: dict = field(default_factory=dict)  # of the sightings that completed a pose
    publish: dict = field(default_factory=dict)
    memory_mb: list = field(default_factory=list)

    @property
    def device_span_s(self) -> float:
        return self.t_last - self.t_first if self.sightings else 0.0

    @property
    def real_time_factor(self) -> float:
        """Device time covered per second of wall time while tracking (from the first
        sighting's arrival; the acquisition before it is excluded). >= 1: keeps up."""
        w = self.tracking_wall_s
        return self.device_span_s / w if w > 0 else float("nan")

    def to_dict(self) -> dict:
        mem = np.array(self.memory_mb) if self.memory_mb else np.zeros(1)
        return {
            "sightings": self.sightings,
            "poses": self.poses,
            "gaps": self.gaps,
            "frames_lost": self.lost,
            "gaps_by_cause": self.gaps_by_cause,
            "wall_s": self.wall_s,
            "tracking_wall_s": self.tracking_wall_s,
            "cpu_s": self.cpu_s,
            "device_span_s": self.device_span_s,
            "sightings_per_s": self.sightings / self.tracking_wall_s
            if self.tracking_wall_s > 0
            else None,
            "real_time_factor": self.real_time_factor,
            "latency_frame_to_pose": self.latency,
            "latency_ready_to_pose": self.latency_ready,
            "predicted_poses": self.predicted,
            "latency_frame_to_predicted": self.latency_predicted,
            "tracker_process": self.process,
            "latency_parts": {"wait": self.wait, "process": self.process, "publish": self.publish},
            "memory_mb": {
                "start": float(mem[0]),
                "end": float(mem[-1]),
                "max": float(mem.max()),
                "every_1s": [round(float(m), 1) for m in mem],
            },
        }


def run_live(
    tracker,
    source: SightingSource,
    pose_sinks: list = (),
    sighting_sinks: list = (),
    duration_s: float | None = None,
    clock=time.perf_counter,
    max_wait_s: float = 30.0,
    predict: bool = False,
    freeze_gc: bool = True,
) -> LiveSummary:
    """Run until the source ends, ``duration_s`` of device time has been covered (or, with no
    sightings coming, ``duration_s + max_wait_s`` of wall time has passed), or Ctrl-C (which
    ends the run cleanly: the summary is returned and the sinks closed by the caller).
    ``predict``: also publish a predicted pose for every frame read; ``freeze_gc``: keep the
    objects alive at the start out of the cyclic garbage collector (module docstring)."""
    out = LiveSummary()
    lat = LatencyHistogram()
    lat_ready = LatencyHistogram()
    lat_pred = LatencyHistogram()
    proc_hist = LatencyHistogram()
    wait_hist = LatencyHistogram()
    pub_hist = LatencyHistogram()
    network = [k for k in pose_sinks if getattr(k, "network", False)]
    others = [k for k in pose_sinks if not getattr(k, "network", False)]
    if not network:  # nothing goes to the network: the latency covers every sink
        network, others = others, []
    rss = psutil.Process().memory_info
    out.memory_mb.append(rss().rss / 2**20)
    next_mem = clock() + 1.0
    seq = 0
    flags_pending = 0
    process = tracker.process
    cpu0 = time.process_time()
    start = clock()
    first_arrival = None
    t_zero = math.nan  # device time of the first sighting: the duration counts from it
    last: PoseEstimate | None = None  # the latest tracking estimate (for predictions)
    t_predicted = -math.inf
    if freeze_gc:
        gc.collect()
        gc.freeze()
    try:
        for ev in source.events():
            if type(ev) is FramesRead:
                if not predict or last is None or not ev.t:
                    continue
                t = ev.t[-1]  # the newest frame of the read
                if t <= t_predicted or t - last.t > 0.1:
                    continue  # never twice for one time, never from a stale estimate
                pe = extrapolate(last, t)
                for sink in network:
                    sink.pose(seq, pe, FLAG_PREDICTED)
                lat_pred.add(clock() - ev.arrival_s)
                for sink in others:
                    sink.pose(seq, pe, FLAG_PREDICTED)
                seq += 1
                out.predicted += 1
                t_predicted = t
                continue
            if isinstance(ev, Gap):
                if duration_s is not None:
                    t = ev.t_end_s if math.isfinite(ev.t_end_s) else ev.t_start_s
                    if math.isfinite(t) and math.isfinite(t_zero) and t - t_zero >= duration_s:
                        break  # the duration has passed, in gaps (e.g. the head is lost)
                    if clock() - start > duration_s + max_wait_s:
                        break  # nothing but gaps for too long, without times
                out.gaps += 1
                out.lost += ev.lost
                out.gaps_by_cause[ev.cause] = out.gaps_by_cause.get(ev.cause, 0) + 1
                if ev.lost:
                    flags_pending |= FLAG_AFTER_GAP
                    last = None  # no prediction across a gap
                for sink in pose_sinks:
                    sink.gap(ev)
                for sink in sighting_sinks:
                    sink.gap(ev)
                continue
            s = ev.sighting
            t0 = clock()
            est = process(s)
            t1 = clock()
            proc_hist.add(t1 - t0)
            if est is not None:
                flags = flags_pending | (FLAG_INIT if est.status != "tracking" else 0)
                flags_pending = 0
                for sink in network:
                    sink.pose(seq, est, flags)
                t2 = clock()
                lat.add(t2 - ev.arrival_s)
                if ev.ready_s == ev.ready_s:  # not NaN
                    lat_ready.add(t2 - ev.ready_s)
                wait_hist.add(t0 - ev.arrival_s)
                pub_hist.add(t2 - t1)
                for sink in others:
                    sink.pose(seq, est, flags)
                seq += 1
                out.poses += 1
                last = est if est.status == "tracking" else None
                source.feedback(est)
            for sink in sighting_sinks:
                sink.sighting(ev)
            if out.sightings == 0:
                out.t_first = s.t
                first_arrival = ev.arrival_s
                t_zero = s.t
            out.t_last = s.t
            out.sightings += 1
            if t1 >= next_mem:
                out.memory_mb.append(rss().rss / 2**20)
                next_mem = t1 + 1.0
            if duration_s is not None and s.t - out.t_first >= duration_s:
                break
    except KeyboardInterrupt:
        pass
    finally:
        if freeze_gc:
            gc.unfreeze()
        source.stop()
        end = clock()
        out.wall_s = end - start
        out.tracking_wall_s = end - first_arrival if first_arrival is not None else 0.0
        out.cpu_s = time.process_time() - cpu0
        out.memory_mb.append(rss().rss / 2**20)
        out.latency = lat.stats_ms()
        out.latency_ready = lat_ready.stats_ms()
        out.latency_predicted = lat_pred.stats_ms()
        out.process = proc_hist.stats_ms()
        out.wait = wait_hist.stats_ms()
        out.publish = pub_hist.stats_ms()
    return out

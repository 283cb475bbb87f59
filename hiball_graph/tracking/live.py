"""The live tracking loop: sightings from a source, a tracker, poses out as they are made.

A ``SightingSource`` yields ``LiveSighting`` (a sighting, the host time its frame arrived, and
its raw reading when there is one) and ``Gap`` records in time order; a live device
(``tracking.sources.DeviceSource``) also takes the tracker's estimates back (``feedback``) to
choose the next LEDs. The same loop runs a device, a recording replayed at its own pace or as
fast as possible (``ReplaySource``): only the source differs.

For each sighting: ``tracker.process``; if it returns a pose, every pose sink publishes it (the
stream to applications first) and the end-to-end latency is taken then: from the arrival of the
frame that completed the pose to the pose having been handed to the network. Sighting sinks
(a recorder) come after. Gaps go to every sink. Memory is sampled every second. Everything kept
per sighting is a fixed-size histogram, so a run of any length holds constant memory.
"""

from __future__ import annotations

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


class SightingSource(Protocol):
    def events(self) -> Iterator[LiveSighting | Gap]: ...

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
    latency: dict = field(default_factory=dict)
    process: dict = field(default_factory=dict)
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
            "tracker_process": self.process,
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
) -> LiveSummary:
    """Run until the source ends, ``duration_s`` of device time has been covered (or, with no
    sightings coming, ``duration_s + max_wait_s`` of wall time has passed), or Ctrl-C (which
    ends the run cleanly: the summary is returned and the sinks closed by the caller)."""
    out = LiveSummary()
    lat = LatencyHistogram()
    proc_hist = LatencyHistogram()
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
    try:
        for ev in source.events():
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
                for sink in pose_sinks:
                    sink.pose(seq, est, flags)
                lat.add(clock() - ev.arrival_s)
                seq += 1
                out.poses += 1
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
        source.stop()
        end = clock()
        out.wall_s = end - start
        out.tracking_wall_s = end - first_arrival if first_arrival is not None else 0.0
        out.cpu_s = time.process_time() - cpu0
        out.memory_mb.append(rss().rss / 2**20)
        out.latency = lat.stats_ms()
        out.process = proc_hist.stats_ms()
    return out

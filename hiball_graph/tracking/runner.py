"""Drive a tracker over a stream of sightings, timing each one (latency, throughput, memory).

``run_tracker`` consumes any iterator of ``Sighting`` (so a live device can feed it), calls the
tracker's ``process`` once per sighting and records: the wall time of each call (the latency of
that sighting: from its arrival to the tracker being ready for the next, including any solve it
triggered), the chi-square of its innovation, the estimates, and the resident memory (psutil)
at the start, every ``memory_every`` sightings and at the end.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import psutil

from hiball_graph.geometry import quat_from_rotation
from hiball_graph.tracking.common import Sighting
from hiball_graph.tracking.decisions import DecisionLog, DecisionRecorder

__all__ = ["TrackRun", "run_tracker"]


@dataclass(frozen=True)
class TrackRun:
    """Result of a run. Estimates: t (M,), R (M,3,3), p (M,3), sigma_p (M,3), sigma_r (M,3),
    status (M,). Per sighting: t_sighting, latency_s (N,), d2 (N,) (NaN when not evaluated),
    innovation (N, 2). memory_mb (K,) at memory_t (K,) (sightings processed). wall_s total."""

    t: np.ndarray
    R: np.ndarray
    p: np.ndarray
    sigma_p: np.ndarray
    sigma_r: np.ndarray
    status: np.ndarray
    t_sighting: np.ndarray
    latency_s: np.ndarray
    d2: np.ndarray
    innovation: np.ndarray
    memory_mb: np.ndarray
    memory_at: np.ndarray
    wall_s: float
    cpu_latency_s: np.ndarray | None = None  # per sighting, thread CPU time (when asked)
    cpu_s: float = float("nan")  # thread CPU time of the whole loop
    decisions: DecisionLog | None = None  # per-sighting decisions and events (when asked)

    @property
    def cpu_throughput(self) -> float:
        """Sightings per second of CPU time: the rate on a core of its own (a shared core's
        wall-clock figures include the time other processes held it)."""
        return len(self.latency_s) / self.cpu_s if self.cpu_s > 0 else float("nan")

    @property
    def quaternions(self) -> np.ndarray:
        return quat_from_rotation(self.R) if len(self.R) else np.zeros((0, 4))

    @property
    def throughput(self) -> float:
        """Sightings per second of wall time."""
        return len(self.latency_s) / self.wall_s if self.wall_s > 0 else float("nan")


_STATUS = ("initializing", "tracking")


def _grow(a: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((n, *a.shape[1:]), dtype=a.dtype)
    if a.dtype.kind == "f":
        out[:] = np.nan
    out[: len(a)] = a
    return out


def run_tracker(
    tracker,
    sightings: Iterable[Sighting],
    memory_every: int = 10000,
    progress: bool = False,
    total: int | None = None,
    cpu_latency: bool = False,
    decisions: bool = False,
    observer=None,
    observe_every: int = 2000,
) -> TrackRun:
    """Feed every sighting to ``tracker.process`` and collect the results (module docstring).

    Records are preallocated numpy arrays sized to ``total`` (the stream length when known; they
    double when a stream turns out longer), so the loop allocates nothing per sighting and the
    resident memory measured at its start already includes them: a growth of RSS over the run
    is the tracker's, not the bookkeeping's. An estimate is stored as it arrives (at most one per
    sighting). ``cpu_latency`` also records each call's thread CPU time (insensitive to other
    processes preempting this one on a shared core; costs ~1 us per sighting). ``decisions``
    records what the tracker decided about each sighting and the track's events
    (``tracking.decisions``; a few us per sighting, outside the timed call). ``observer(run)``,
    when given, is called every ``observe_every`` sightings with a ``TrackRun`` of the records
    so far (views, not copies; e.g. to stream to a live viewer), and once at the end.
    """
    cap = max(int(total) if total else 4096, 1)
    lat = np.full(cap, np.nan)
    ts = np.full(cap, np.nan)
    d2 = np.full(cap, np.nan)
    inn = np.full((cap, 2), np.nan)
    e_t = np.full(cap, np.nan)
    e_R = np.full((cap, 3, 3), np.nan)
    e_p = np.full((cap, 3), np.nan)
    e_sp = np.full((cap, 3), np.nan)
    e_sr = np.full((cap, 3), np.nan)
    e_st = np.zeros(cap, dtype=np.int8)
    n_mem = 2 + cap // max(memory_every, 1)
    mem = np.full(n_mem, np.nan)
    mem_at = np.zeros(n_mem, dtype=np.int64)
    proc = psutil.Process()
    mem[0] = proc.memory_info().rss / 2**20
    k_mem = 1
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="sighting", desc="track", leave=False, mininterval=0.5)
    clock = time.perf_counter
    cpu = time.thread_time
    cpu_lat = np.full(cap, np.nan) if cpu_latency else None
    process = tracker.process
    nan = float("nan")
    dlog = DecisionLog(cap) if decisions else None
    drec = DecisionRecorder(tracker, dlog) if decisions else None

    def partial(n: int, m: int) -> TrackRun:
        return TrackRun(
            e_t[:m],
            e_R[:m],
            e_p[:m],
            e_sp[:m],
            e_sr[:m],
            np.array(_STATUS)[e_st[:m].astype(np.int64)],
            ts[:n],
            lat[:n],
            d2[:n],
            inn[:n],
            mem[:k_mem],
            mem_at[:k_mem],
            clock() - start,
            None,
            nan,
            dlog,
        )

    n = m = 0
    cpu_start = cpu()
    start = clock()
    for s in sightings:
        if n == cap:  # the stream is longer than announced: double every record
            cap *= 2
            lat, ts, d2, inn = _grow(lat, cap), _grow(ts, cap), _grow(d2, cap), _grow(inn, cap)
            if cpu_lat is not None:
                cpu_lat = _grow(cpu_lat, cap)
            e_t, e_R, e_p = _grow(e_t, cap), _grow(e_R, cap), _grow(e_p, cap)
            e_sp, e_sr, e_st = _grow(e_sp, cap), _grow(e_sr, cap), _grow(e_st, cap)
            mem, mem_at = (
                _grow(mem, 2 + cap // memory_every),
                _grow(mem_at, 2 + cap // memory_every),
            )
        tracker.last_d2 = nan
        if drec is not None:
            drec.before()
        if cpu_lat is not None:
            c0 = cpu()
            t0 = clock()
            e = process(s)
            lat[n] = clock() - t0
            cpu_lat[n] = cpu() - c0
        else:
            t0 = clock()
            e = process(s)
            lat[n] = clock() - t0
        if e is not None:
            e_t[m] = e.t
            e_R[m] = e.R
            e_p[m] = e.p
            e_sp[m] = e.sigma_p
            e_sr[m] = e.sigma_r
            e_st[m] = e.status == "tracking"
            m += 1
        ts[n] = s.t
        d2[n] = tracker.last_d2
        inn[n] = tracker.last_innovation
        if drec is not None:
            drec.after(s)
        n += 1
        if observer is not None and n % observe_every == 0:
            observer(partial(n, m))
        if n % memory_every == 0:
            mem[k_mem] = proc.memory_info().rss / 2**20
            mem_at[k_mem] = n
            k_mem += 1
            if bar is not None:
                bar.update(memory_every)
    wall = clock() - start
    cpu_total = cpu() - cpu_start
    finish = getattr(tracker, "finish", None)
    if finish is not None:  # end of stream (e.g. commit a refined map), not timed
        finish()
    if bar is not None:
        bar.close()
    mem[k_mem] = proc.memory_info().rss / 2**20
    mem_at[k_mem] = n
    k_mem += 1
    if observer is not None:
        observer(partial(n, m))
    return TrackRun(
        e_t[:m].copy(),
        e_R[:m].copy(),
        e_p[:m].copy(),
        e_sp[:m].copy(),
        e_sr[:m].copy(),
        np.array(_STATUS)[e_st[:m].astype(np.int64)],
        ts[:n].copy(),
        lat[:n].copy(),
        d2[:n].copy(),
        inn[:n].copy(),
        mem[:k_mem].copy(),
        mem_at[:k_mem].copy(),
        wall,
        None if cpu_lat is None else cpu_lat[:n].copy(),
        cpu_total,
        None if dlog is None else dlog.trimmed(),
    )

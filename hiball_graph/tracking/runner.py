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
from hiball_graph.tracking.common import PoseEstimate, Sighting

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

    @property
    def quaternions(self) -> np.ndarray:
        return quat_from_rotation(self.R) if len(self.R) else np.zeros((0, 4))

    @property
    def throughput(self) -> float:
        """Sightings per second of wall time."""
        return len(self.latency_s) / self.wall_s if self.wall_s > 0 else float("nan")


def run_tracker(
    tracker,
    sightings: Iterable[Sighting],
    memory_every: int = 10000,
    progress: bool = False,
    total: int | None = None,
) -> TrackRun:
    """Feed every sighting to ``tracker.process`` and collect the results (module docstring)."""
    proc = psutil.Process()
    mem, mem_at = [proc.memory_info().rss / 2**20], [0]
    ests: list[PoseEstimate] = []
    lat: list[float] = []
    ts: list[float] = []
    d2: list[float] = []
    inn: list[np.ndarray] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="sighting", desc="track", leave=False, mininterval=0.5)
    clock = time.perf_counter
    start = clock()
    n = 0
    for s in sightings:
        tracker.last_d2 = float("nan")
        t0 = clock()
        e = tracker.process(s)
        lat.append(clock() - t0)
        if e is not None:
            ests.append(e)
        ts.append(s.t)
        d2.append(tracker.last_d2)
        inn.append(tracker.last_innovation)
        n += 1
        if n % memory_every == 0:
            mem.append(proc.memory_info().rss / 2**20)
            mem_at.append(n)
            if bar is not None:
                bar.update(memory_every)
    wall = clock() - start
    if bar is not None:
        bar.close()
    mem.append(proc.memory_info().rss / 2**20)
    mem_at.append(n)
    m = len(ests)
    return TrackRun(
        np.array([e.t for e in ests]),
        np.array([e.R for e in ests]).reshape(m, 3, 3),
        np.array([e.p for e in ests]).reshape(m, 3),
        np.array([e.sigma_p for e in ests]).reshape(m, 3),
        np.array([e.sigma_r for e in ests]).reshape(m, 3),
        np.array([e.status for e in ests]),
        np.array(ts),
        np.array(lat),
        np.array(d2),
        np.array(inn).reshape(n, 2),
        np.array(mem),
        np.array(mem_at),
        wall,
    )

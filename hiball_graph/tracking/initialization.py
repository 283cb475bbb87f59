"""(Re-)initialization of a tracker from a burst of sightings (thesis §2.4.3, docs/system.md: tracking, validation).

The thesis's SCAAT starts by brute-force search; with a known map the product instead solves the
pose of a short burst of sightings by resection (``hiball_graph.resection.resect``: homography
initial guess, then robust refinement) and treats the head as static over the burst. The burst
is short (default 30 sightings = 15 ms at 2,000/s), so a head moving at 1 m/s and 180 deg/s
blurs it by <= 15 mm and 2.7 deg; the returned covariance is inflated by that blur and the
tracker then refines the pose and learns the velocity from the burst's own sightings.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from hiball_graph.head import HeadModel
from hiball_graph.resection import resect
from hiball_graph.tracking.common import LedMap, Sighting

__all__ = ["BurstInitializer", "BurstPose"]


@dataclass(frozen=True)
class BurstPose:
    """Result of a burst: world_from_head (R, t) at ``t_mid``, covariance (6, 6) in the Pose3
    tangent [omega, v] including the motion blur, and the sightings it used (in order)."""

    t_mid: float
    R: np.ndarray
    p: np.ndarray
    covariance: np.ndarray
    sightings: tuple[Sighting, ...]


class BurstInitializer:
    """Collects sightings and solves a pose once ``burst`` of them span at least ``min_leds``
    distinct LEDs; keeps a sliding window so that a failed solve retries on newer sightings."""

    def __init__(
        self,
        model: HeadModel,
        leds: LedMap,
        burst: int = 30,
        min_leds: int = 8,
        max_speed_mps: float = 1.0,
        max_rate_rad_s: float = np.pi,
        max_gap_s: float = 0.1,
    ) -> None:
        self.model = model
        self.leds = leds
        self.burst = burst
        self.min_leds = min_leds
        self.max_speed = max_speed_mps
        self.max_rate = max_rate_rad_s
        self.max_gap_s = max_gap_s
        self.window: deque[Sighting] = deque(maxlen=burst)
        self.attempts = 0
        self.failures: list[str] = []

    def reset(self) -> None:
        self.window.clear()

    def add(self, s: Sighting) -> BurstPose | None:
        """Add a sighting; returns a pose when the window solves, else None. A gap of more than
        ``max_gap_s`` empties the window first: a burst never spans an interruption (the head
        may have moved meanwhile, and the blur allowance assumes a short burst)."""
        if self.window and s.t - self.window[-1].t > self.max_gap_s:
            self.window.clear()
        self.window.append(s)
        if len(self.window) < self.burst:
            return None
        w = tuple(self.window)
        leds = np.array([x.led_id for x in w])
        if len(np.unique(leds)) < self.min_leds:
            return None
        self.attempts += 1
        views = np.array([x.view for x in w])
        uv = np.array([[x.u, x.v] for x in w])
        sig = np.array([x.sigma for x in w])
        if self.model.tables:
            uv = self.model.ideal_from_measured(views, uv)
        res = resect(self.model, views, uv, sig, self.leds.positions[leds], huber_k=2.0)
        if not res.converged or not np.isfinite(res.rms):
            self.failures.append(res.message or "resection failed")
            self._slide()
            return None
        span = w[-1].t - w[0].t
        # Blur: half the burst's span at the top speed and rate, as a 1-sigma (uniform-ish).
        blur = np.diag(
            [(self.max_rate * span / 2) ** 2] * 3 + [(self.max_speed * span / 2) ** 2] * 3
        )
        cov = np.asarray(res.covariance) + blur
        self._slide()
        return BurstPose(0.5 * (w[0].t + w[-1].t), np.asarray(res.R), np.asarray(res.t), cov, w)

    def _slide(self) -> None:
        for _ in range(min(len(self.window), max(1, self.burst // 3))):
            self.window.popleft()

"""Process noise that follows the motion, and the check that confirms a (re)started track
(docs/tracking.md: adaptive motion noise, start-up).

``MotionNoise``: both trackers scale their white-acceleration densities (q_v, q_omega) by one
factor lam >= 1, learnt from their own innovations. The statistic is an exponentially weighted
mean m of log(d2) over the tested sightings (memory ~1 / ``alpha`` sightings; d2 capped at
``cap_d2`` so a reflection moves it by at most alpha log(cap_d2)); for innovations as the filter
predicts them (d2 ~ chi-square 2 dof) its mean is ln 2 - gamma = 0.116 and its spread ~0.16.
When the filter lags the motion (q too small) the innovations grow and m rises: above
0.116 + ``up_threshold`` lam grows by exp(``up_gain`` (m - 0.116 - up_threshold)) per
sighting (a factor 100 in ~10-20 sightings when the lag is gross). Otherwise lam decays toward
1, halving every ``halving_s`` seconds: slow motion (where d2 cannot tell lam = 1 from lam = 30,
but the accuracy can) returns to the tuned densities. lam <= ``lam_max``. The tracker reads
``lam`` for each prediction (SCAAT) or new motion factor (iSAM2), so its reported covariance
carries the inflated process noise: sigma stays honest in fast motion.

``StartupCheck``: a (re)started track is *initializing* until its own innovations say it is
right: of the last ``window`` tested sightings at most ``max_rejected`` were rejected and
their median d2 is at most ``max_median_d2`` (chi-square 2 dof has median 1.39; a start a few
sigma off gives innovations far larger). Then the track is declared *tracking*; if that has
not happened after ``timeout`` tested sightings the start is refused (the track is lost and
re-initialized from a new burst).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

__all__ = ["AdaptiveOptions", "MotionNoise", "StartupCheck"]

LOG_CHI2_2_MEAN = math.log(2.0) - 0.5772156649015329  # E[ln d2], d2 ~ chi-square 2 dof


@dataclass(frozen=True)
class AdaptiveOptions:
    """Settings of ``MotionNoise`` (module docstring); ``enabled`` False: lam = 1 always."""

    enabled: bool = True
    alpha: float = 1.0 / 32.0
    up_threshold: float = 0.4
    up_gain: float = 0.2
    halving_s: float = 0.25
    lam_max: float = 1000.0
    cap_d2: float = 100.0
    fast_halving_s: float = 0.0  # > 0: this half-life while m < 0.116 + fast_below
    fast_below: float = 0.0

    def __post_init__(self) -> None:
        if not (0 < self.alpha <= 1 and self.halving_s > 0 and self.lam_max >= 1):
            raise ValueError("0 < alpha <= 1, halving_s > 0 and lam_max >= 1 required")
        if self.fast_halving_s < 0:
            raise ValueError("fast_halving_s must be >= 0 (0: off)")


class MotionNoise:
    """The factor lam on the process noise (module docstring)."""

    def __init__(self, options: AdaptiveOptions | None = None) -> None:
        self.o = options or AdaptiveOptions()
        self.lam = 1.0
        self.m = LOG_CHI2_2_MEAN
        self.t = -math.inf
        self.lam_peak = 1.0
        self._decay = math.log(2.0) / self.o.halving_s
        fast = self.o.fast_halving_s
        self._fast = math.log(2.0) / fast if fast > 0 else self._decay
        self._low = LOG_CHI2_2_MEAN + self.o.fast_below
        self._up = LOG_CHI2_2_MEAN + self.o.up_threshold
        self._cap = math.log(self.o.cap_d2)

    def update(self, d2: float, t: float) -> float:
        """One tested sighting's d2 at time t; returns the new lam."""
        o = self.o
        if not o.enabled:
            return 1.0
        x = math.log(d2) if d2 > 1e-12 else -27.6
        if x > self._cap:
            x = self._cap
        self.m += o.alpha * (x - self.m)
        lam = self.lam
        if t > self.t and self.t > -math.inf and lam > 1.0:
            lam *= math.exp(-(self._fast if self.m < self._low else self._decay) * (t - self.t))
        self.t = t
        if self.m > self._up:
            lam *= math.exp(o.up_gain * (self.m - self._up))
        lam = 1.0 if lam < 1.0 else (o.lam_max if lam > o.lam_max else lam)
        self.lam = lam
        if lam > self.lam_peak:
            self.lam_peak = lam
        return lam

    def restart(self) -> None:
        """A new start: the statistic and lam start over (the innovations that ended the last
        track, e.g. a wrong start, say nothing about the motion)."""
        self.m = LOG_CHI2_2_MEAN
        self.lam = 1.0
        self.t = -math.inf


class StartupCheck:
    """Confirmation of a (re)started track (module docstring)."""

    def __init__(
        self,
        window: int = 32,
        max_rejected: int = 6,
        max_median_d2: float = 3.0,
        timeout: int = 400,
    ) -> None:
        self.window = window
        self.max_rejected = max_rejected
        self.max_median_d2 = max_median_d2
        self.timeout = timeout
        self.recent: deque[tuple[float, bool]] = deque(maxlen=window)
        self.n = 0

    def reset(self) -> None:
        self.recent.clear()
        self.n = 0

    def add(self, d2: float, rejected: bool) -> str | None:
        """One tested sighting: "confirmed", "refused" (timeout) or None (still deciding)."""
        self.recent.append((d2 if math.isfinite(d2) else math.inf, rejected))
        self.n += 1
        if len(self.recent) == self.window:
            rej = sum(1 for _, r in self.recent if r)
            med = sorted(d for d, _ in self.recent)[self.window // 2]
            if rej <= self.max_rejected and med <= self.max_median_d2:
                return "confirmed"
        if self.n >= self.timeout:
            return "refused"
        return None

    def summary(self) -> str:
        """The last window's figures, for an event's text."""
        if not self.recent:
            return "no tested sighting"
        rej = sum(1 for _, r in self.recent if r)
        med = sorted(d for d, _ in self.recent)[len(self.recent) // 2]
        return (
            f"{rej} of the last {len(self.recent)} tested sightings rejected, median chi-square "
            f"{med:.3g} (expected 1.39)"
        )

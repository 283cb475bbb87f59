"""What a tracker decided about each sighting, and the track's events (docs/tracking.md: review).

One record per sighting: time, view, LED, whether its innovation was *tested* against the gate,
the chi-square ``d2`` of the innovation (dz^T S^-1 dz, 2 degrees of freedom; NaN when not
tested), its whitened size sqrt(d2) (sigma), whether it was accepted, and a reason code
(``REASONS``). Events: the track's (re-)initializations and losses, with their cause.

``DecisionRecorder`` derives the records from the outside of any tracker (``ScaatTracker``,
``Isam2Tracker``): its counters (``n_wait``, ``n_init``, ``n_accepted``, ``n_gated``), its
``tracking`` flag, ``rejects``, ``t`` / ``t_state`` and ``last_d2`` before and after each
``process`` call, so the trackers stay as they are. A tracker that knows more (a LED health
flag, the cause of a re-initialization) can later set ``tracker.last_reason`` (a code of
``REASONS``, extended with its own) and ``tracker.last_loss_cause`` (text); the recorder uses
them when present. Records are stored in preallocated columns (``DecisionLog``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

__all__ = ["DecisionLog", "DecisionRecorder", "Reason", "SightingDecision", "TrackEvent"]


class Reason(IntEnum):
    """Why a sighting was (not) used. Codes are stable; add new ones at the end."""

    WAITING = 0  # no track: collected for the start-up burst, not tested
    BURST = 1  # in the start-up burst, accepted without a gate (not tested)
    ACCEPTED = 2  # tested, inside the gate
    GATED = 3  # tested, chi-square above the gate
    INVALID = 4  # tested but not evaluable: behind the lens, non-finite, singular S
    LOST = 5  # its test ended the track (too many rejections, a gap, a non-finite state)


REASONS = {
    Reason.WAITING: "waiting for a start-up burst (not tested)",
    Reason.BURST: "start-up burst, accepted without the gate (not tested)",
    Reason.ACCEPTED: "accepted: chi-square inside the gate",
    Reason.GATED: "gated: chi-square above the gate",
    Reason.INVALID: "rejected: innovation not evaluable (behind the lens or singular)",
    Reason.LOST: "track lost at this sighting",
}
TESTED = (Reason.ACCEPTED, Reason.GATED, Reason.INVALID, Reason.LOST)


@dataclass(frozen=True)
class SightingDecision:
    """One sighting's record (module docstring); ``whitened`` = sqrt(d2), sigma."""

    t: float
    view: int
    led_id: int
    tested: bool
    d2: float
    accepted: bool
    reason: int

    @property
    def whitened(self) -> float:
        return math.sqrt(self.d2) if self.d2 >= 0 else math.nan

    @property
    def reason_text(self) -> str:
        return REASONS.get(self.reason, f"reason {self.reason}")


@dataclass(frozen=True)
class TrackEvent:
    """A (re-)initialization or a loss at time ``t`` (s), at sighting ``index``."""

    t: float
    index: int
    kind: str  # "initialized", "reinitialized", "lost"
    cause: str


class DecisionLog:
    """Columns of ``SightingDecision`` (n rows) and the list of ``TrackEvent``."""

    def __init__(self, capacity: int = 4096) -> None:
        cap = max(int(capacity), 1)
        self.t = np.full(cap, np.nan)
        self.view = np.zeros(cap, dtype=np.int16)
        self.led_id = np.zeros(cap, dtype=np.int32)
        self.d2 = np.full(cap, np.nan)
        self.reason = np.zeros(cap, dtype=np.int8)
        self.events: list[TrackEvent] = []
        self.n = 0

    def _grow(self) -> None:
        for name in ("t", "view", "led_id", "d2", "reason"):
            a = getattr(self, name)
            b = (
                np.full(2 * len(a), np.nan)
                if a.dtype.kind == "f"
                else np.zeros(2 * len(a), a.dtype)
            )
            b[: len(a)] = a
            setattr(self, name, b)

    def append(self, t: float, view: int, led_id: int, d2: float, reason: int) -> None:
        if self.n == len(self.t):
            self._grow()
        k = self.n
        self.t[k], self.view[k], self.led_id[k], self.d2[k], self.reason[k] = (
            t,
            view,
            led_id,
            d2,
            reason,
        )
        self.n += 1

    def trimmed(self) -> DecisionLog:
        """A copy holding exactly the n records."""
        out = DecisionLog(1)
        for name in ("t", "view", "led_id", "d2", "reason"):
            setattr(out, name, getattr(self, name)[: self.n].copy())
        out.events, out.n = list(self.events), self.n
        return out

    @property
    def tested(self) -> np.ndarray:
        return np.isin(self.reason[: self.n], [int(r) for r in TESTED])

    @property
    def accepted(self) -> np.ndarray:
        r = self.reason[: self.n]
        return (r == Reason.ACCEPTED) | (r == Reason.BURST)

    @property
    def whitened(self) -> np.ndarray:
        """sqrt(d2) of the tested sightings, NaN for the others (never 0 for untested)."""
        w = np.sqrt(np.maximum(self.d2[: self.n], 0.0))
        return np.where(self.tested & np.isfinite(w), w, np.nan)

    def record(self, k: int) -> SightingDecision:
        r = int(self.reason[k])
        return SightingDecision(
            float(self.t[k]),
            int(self.view[k]),
            int(self.led_id[k]),
            r in TESTED,
            float(self.d2[k]),
            r in (Reason.ACCEPTED, Reason.BURST),
            r,
        )

    def counts(self) -> dict[str, int]:
        r = self.reason[: self.n]
        return {Reason(c).name.lower(): int(np.sum(r == c)) for c in Reason}

    def windowed(self, group: np.ndarray, n_groups: int, window_s: float):
        """Per time window of ``window_s`` and group (e.g. view): (window start times (W,),
        tested counts (W, G), gated counts (W, G), whitened RMS per axis (W, G), NaN empty).
        The per-axis RMS of a 2-dof whitened innovation is sqrt(mean(d2) / 2)."""
        n = self.n
        if n == 0:
            z = np.zeros((0, n_groups))
            return np.zeros(0), z, z, z
        t = self.t[:n]
        w = np.floor((t - t[0]) / window_s).astype(np.int64)
        W = int(w.max()) + 1
        idx = w * n_groups + np.asarray(group[:n], dtype=np.int64)
        tested = self.tested
        d2 = np.where(tested & np.isfinite(self.d2[:n]), self.d2[:n], 0.0)
        size = W * n_groups
        cnt = np.bincount(idx[tested], minlength=size).reshape(W, n_groups)
        gated = self.reason[:n] == Reason.GATED
        gcnt = np.bincount(idx[gated], minlength=size).reshape(W, n_groups)
        ss = np.bincount(idx[tested], weights=d2[tested], minlength=size).reshape(W, n_groups)
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.where(cnt > 0, np.sqrt(ss / np.maximum(2 * cnt, 1)), np.nan)
        return t[0] + window_s * np.arange(W), cnt, gcnt, rms


class DecisionRecorder:
    """Wraps one ``process`` call of a tracker and appends the decision (module docstring)."""

    def __init__(self, tracker, log: DecisionLog) -> None:
        self.tr = tracker
        self.log = log
        self.gate = float(getattr(tracker.options, "gate_chi2", math.inf))
        self.max_rejects = int(getattr(tracker.options, "max_rejects", 0))
        self.max_gap_s = float(getattr(tracker.options, "max_gap_s", math.inf))

    def before(self):
        tr = self.tr
        t_last = getattr(tr, "t_state", getattr(tr, "t", -math.inf))
        tr.last_reason = None
        tr.last_loss_cause = None
        return (tr.n_wait, tr.n_init, tr.n_accepted, tr.n_gated, tr.tracking, t_last)

    def after(self, s, state) -> None:
        tr, log = self.tr, self.log
        n_wait, n_init, n_acc, n_gated, was_tracking, t_last = state
        d2 = float(tr.last_d2)
        reason = getattr(tr, "last_reason", None)
        if reason is None:
            if tr.n_init > n_init or (tr.n_wait > n_wait and tr.n_accepted > n_acc):
                reason = Reason.BURST
            elif tr.n_wait > n_wait or not was_tracking:
                reason = Reason.WAITING
            elif tr.n_gated > n_gated:
                reason = Reason.GATED if math.isfinite(d2) and d2 > self.gate else Reason.INVALID
            else:
                reason = Reason.ACCEPTED
            if was_tracking and not tr.tracking and reason in TESTED:
                reason = Reason.LOST
        if reason in (Reason.WAITING, Reason.BURST):
            d2 = math.nan
        k = log.n
        log.append(s.t, s.view, s.led_id, d2, int(reason))
        if tr.n_init > n_init:
            kind = "initialized" if tr.n_init == 1 else "reinitialized"
            log.events.append(TrackEvent(s.t, k, kind, "start-up burst resected"))
        if was_tracking and not tr.tracking:
            cause = getattr(tr, "last_loss_cause", None)
            if cause is None:
                if t_last > -math.inf and s.t - t_last > self.max_gap_s:
                    cause = f"gap in the stream over {self.max_gap_s:g} s"
                elif self.max_rejects and tr.rejects >= self.max_rejects:
                    cause = f"{self.max_rejects} consecutive sightings rejected"
                else:
                    cause = "non-finite or failed state update"
            log.events.append(TrackEvent(s.t, k, "lost", cause))

"""What a tracker decided about each sighting, and the track's events (docs/tracking.md: review).

One record per sighting: time, view, LED, whether its innovation was *tested*, the chi-square
``d2`` of the innovation (dz^T S^-1 dz, 2 degrees of freedom; NaN when not tested), the whitened
innovation per axis (wu, wv) = L^-1 dz (S = L L^T, so wu^2 + wv^2 = d2), whether it was
accepted, and a reason code (``Reason``). Events (``TrackEvent``): the track's
(re-)initializations, its confirmation (declared tracking), losses, bursts refused, LEDs flagged,
healed and re-estimated, each with its cause or evidence.

The trackers decide and say so themselves: after each ``process`` call ``tracker.last_reason``
(a ``Reason``), ``last_d2`` and ``last_whitened`` describe that sighting, new ``TrackEvent``s
are appended to ``tracker.events``, and decisions taken later about earlier sightings (a burst
that used or refused the sightings it collected; a gated sighting accepted at its second test)
are appended to ``tracker.revisions`` as (serial, reason, d2) when ``tracker.keep_revisions``
is on (serial: the sighting's 1-based order in the stream, ``tracker.n_processed`` when it
arrived). ``DecisionRecorder`` copies all of it into preallocated columns (``DecisionLog``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

__all__ = [
    "MAX_EVENTS",
    "DecisionLog",
    "DecisionRecorder",
    "Reason",
    "SightingDecision",
    "TrackEvent",
]

MAX_EVENTS = 100_000  # a tracker keeps at most this many events (memory stays bounded)


class Reason(IntEnum):
    """Why a sighting was (not) used. Codes are stable; add new ones at the end."""

    WAITING = 0  # no track: collected for a start-up burst (revised when a burst uses it)
    BURST = 1  # in a start-up burst that solved, inside its consensus (tested by the burst fit)
    ACCEPTED = 2  # tested, inside the gate
    GATED = 3  # tested, chi-square above the gate
    INVALID = 4  # tested but not evaluable: behind the lens, non-finite, singular S
    LOST = 5  # its test ended the track (too many rejections, a non-finite state)
    BURST_OUTLIER = 6  # in a start-up burst, outside its consensus: not used
    LED_FLAGGED = 7  # its LED is flagged (consistently rejected): tested, not used
    REACCEPTED = 8  # gated at its first test, accepted at the second (iSAM2)
    GAP = 9  # it came after a gap in the stream longer than max_gap_s: the track was lost


REASONS = {
    Reason.WAITING: "waiting for a start-up burst (not tested)",
    Reason.BURST: "start-up burst: inside the burst's consensus",
    Reason.ACCEPTED: "accepted: chi-square inside the gate",
    Reason.GATED: "gated: chi-square above the gate",
    Reason.INVALID: "rejected: innovation not evaluable (behind the lens or singular)",
    Reason.LOST: "track lost at this sighting",
    Reason.BURST_OUTLIER: "start-up burst: outside the burst's consensus, not used",
    Reason.LED_FLAGGED: "LED flagged (consistently rejected): tested, not used",
    Reason.REACCEPTED: "gated at the first test, accepted at the second",
    Reason.GAP: "after a gap in the stream: track lost, waiting for a burst",
}
TESTED = (
    Reason.BURST,
    Reason.ACCEPTED,
    Reason.GATED,
    Reason.INVALID,
    Reason.LOST,
    Reason.BURST_OUTLIER,
    Reason.LED_FLAGGED,
    Reason.REACCEPTED,
)
USED = (Reason.BURST, Reason.ACCEPTED, Reason.REACCEPTED)
REJECTED = (Reason.GATED, Reason.INVALID, Reason.LOST, Reason.BURST_OUTLIER)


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
    wu: float = math.nan
    wv: float = math.nan

    @property
    def whitened(self) -> float:
        return math.sqrt(self.d2) if self.d2 >= 0 else math.nan

    @property
    def reason_text(self) -> str:
        return REASONS.get(self.reason, f"reason {self.reason}")


@dataclass(frozen=True)
class TrackEvent:
    """Something the tracker decided at time ``t`` (s), at sighting ``index`` (0-based row of
    the stream; -1 when unknown): ``kind`` one of "initialized", "reinitialized", "confirmed",
    "lost", "burst_refused", "led_flagged", "led_healed", "led_reestimated"; ``cause`` says why
    (with the evidence); ``led_id`` for LED events (-1 otherwise); ``data`` the evidence as
    numbers."""

    t: float
    index: int
    kind: str
    cause: str
    led_id: int = -1
    data: dict = field(default_factory=dict)


_COLUMNS = ("t", "view", "led_id", "d2", "wu", "wv", "reason")


class DecisionLog:
    """Columns of ``SightingDecision`` (n rows) and the list of ``TrackEvent``."""

    def __init__(self, capacity: int = 4096) -> None:
        cap = max(int(capacity), 1)
        self.t = np.full(cap, np.nan)
        self.view = np.zeros(cap, dtype=np.int16)
        self.led_id = np.zeros(cap, dtype=np.int32)
        self.d2 = np.full(cap, np.nan)
        self.wu = np.full(cap, np.nan)
        self.wv = np.full(cap, np.nan)
        self.reason = np.zeros(cap, dtype=np.int8)
        self.events: list[TrackEvent] = []
        self.n = 0

    def _grow(self) -> None:
        for name in _COLUMNS:
            a = getattr(self, name)
            b = (
                np.full(2 * len(a), np.nan)
                if a.dtype.kind == "f"
                else np.zeros(2 * len(a), a.dtype)
            )
            b[: len(a)] = a
            setattr(self, name, b)

    def append(
        self,
        t: float,
        view: int,
        led_id: int,
        d2: float,
        reason: int,
        wu: float = math.nan,
        wv: float = math.nan,
    ) -> None:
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
        self.wu[k], self.wv[k] = wu, wv
        self.n += 1

    def revise(self, k: int, reason: int, d2: float) -> None:
        """A later decision about row k (a burst used or refused it; a second test took it)."""
        if 0 <= k < self.n:
            self.reason[k] = reason
            if math.isfinite(d2):
                self.d2[k] = d2

    def trimmed(self) -> DecisionLog:
        """A copy holding exactly the n records."""
        out = DecisionLog(1)
        for name in _COLUMNS:
            setattr(out, name, getattr(self, name)[: self.n].copy())
        out.events, out.n = list(self.events), self.n
        return out

    @property
    def tested(self) -> np.ndarray:
        return np.isin(self.reason[: self.n], [int(r) for r in TESTED])

    @property
    def accepted(self) -> np.ndarray:
        return np.isin(self.reason[: self.n], [int(r) for r in USED])

    @property
    def rejected(self) -> np.ndarray:
        return np.isin(self.reason[: self.n], [int(r) for r in REJECTED])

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
            r in USED,
            r,
            float(self.wu[k]),
            float(self.wv[k]),
        )

    def counts(self) -> dict[str, int]:
        r = self.reason[: self.n]
        return {Reason(c).name.lower(): int(np.sum(r == c)) for c in Reason}

    def windowed(self, group: np.ndarray, n_groups: int, window_s: float):
        """Per time window of ``window_s`` and group (e.g. view): (window start times (W,),
        tested counts (W, G), rejected counts (W, G), whitened RMS per axis (W, G), NaN empty).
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
        gated = self.rejected
        gcnt = np.bincount(idx[gated], minlength=size).reshape(W, n_groups)
        ss = np.bincount(idx[tested], weights=d2[tested], minlength=size).reshape(W, n_groups)
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.where(cnt > 0, np.sqrt(ss / np.maximum(2 * cnt, 1)), np.nan)
        return t[0] + window_s * np.arange(W), cnt, gcnt, rms


class DecisionRecorder:
    """Copies one ``process`` call's decision, events and revisions from the tracker (module
    docstring) into a ``DecisionLog``."""

    def __init__(self, tracker, log: DecisionLog) -> None:
        self.tr = tracker
        self.log = log
        tracker.keep_revisions = True
        self._events = len(tracker.events)

    def before(self) -> None:
        self.tr.last_reason = None

    def after(self, s) -> None:
        tr, log = self.tr, self.log
        reason = tr.last_reason
        if reason is None:  # a tracker that does not say: accepted unless it counted a gate
            reason = Reason.WAITING
        d2 = float(tr.last_d2)
        wu, wv = tr.last_whitened if reason in TESTED else (math.nan, math.nan)
        if reason not in TESTED:
            d2 = math.nan
        log.append(s.t, s.view, s.led_id, d2, int(reason), wu, wv)
        if tr.revisions:
            for serial, r, rd2 in tr.revisions:
                log.revise(serial - 1, int(r), rd2)
            tr.revisions.clear()
        if len(tr.events) > self._events:
            log.events.extend(tr.events[self._events :])
            self._events = len(tr.events)

"""Re-estimation of suspect LEDs by the iSAM2 tracker (``Isam2Options.refine_map``, off by
default; docs/tracking.md: LED health).

Only LEDs under re-estimation become variables: those the LED health test flagged (their prior
released to ``released_sigma_m``) and those whose map sigma exceeds ``suspect_sigma_m`` (their
prior the map's). Every other LED stays a fixed point of the map, so the smoother holds a few
LED variables at most and runs at the fixed-map rate. An LED under re-estimation is a ``L(j)``
Point3 variable (W, m) while it is sighted within the smoother's window: with a prior
N(current estimate, current covariance) when it enters, its timestamp refreshed at each
sighting; when the smoother is about to marginalize it (last seen more than the lag ago) its
estimate and marginal covariance are read back (the next time it is seen it re-enters with that
as its prior: the LED-pose correlation is dropped then, as SCAAT's auto-calibration does). Once
its pass of sightings is over (not sighted for ``pass_gap_s``, 2 s) and its sigma is at most
``heal_sigma_m`` (after at least ``min_sightings``) it goes back to the map as a fixed point with
its new position and sigma, logged as a ``MapChange`` (before, after, sigma). Checked each time
the LED left the window instead, the rule put an LED back mid-pass the first time its sigma
crossed the threshold: iSAM2's LED sigma is ~5 % smaller than SCAAT's for the same sightings
(with the same error), so it stopped from fewer sightings than SCAAT and ended further off
(docs/tracking.md). Between sightings the LED costs nothing (it is a variable only while sighted),
so its pass can be longer than SCAAT's 0.5 s joint lag. Its sightings are gated with S including
its covariance: a gate as wide as its uncertainty.
"""

from __future__ import annotations

from typing import NamedTuple

import gtsam
import numpy as np

from hiball_graph import keys
from hiball_graph.tracking.common import Sighting

__all__ = ["MapChange", "MapRefinement"]


class MapChange(NamedTuple):
    """One LED re-estimated and put back into the map: at time t (s, the stream's clock) LED
    ``led_id`` moved by ``delta`` (3,) m from ``before`` (where the map had it when its
    re-estimation started) to ``after`` (W), ``sigma`` (3,) m its 1-sigma after, from
    ``n_sightings`` sightings; ``kind`` "reestimated", or "unfinished" for an LED still above
    its target sigma when the stream ended (its current estimate)."""

    t: float
    led_id: int
    before: np.ndarray
    after: np.ndarray
    delta: np.ndarray
    sigma: np.ndarray
    n_sightings: int
    kind: str = "reestimated"


class MapRefinement:
    """The LEDs under re-estimation, their variables in the window and the log of changes.

    ``positions`` (n, 3) and ``positions_list`` (the same as Python lists, for the scalar gate)
    and ``sigma`` (n, 3) are the tracker's own map arrays, updated in place.
    """

    def __init__(
        self,
        positions: np.ndarray,
        positions_list: list,
        sigma: np.ndarray,
        released_sigma_m: float = 0.01,
        suspect_sigma_m: float = 5e-4,
        heal_sigma_m: float = 1.5e-4,
        min_sightings: int = 10,
        pass_gap_s: float = 2.0,
    ) -> None:
        self.positions = positions
        self.positions_list = positions_list
        self.sigma = sigma
        self.released_sigma_m = released_sigma_m
        self.heal_sigma_m = heal_sigma_m
        self.min_sightings = min_sightings
        self.pass_gap_s = pass_gap_s
        self.cov = np.zeros((len(positions), 3, 3))
        self.cov[:, [0, 1, 2], [0, 1, 2]] = sigma**2
        # LED -> [before (3,), start time, sightings, time last sighted]
        self.active: dict[int, list] = {}
        for j in np.flatnonzero(np.max(sigma, axis=1) > suspect_sigma_m):
            self.active[int(j)] = [positions[j].copy(), 0.0, 0, -np.inf]
        self.window: dict[int, list] = {}  # LED -> [last time seen, sightings] (in window)
        self.changes: list[MapChange] = []
        # ``due`` scans the LEDs only once ``pass_gap_s`` has passed since this time: the
        # earliest last sighting that an ``apply`` registered since the last scan (a scan of
        # every LED under re-estimation would otherwise run at every state)
        self._first_last_seen = np.inf

    def activate(self, led: int, t: float) -> None:
        """Start re-estimating ``led`` (flagged): its prior released."""
        if led not in self.active:
            self.active[led] = [self.positions[led].copy(), t, 0, -np.inf]
            self.cov[led] = np.eye(3) * self.released_sigma_m**2

    def led_terms(
        self, batch: list[Sighting], t_new: float, values: gtsam.Values, stamps: dict
    ) -> tuple[gtsam.NonlinearFactorGraph, list[int]]:
        """(priors of the LEDs entering the window, LED key of every sighting of ``batch``).
        New LED variables get the current map value (``values``); every sighted LED's timestamp
        is refreshed (``stamps``)."""
        graph = gtsam.NonlinearFactorGraph()
        led_keys = []
        for s in batch:
            j = s.led_id
            k = keys.L(j)
            if j not in self.window:
                self.window[j] = [t_new, 0]
                values.insert(k, self.positions[j])
                graph.add(
                    gtsam.PriorFactorPoint3(
                        k, self.positions[j], gtsam.noiseModel.Gaussian.Covariance(self.cov[j])
                    )
                )
            w = self.window[j]
            w[0] = t_new
            w[1] += 1
            stamps[k] = t_new
            led_keys.append(k)
        return graph, led_keys

    def leaving(self, smoother, batch: list[Sighting], t_new: float, lag_s: float) -> dict:
        """Estimates of the LEDs the smoother may marginalize in this update (last seen more than
        the lag ago and not sighted again now), read before the update."""
        if not self.window:
            return {}
        cutoff = t_new - lag_s + 1e-6
        again = {s.led_id for s in batch}
        return self.read(
            smoother,
            [k for k, (t_last, _) in self.window.items() if t_last < cutoff and k not in again],
        )

    @staticmethod
    def read(smoother, leds: list[int]) -> dict:
        """Current estimate and marginal covariance of LED variables in the smoother."""
        out = {}
        for j in leds:
            try:
                out[j] = (
                    np.asarray(smoother.calculateEstimatePoint3(keys.L(j))),
                    np.asarray(smoother.marginalCovariance(keys.L(j))),
                )
            except RuntimeError:
                pass
        return out

    def apply(self, estimates: dict, t: float) -> None:
        """Write LED estimates into the map, drop them from the window (their sightings counted
        and their last sighting time kept for the end-of-pass rule, ``due``)."""
        for j, (after, cov) in estimates.items():
            t_last, n_seen = self.window.pop(j)
            self.positions[j] = after
            self.positions_list[j] = after.tolist()
            self.cov[j] = cov
            self.sigma[j] = np.sqrt(np.maximum(np.diag(cov), 0.0))
            act = self.active.get(j)
            if act is not None:
                act[2] += n_seen
                act[3] = max(act[3], t_last)
                if act[2] >= self.min_sightings:
                    self._first_last_seen = min(self._first_last_seen, act[3])

    def due(self, t: float, final: bool = False) -> list[MapChange]:
        """The LEDs under re-estimation whose pass is over (out of the window and not sighted
        for ``pass_gap_s`` before ``t``, or ``final``: the stream ended) and whose sigma meets
        the rule (at most ``heal_sigma_m``, at least ``min_sightings``): back into the map, no
        longer variables; returns their changes."""
        cutoff = t - self.pass_gap_s
        if not final and not self._first_last_seen < cutoff:
            return []
        # an LED checked now and left (in the window, or its sigma over the rule) is scanned
        # again once an ``apply`` registers it; those whose pass may still end, from then on
        self._first_last_seen = min(
            (a[3] for a in self.active.values() if a[3] >= cutoff), default=np.inf
        )
        done = []
        for j, act in list(self.active.items()):
            if j in self.window or not (final or act[3] < cutoff) or act[2] < self.min_sightings:
                continue
            sig = self.sigma[j]
            if sig.max() <= self.heal_sigma_m:
                before, after = act[0], self.positions[j].copy()
                change = MapChange(t, j, before, after, after - before, sig.copy(), act[2])
                self.changes.append(change)
                done.append(change)
                del self.active[j]
        return done

    def apply_gone(self, smoother, estimates: dict, t: float) -> None:
        """``apply`` the estimates (from ``leaving``) of the LEDs the update did marginalize."""
        if estimates:
            held = smoother.timestamps()
            self.apply({k: e for k, e in estimates.items() if keys.L(k) not in held}, t)

    def commit(self, smoother, t: float, final: bool = False) -> list[MapChange]:
        """Read back and drop from the window every LED variable (end of stream, restart;
        without a smoother, it failed, the window is only dropped), then ``due``."""
        if smoother is None:
            self.window.clear()
        else:
            self.apply(self.read(smoother, list(self.window)), t)
        return self.due(t, final)

    def unfinished(self, t: float) -> list[MapChange]:
        """End of stream: the LEDs still under re-estimation, as "unfinished" changes."""
        out = []
        for j, (before, _t0, n, _t_last) in sorted(self.active.items()):
            after = self.positions[j].copy()
            out.append(
                MapChange(
                    t, j, before, after, after - before, self.sigma[j].copy(), n, "unfinished"
                )
            )
        return out

    @property
    def leds_refined(self) -> int:
        """Distinct LEDs re-estimated and put back."""
        return len({c.led_id for c in self.changes})

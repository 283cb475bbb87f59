"""Online map refinement of the iSAM2 tracker (``Isam2Options.refine_map``, off by default).

The LEDs sighted in the smoother's window are ``L(j)`` Point3 variables (W, m) with a prior
N(map, map covariance). An LED's smoother timestamp is refreshed at each sighting; when the
smoother is about to marginalize it (last seen more than the lag ago), its estimate and marginal
covariance are read back into the map (the next time it is seen it re-enters with that as its
prior: the LED-pose correlation is dropped then, as SCAAT's auto-calibration does) and the change
is logged (``MapChange``). Docs: docs/tracking.md, "Online map refinement".
"""

from __future__ import annotations

from typing import NamedTuple

import gtsam
import numpy as np

from hiball_graph import keys
from hiball_graph.tracking.common import Sighting

__all__ = ["MapChange", "MapRefinement"]


class MapChange(NamedTuple):
    """One logged LED update of the online map refinement: at time t (s, the stream's clock)
    LED ``led_id`` moved by ``delta`` (3,) m from ``before`` to ``after`` (W), ``sigma`` (3,) m
    its 1-sigma after the update, from ``n_sightings`` sightings while it was in the window."""

    t: float
    led_id: int
    before: np.ndarray
    after: np.ndarray
    delta: np.ndarray
    sigma: np.ndarray
    n_sightings: int


class MapRefinement:
    """The LED variables of the window and the log of every change.

    ``positions`` (n, 3) and ``positions_list`` (the same as Python lists, for the scalar gate)
    and ``sigma`` (n, 3) are the tracker's own map arrays, updated in place.
    """

    def __init__(self, positions: np.ndarray, positions_list: list, sigma: np.ndarray) -> None:
        self.positions = positions
        self.positions_list = positions_list
        self.sigma = sigma
        self.cov = np.zeros((len(positions), 3, 3))
        self.cov[:, [0, 1, 2], [0, 1, 2]] = sigma**2
        self.window: dict[int, list] = {}  # LED -> [last time seen, sightings] (in window)
        self.changes: list[MapChange] = []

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
        """Write LED estimates into the map, log each change, drop them from the window."""
        for j, (after, cov) in estimates.items():
            n_seen = self.window.pop(j)[1]
            before = self.positions[j].copy()
            self.positions[j] = after
            self.positions_list[j] = after.tolist()
            self.cov[j] = cov
            sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
            self.sigma[j] = sig
            self.changes.append(MapChange(t, j, before, after, after - before, sig, n_seen))

    def apply_gone(self, smoother, estimates: dict, t: float) -> None:
        """``apply`` the estimates (from ``leaving``) of the LEDs the update did marginalize."""
        if estimates:
            held = smoother.timestamps()
            self.apply({k: e for k, e in estimates.items() if keys.L(k) not in held}, t)

    def commit(self, smoother, t: float) -> None:
        """Read back, log and drop from the window every LED variable (end of stream, restart);
        without a smoother (it failed) the window is only dropped."""
        if smoother is None:
            self.window.clear()
            return
        self.apply(self.read(smoother, list(self.window)), t)

    @property
    def leds_refined(self) -> int:
        """Distinct LEDs that moved."""
        return len({c.led_id for c in self.changes if np.any(c.delta != 0)})

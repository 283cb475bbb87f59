"""SCAAT's choice of the next sighting (thesis §2.4.2, eq. 2.16): a random view, then the least
recently used LED in the zone its sensor corners project to on the ceiling.

Two forms:
- ``select_sighting``: what the tracker does with its *predicted* pose: draw views at random
  until one's usable-square footprint (``visibility``) holds an LED, then take the LED of that
  zone flashed longest ago (``last_used`` (n_leds,) s, updated in place).
- ``LruSelector``: the same rule applied to a visible set the simulator already has (it plugs
  into ``hiball_graph.simulate.trajectory.simulate_trajectory(selector=...)``, which computes the
  visible set on the true pose: the zone the predicted pose would give, up to tracking error).
"""

from __future__ import annotations

import numpy as np

from hiball_graph.ceiling import CeilingLayout
from hiball_graph.head import N_VIEWS, HeadModel
from hiball_graph.visibility import LedGridIndex, Sightings, visible_sightings

__all__ = ["LruSelector", "select_sighting"]


def _lru_in_view(views: np.ndarray, led_ids: np.ndarray, view: int, last_used: np.ndarray) -> int:
    """Index (into views/led_ids) of the least recently used LED of ``view``, or -1."""
    idx = np.flatnonzero(views == view)
    if len(idx) == 0:
        return -1
    return int(idx[np.argmin(last_used[led_ids[idx]])])


def select_sighting(
    model: HeadModel,
    R_wh: np.ndarray,
    t_wh: np.ndarray,
    leds_W: np.ndarray,
    layout: CeilingLayout,
    rng: np.random.Generator,
    last_used: np.ndarray,
    now: float,
    index: LedGridIndex | None = None,
) -> tuple[int, int] | None:
    """(view, led_id) to flash next from the predicted pose (R, t), or None if no view sees an
    LED; marks the LED used at ``now``."""
    vis = visible_sightings(model, R_wh, t_wh, leds_W, layout, index=index)
    if len(vis) == 0:
        return None
    for view in rng.permutation(N_VIEWS):
        k = _lru_in_view(vis.views, vis.led_ids, int(view), last_used)
        if k >= 0:
            led = int(vis.led_ids[k])
            last_used[led] = now
            return int(view), led
    return None


class LruSelector:
    """Stateful selector for the simulator: random view among those that see something, least
    recently used LED in it (ties: lowest address). Call as ``selector(t, visible, rng)``."""

    def __init__(self, n_leds: int) -> None:
        self.last_used = np.full(n_leds, -np.inf)

    def __call__(self, t: float, visible: Sightings, rng: np.random.Generator) -> int:
        if len(visible) == 0:
            return -1
        views = np.unique(visible.views)
        view = int(views[rng.integers(len(views))])
        k = _lru_in_view(visible.views, visible.led_ids, view, self.last_used)
        self.last_used[visible.led_ids[k]] = t
        return k

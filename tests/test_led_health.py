"""The LED test against the map's own uncertainty (docs/tracking.md: LED health): an LED
displaced by a few of its own map sigmas is not flagged, the same displacement of an LED the
map holds tightly (or takes as exact) is; the map sigma never raises the statistic."""

from __future__ import annotations

import numpy as np

from hiball_graph.tracking.health import LedHealth

GATE_CHI2 = 13.8  # the trackers' gate (99.9 %, 2 dof)


def _feed(health: LedHealth, led: int, d: np.ndarray, n: int, seed: int) -> list[str | None]:
    """n sightings of ``led`` displaced by d (m, W) from views all around it, 3 m away, with a
    whitened resolution of 1 / (0.2 mrad x 3 m): rows of J = the two directions across the
    ray over (sigma r); whitened innovation e = J d + N(0, I), rejected over the gate."""
    rng = np.random.default_rng(seed)
    verdicts = []
    for k in range(n):
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(np.radians(20), np.radians(70))
        ray = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        a = np.cross(ray, [0.0, 0.0, 1.0])
        a /= np.linalg.norm(a)
        b = np.cross(ray, a)
        J = np.stack([a, b]) / (2e-4 * 3.0)
        e = J @ d + rng.standard_normal(2)
        H = [0.0] * 12
        H[0:3], H[6:9] = (-J[0]).tolist(), (-J[1]).tolist()  # d h / d LED = -H_p
        verdicts.append(
            health.observe(led, float(e @ e) > GATE_CHI2, e[0], e[1], H, 1.0, 0.0, 1.0, 0.01 * k)
        )
    return verdicts


def test_a_displacement_within_the_map_sigma_is_not_flagged():
    d = np.array([4e-3, 0.0, 0.0])  # 4 mm: about 7 sigma of each sighting, rejected
    sigma = np.full((3, 3), 2e-5)  # 0.02 mm: a well-surveyed LED
    sigma[1] = [3e-3, 3e-3, 3e-3]  # LED 1: seen from one pose, held to 3 mm
    held = LedHealth(3, led_sigma=sigma)
    exact = LedHealth(3)  # the same map taken as exact
    for led in (0, 1):
        _feed(held, led, d, 60, seed=led)
        _feed(exact, led, d, 60, seed=led)
    assert held.flagged[0] and exact.flagged[0]  # beyond a 0.02 mm sigma: flagged
    assert exact.flagged[1] and not held.flagged[1]  # within 3 mm: not flagged
    assert held.rejected[1] > 30  # though its sightings were rejected
    assert held.last_T[1] < exact.last_T[1]


def test_a_refined_led_is_tested_against_its_new_sigma():
    d = np.array([0.0, 3e-3, 0.0])
    h = LedHealth(1, led_sigma=np.full((1, 3), 5e-3))
    _feed(h, 0, d, 60, seed=7)
    assert not h.flagged[0]
    h.reset(0, np.full(3, 2e-5))  # the map refinement put it back with 0.02 mm
    assert "flagged" in _feed(h, 0, d, 60, seed=8)


def test_led_sigma_shape_is_checked():
    import pytest

    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        LedHealth(2, led_sigma=np.zeros((3, 3)))

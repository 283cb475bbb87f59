"""Simulated "real" ceiling (thesis §4.3, docs/system.md: ceiling): strips displaced, then LEDs displaced.

For each strip, its first and last LEDs are displaced uniformly inside a 10 mm sphere; the 8 LEDs
are placed on the line through them at the nominal pitch (centred between the two displaced
ends); then every LED is displaced uniformly inside a 1 mm sphere. The result is expressed in the world
frame of docs/system.md (frames): the rigid motion that best fits it onto the nominal map, every
LED alike (``ceiling.nominal_fit_frame``), the definition a calibrated map uses by default, so
truth and calibrated maps share it. Metres.
"""

from __future__ import annotations

import numpy as np

from hiball_graph.ceiling import CeilingLayout, express_in_nominal_fit_frame, nominal_map


def uniform_in_ball(rng: np.random.Generator, n: int, radius_m: float) -> np.ndarray:
    """n points uniformly distributed inside a ball of the given radius (n, 3)."""
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = radius_m * rng.uniform(0.0, 1.0, n) ** (1.0 / 3.0)
    return d * r[:, None]


def simulated_real_ceiling(
    layout: CeilingLayout,
    rng: np.random.Generator,
    strip_end_radius_m: float = 0.010,
    led_radius_m: float = 0.001,
) -> np.ndarray:
    """True LED positions (n_leds, 3) in their nominal-fit frame, indexed by chain address."""
    nominal = nominal_map(layout)
    k = layout.leds_per_strip
    strips = nominal.reshape(layout.n_strips, k, 3)  # chain order: a strip is k consecutive ids
    first = strips[:, 0] + uniform_in_ball(rng, layout.n_strips, strip_end_radius_m)
    last = strips[:, -1] + uniform_in_ball(rng, layout.n_strips, strip_end_radius_m)
    direction = last - first
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    centre = 0.5 * (first + last)
    offsets = (np.arange(k) - (k - 1) / 2.0) * layout.pitch_m
    leds = centre[:, None, :] + offsets[None, :, None] * direction[:, None, :]
    leds = leds.reshape(-1, 3) + uniform_in_ball(rng, layout.n_leds, led_radius_m)
    return express_in_nominal_fit_frame(leds, nominal)

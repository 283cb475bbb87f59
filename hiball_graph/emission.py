"""Apparent emission point of an LED that is not a point (thesis §6.1, figure 6.1).

The thesis assumes that every sighting of an LED, whatever the direction it is seen from, points
at one and the same point. A dome lens or a die recessed in its package breaks that: the light
seems to leave from a point that moves with the viewing direction. The estimators' model of it
(``--led-model``) is the first-order one:

    a = p + k P d,   d = (c - p) / |c - p|,   P = I - n n^T,

where p is the LED's position (W, m; the point seen head-on, along its emission axis), c the lens
centre that sees it (W, m), d the unit viewing direction from the LED toward that lens, n the
LED's emission axis (unit, W; straight down, -z of the ceiling frame, for a ceiling grid), P d
the component of d in the LED's plane (its length is the sine of the angle off the axis) and k
the LED's coefficient (m, signed: k > 0 moves the apparent point toward the viewer). k = 0 is a
point LED. The coefficient may be shared by every LED, by the 8 LEDs of a strip or be one per LED
(``calibration.led_model``).

Jacobians (analytic), with D = (I - d d^T) / |c - p| the derivative of d with respect to c:
d a / d p = I - k P D, d a / d c = k P D, d a / d k = P d.

Frames: everything in W (the ceiling frame of the map). Units: m. The simulator implements its
own (richer) truth model in ``simulate.led_emission``; a test holds the two together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LED_AXIS_W", "ApparentPoints", "apparent_points", "in_plane_direction"]

LED_AXIS_W = np.array([0.0, 0.0, -1.0])  # emission axis of a ceiling LED in W: straight down


@dataclass(frozen=True)
class ApparentPoints:
    """Apparent points a (N, 3) and, when asked, d a / d p (N, 3, 3), d a / d c (N, 3, 3) and
    d a / d k (N, 3)."""

    a: np.ndarray
    J_p: np.ndarray | None = None
    J_c: np.ndarray | None = None
    J_k: np.ndarray | None = None


def _plane_projector(axis: np.ndarray) -> np.ndarray:
    n = np.asarray(axis, dtype=float).reshape(3)
    n = n / np.linalg.norm(n)
    return np.eye(3) - np.outer(n, n)


def in_plane_direction(p: np.ndarray, c: np.ndarray, axis: np.ndarray = LED_AXIS_W) -> np.ndarray:
    """P d (N, 3): the component in the LED's plane of the unit direction from LEDs p (N, 3)
    toward lens centres c (N, 3), both in W (dimensionless; its norm is sin(angle off axis))."""
    w = np.atleast_2d(np.asarray(c, dtype=float) - np.asarray(p, dtype=float))
    d = w / np.linalg.norm(w, axis=1, keepdims=True)
    return d @ _plane_projector(axis)  # P is symmetric


def apparent_points(
    p: np.ndarray,
    k: np.ndarray | float,
    c: np.ndarray,
    axis: np.ndarray = LED_AXIS_W,
    jacobians: bool = False,
) -> ApparentPoints:
    """Apparent points a = p + k P d (module docstring) of LEDs p (N, 3) seen from lens centres
    c (N, 3) (W, m), coefficients k (N,) or scalar (m)."""
    p = np.atleast_2d(np.asarray(p, dtype=float))
    c = np.atleast_2d(np.asarray(c, dtype=float))
    k = np.broadcast_to(np.asarray(k, dtype=float), (len(p),))
    P = _plane_projector(axis)
    w = c - p
    rho = np.linalg.norm(w, axis=1)
    d = w / rho[:, None]
    Pd = d @ P
    a = p + k[:, None] * Pd
    if not jacobians:
        return ApparentPoints(a)
    D = (np.eye(3) - np.einsum("ni,nj->nij", d, d)) / rho[:, None, None]
    kPD = k[:, None, None] * np.einsum("ij,njk->nik", P, D)
    return ApparentPoints(a, np.eye(3) - kPD, kPD, Pd)

"""The goniometer rig as the estimator models it (docs/system.md: intrinsics, thesis §3.3): LED position in H.

Kinematics (the same convention as ``hiball_graph.simulate.goniometer``, which implements it
independently as a chain of rigid transforms; a test checks that both agree):

- Lab frame G: the elevation axis is G's y axis through G's origin. The LED is fixed in G at
  L_G = (delta, 0, d): it was aligned, as in thesis §3.3, onto the azimuth axis at zero elevation,
  at distance d from the head origin.
- The elevation motor turns the azimuth stage by phi about y_G: p_E = Ry(phi) p_G.
- The azimuth axis is parallel to z_E through o = (delta, 0, 0)_E: delta is the distance between the
  two axes along their common perpendicular (0 when they cross). The head is mounted with H's z on
  the azimuth axis and H's origin at the foot of that perpendicular; the azimuth motor turns it by
  theta: p_H = Rz(theta) (p_E - o).

Hence p_H(theta, phi, d, delta) = Rz(theta) (Ry(phi) L_G - o) = p0 + delta g with

    p0 = d (sin phi cos theta, sin phi sin theta, cos phi),
    g  = Rz(theta) (cos phi - 1, 0, -sin phi).

phi is the LED's angle from the head's +z axis (0: the LED on the azimuth axis, seen by lens 0),
theta its azimuth about +z. The LED moves off the pure-rotation position by |delta g| = 2 delta
sin(phi / 2): 0.5 mm of offset moves it by up to ~0.8 mm at phi = 110 deg, i.e. 1.3 mrad at 0.6 m.
A component of the offset along the azimuth axis is a shift of H's origin (absorbed by the lens
centres) and one along the elevation axis a shift of the LED: only delta is observable.
"""

from __future__ import annotations

import numpy as np

__all__ = ["led_in_head", "led_in_head_affine"]


def led_in_head_affine(
    azimuth_rad: np.ndarray, elevation_rad: np.ndarray, distance_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(p0 (N, 3), g (N, 3)) with p_H = p0 + delta g (see module docstring), m and m/m."""
    th = np.asarray(azimuth_rad, dtype=float)
    ph = np.asarray(elevation_rad, dtype=float)
    d = np.asarray(distance_m, dtype=float)
    th, ph, d = np.broadcast_arrays(th, ph, d)
    ct, st, cp, sp = np.cos(th), np.sin(th), np.cos(ph), np.sin(ph)
    p0 = d[:, None] * np.stack([sp * ct, sp * st, cp], axis=1)
    g = np.stack([(cp - 1.0) * ct, (cp - 1.0) * st, -sp], axis=1)
    return p0, g


def led_in_head(
    azimuth_rad: np.ndarray,
    elevation_rad: np.ndarray,
    distance_m: np.ndarray,
    axis_offset_m: float = 0.0,
) -> np.ndarray:
    """LED positions in H (N, 3), m, for motor angles (rad), LED distances (m) and axis offset (m)."""
    p0, g = led_in_head_affine(azimuth_rad, elevation_rad, distance_m)
    return p0 + axis_offset_m * g

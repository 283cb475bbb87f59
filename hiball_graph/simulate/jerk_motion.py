"""A second, differently built motion generator: piecewise-constant jerk (for reporting).

The sum-of-sinusoids motion of ``simulate.trajectory`` is smooth and periodic; the trackers' process
noise was tuned on it. This generator makes motion of another kind, so that figures do not depend
on the tuning simulator: each of the six coordinates (head origin x, y, z in W; tilt a, b and yaw,
composed as in ``trajectory.Motion``: R = Rz(yaw) Exp([a, b, 0])) follows a random
piecewise-constant-jerk path: knots every 0.05-0.4 s (random), the acceleration at each knot drawn
from N(0, 1) minus a spring (of rate 1.5 speed limit / amplitude) and a damper pulling the coordinate back toward its centre, linear in
between (so the jerk is constant on each piece and the acceleration is continuous but has
corners). Each coordinate is then scaled about its centre so that the speed, the body rate and the
tilt reach 98 % of their limits (the tilt first, then the yaw for the rate) (``TrajectoryOptions``; the speed only as far as the excursions
``xy_amplitude_m`` and ``depth_amplitude_m`` allow). Exact evaluation: each piece is a cubic in time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hiball_graph.geometry import so3_exp, so3_log

__all__ = ["JerkMotion", "make_jerk_motion"]


@dataclass(frozen=True)
class JerkMotion:
    """Piecewise cubic coordinates (module docstring). knots (K,) s; per coordinate c (6: x, y,
    z, a, b, yaw) and piece k: value, rate, acceleration and jerk at the knot (6, K) each."""

    knots: np.ndarray
    value: np.ndarray
    rate: np.ndarray
    accel: np.ndarray
    jerk: np.ndarray

    def _eval(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        k = np.clip(np.searchsorted(self.knots, t, side="right") - 1, 0, len(self.knots) - 1)
        tau = t - self.knots[k]
        x, v, a, j = self.value[:, k], self.rate[:, k], self.accel[:, k], self.jerk[:, k]
        pos = x + v * tau + a * tau**2 / 2 + j * tau**3 / 6
        vel = v + a * tau + j * tau**2 / 2
        return pos.T, vel.T  # (N, 6)

    def position(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Head origin (N, 3) m and velocity (N, 3) m/s in W."""
        pos, vel = self._eval(t)
        return pos[:, :3], vel[:, :3]

    def rotation(self, t: np.ndarray) -> np.ndarray:
        """world_from_head (N, 3, 3)."""
        ang = self._eval(t)[0][:, 3:]
        tilt = np.column_stack([ang[:, 0], ang[:, 1], np.zeros(len(ang))])
        c, s = np.cos(ang[:, 2]), np.sin(ang[:, 2])
        Rz = np.zeros((len(ang), 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        return Rz @ so3_exp(tilt)

    def body_rate(self, t: np.ndarray, h: float = 1e-5) -> np.ndarray:
        """Body rate (N, 3) rad/s (central difference of the rotation)."""
        t = np.asarray(t, dtype=float)
        Ra, Rb = self.rotation(t - h), self.rotation(t + h)
        return so3_log(np.swapaxes(Ra, 1, 2) @ Rb) / (2 * h)

    def tilt(self, t: np.ndarray) -> np.ndarray:
        return np.arccos(np.clip(self.rotation(t)[:, 2, 2], -1.0, 1.0))

    def sample(self, t: np.ndarray):
        p, v = self.position(t)
        return self.rotation(t), p, v, self.body_rate(t)

    def scaled(self, centre: np.ndarray, scale: np.ndarray) -> JerkMotion:
        """Each coordinate c scaled by scale[c] about centre[c]."""
        s = np.asarray(scale, float)[:, None]
        c = np.asarray(centre, float)[:, None]
        return JerkMotion(
            self.knots, c + s * (self.value - c), s * self.rate, s * self.accel, s * self.jerk
        )


def _coordinate_path(knots: np.ndarray, rng: np.random.Generator, omega0: float):
    """One coordinate (around 0): value, rate, accel, jerk at the knots (K each)."""
    K = len(knots)
    x = np.zeros(K)
    v = np.zeros(K)
    a = np.zeros(K)
    j = np.zeros(K)
    a[0] = rng.standard_normal()
    for k in range(K - 1):
        h = knots[k + 1] - knots[k]
        # next knot's acceleration: random, minus a spring and a damper acting on the next
        # knot's state (implicit in a_next, so stable for any knot spacing)
        z = 0.7
        x_free = x[k] + v[k] * h + a[k] * h**2 / 3
        v_free = v[k] + a[k] * h / 2
        a_next = (rng.standard_normal() - omega0**2 * x_free - 2 * z * omega0 * v_free) / (
            1 + omega0**2 * h**2 / 6 + z * omega0 * h
        )
        j[k] = (a_next - a[k]) / h
        x[k + 1] = x[k] + v[k] * h + a[k] * h**2 / 2 + j[k] * h**3 / 6
        v[k + 1] = v[k] + a[k] * h + j[k] * h**2 / 2
        a[k + 1] = a_next
    return x, v, a, j


def make_jerk_motion(
    duration_s: float,
    centre: np.ndarray,
    xy_amplitude_m: float,
    depth_amplitude_m: float,
    max_speed_mps: float,
    max_rate_rad_s: float,
    max_tilt_rad: float,
    rng: np.random.Generator,
) -> JerkMotion:
    """Random piecewise-constant-jerk motion scaled to the limits (module docstring)."""
    t_end = duration_s + 1.0
    gaps = rng.uniform(0.05, 0.4, int(t_end / 0.05) + 2)
    knots = np.concatenate([[-1.0], -1.0 + np.cumsum(gaps)])
    knots = knots[knots <= t_end + 0.4]
    # spring: the excursion's time scale that lets the speed limit be reached inside it
    omega0 = 1.5 * max_speed_mps / max(xy_amplitude_m, 1e-3)
    parts = [_coordinate_path(knots, rng, omega0) for _ in range(6)]
    raw = JerkMotion(knots, *(np.array([p[i] for p in parts]) for i in range(4)))
    grid = np.arange(0.0, duration_s + 0.02, 0.01)
    pos, vel = raw._eval(grid)
    # Position: reach the speed limit, but keep the excursion inside the amplitudes.
    exc = np.max(np.abs(pos), axis=0)
    lim = np.array([xy_amplitude_m, xy_amplitude_m, depth_amplitude_m])
    s_xyz = lim / np.maximum(exc[:3], 1e-12)  # each axis to its excursion limit
    speed = np.linalg.norm(vel[:, :3] * s_xyz, axis=1).max()
    s_pos = s_xyz * min(1.0, 0.98 * max_speed_mps / max(speed, 1e-12))
    base = np.concatenate([centre, [0.0, 0.0, 0.0]])
    # Rotation: tilt coordinates to the tilt limit, then the whole rotation to the rate limit.
    s_tilt = max_tilt_rad / math.sqrt(2) / np.maximum(exc[3:5], 1e-12)
    scale = np.concatenate([s_pos, s_tilt, [1.0]])
    m = raw.scaled(np.zeros(6), scale)
    for _ in range(40):  # above the rate limit: shrink the whole rotation; below: the yaw only
        rate = np.linalg.norm(m.body_rate(grid), axis=1).max()
        f = 0.98 * max_rate_rad_s / max(rate, 1e-12)
        if abs(f - 1.0) < 0.005:
            break
        scale = scale * (np.array([1, 1, 1, f, f, f]) if f < 1 else np.array([1] * 5 + [f]))
        m = raw.scaled(np.zeros(6), scale)
    # shift to the centre (positions only)
    return JerkMotion(m.knots, m.value + base[:, None], m.rate, m.accel, m.jerk)

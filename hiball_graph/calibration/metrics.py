"""Quality measures of a calibration: sighting residuals and the bar metric (thesis §4.2.4, docs/system.md: validation).

- Residual of a sighting: predicted ideal (u, v) - measured ideal (u, v), normalized LEPD units;
  divided by the sighting's sigma it is the whitened residual (dimensionless). As an angle:
  du / fx and dv / fy (rad), reported in µrad.
- Bar metric: for every bar position and plate orientation, and every station pair (a, b) with
  a known length, | known - || t_a - t_b || | (m), from the estimated head poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hiball_graph.calibration.problem import CampaignData
from hiball_graph.head import N_VIEWS, project


def sighting_residuals(
    data: CampaignData, R: np.ndarray, t: np.ndarray, leds: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(residuals (N, 2) normalized units, depth (N,) m) of every sighting at an estimate."""
    if data.n_sightings == 0:
        return np.zeros((0, 2)), np.zeros(0)
    pr = project(data.head, data.view, R[data.pose_index], t[data.pose_index], leds[data.led_id])
    return pr.uv - data.uv, pr.depth


def per_view_rms(
    data: CampaignData, residuals: np.ndarray, mask: np.ndarray
) -> list[dict[str, float | int]]:
    """Per view: count, RMS in normalized units, in µrad, and of the whitened residual."""
    out = []
    for v in range(N_VIEWS):
        m = mask & (data.view == v)
        n = int(m.sum())
        if n == 0:
            out.append({"view": v, "n": 0, "rms": None, "rms_urad": None, "rms_whitened": None})
            continue
        r = residuals[m]
        ang = r / np.array([data.head.fx[v], data.head.fy[v]])
        w = r / data.sigma[m]
        out.append(
            {
                "view": v,
                "n": n,
                "rms": float(np.sqrt(np.mean(r**2))),
                "rms_urad": float(1e6 * np.sqrt(np.mean(ang**2))),
                "rms_whitened": float(np.sqrt(np.mean(w**2))),
            }
        )
    return out


@dataclass(frozen=True)
class BarMetric:
    """Bar metric over all placements: one row per (bar position, orientation, station pair)."""

    bar_position: np.ndarray  # (K,)
    orientation_deg: np.ndarray  # (K,)
    station_a: np.ndarray  # (K,)
    station_b: np.ndarray  # (K,)
    known_m: np.ndarray  # (K,)
    estimated_m: np.ndarray  # (K,)

    @property
    def error_m(self) -> np.ndarray:
        return np.abs(self.known_m - self.estimated_m)

    @property
    def n(self) -> int:
        return len(self.known_m)

    def max_m(self) -> float | None:
        return float(self.error_m.max()) if self.n else None

    def rms_m(self) -> float | None:
        return float(np.sqrt(np.mean(self.error_m**2))) if self.n else None

    def scale_factor(self) -> float | None:
        """eta = mean(known / estimated) (1 if perfect); None without bar pairs."""
        return float(np.mean(self.known_m / self.estimated_m)) if self.n else None

    def per_pair(self) -> list[dict]:
        out = []
        for a, b in sorted(set(zip(self.station_a.tolist(), self.station_b.tolist()))):
            m = (self.station_a == a) & (self.station_b == b)
            e = self.error_m[m]
            out.append(
                {
                    "stations": [a, b],
                    "known_m": float(self.known_m[m][0]),
                    "n": int(m.sum()),
                    "max_m": float(e.max()),
                    "rms_m": float(np.sqrt(np.mean(e**2))),
                    "mean_signed_m": float(np.mean(self.estimated_m[m] - self.known_m[m])),
                }
            )
        return out


def bar_metric(data: CampaignData, t: np.ndarray) -> BarMetric:
    """Bar metric of head translations ``t`` (P, 3) (docs/system.md: validation)."""
    rows = []
    on_bar = np.flatnonzero(data.bar_position >= 0)
    groups: dict[tuple[int, int], dict[int, int]] = {}
    for i in on_bar:
        key = (int(data.bar_position[i]), int(data.orientation_deg[i]))
        groups.setdefault(key, {})[int(data.station[i])] = int(i)
    for (pos, ori), stations in sorted(groups.items()):
        for (a, b), length in sorted(data.bar_lengths.items()):
            if a in stations and b in stations:
                d = float(np.linalg.norm(t[stations[a]] - t[stations[b]]))
                rows.append((pos, ori, a, b, length, d))
    arr = np.array(rows, dtype=float).reshape(-1, 6)
    return BarMetric(
        arr[:, 0].astype(np.int64),
        arr[:, 1].astype(np.int64),
        arr[:, 2].astype(np.int64),
        arr[:, 3].astype(np.int64),
        arr[:, 4],
        arr[:, 5],
    )


def scale_factor_gradient(data: CampaignData, t: np.ndarray) -> np.ndarray:
    """(P, 3) derivative of eta = mean(known / ||t_a - t_b||) (``BarMetric.scale_factor``) with
    respect to every head translation ``t`` (P, 3) (zero off the bar; zeros without bar pairs)."""
    grad = np.zeros_like(np.asarray(t, dtype=float))
    pairs = []
    groups: dict[tuple[int, int], dict[int, int]] = {}
    for i in np.flatnonzero(data.bar_position >= 0):
        key = (int(data.bar_position[i]), int(data.orientation_deg[i]))
        groups.setdefault(key, {})[int(data.station[i])] = int(i)
    for _, stations in sorted(groups.items()):
        for (a, b), length in sorted(data.bar_lengths.items()):
            if a in stations and b in stations:
                pairs.append((stations[a], stations[b], length))
    for ia, ib, length in pairs:
        d = t[ia] - t[ib]
        r = float(np.linalg.norm(d))
        g = -length / r**3 * d / len(pairs)  # d(length / r) / d t_a
        grad[ia] += g
        grad[ib] -= g
    return grad


def residual_vectors_world(
    data: CampaignData, R: np.ndarray, t: np.ndarray, leds: np.ndarray, mask: np.ndarray
) -> np.ndarray:
    """Per sighting of ``mask``: the displacement (m, W) at the LED's distance between the
    measured ray and the ray to the estimated LED (a residual drawn where the LED is)."""
    from hiball_graph.head import backproject

    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return np.zeros((0, 3))
    Ri, ti = R[data.pose_index[idx]], t[data.pose_index[idx]]
    p = leds[data.led_id[idx]]
    o, d_meas = backproject(data.head, data.view[idx], data.uv[idx])
    p_H = np.einsum("nji,nj->ni", Ri, p - ti)
    rng = np.linalg.norm(p_H - o, axis=1)
    q_H = o + d_meas * rng[:, None]
    return np.einsum("nij,nj->ni", Ri, q_H - p_H)

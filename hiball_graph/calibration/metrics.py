"""Quality measures of a calibration's sightings (the bar metric is ``hiball_graph.bar``).

- Residual of a sighting: predicted ideal (u, v) - measured ideal (u, v), normalized LEPD units;
  divided by the sighting's sigma it is the whitened residual (dimensionless). As an angle:
  du / fx and dv / fy (rad), reported in µrad.
"""

from __future__ import annotations

import numpy as np

from hiball_graph.calibration.problem import CampaignData
from hiball_graph.head import N_VIEWS, HeadModel, backproject, project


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


def residual_vectors_world(
    data: CampaignData,
    R: np.ndarray,
    t: np.ndarray,
    leds: np.ndarray,
    mask: np.ndarray,
    points: np.ndarray | None = None,
    head: HeadModel | None = None,
) -> np.ndarray:
    """Per sighting of ``mask``: the displacement (m, W) at the LED's distance between the
    measured ray and the ray to the estimated LED (a residual drawn where the LED is).
    ``points`` (N, 3): each sighting's own point instead (an apparent point,
    ``calibration.led_model``); ``head``: another head than the data's (a refined one)."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return np.zeros((0, 3))
    Ri, ti = R[data.pose_index[idx]], t[data.pose_index[idx]]
    p = leds[data.led_id[idx]] if points is None else points[idx]
    o, d_meas = backproject(head or data.head, data.view[idx], data.uv[idx])
    p_H = np.einsum("nji,nj->ni", Ri, p - ti)
    rng = np.linalg.norm(p_H - o, axis=1)
    q_H = o + d_meas * rng[:, None]
    return np.einsum("nij,nj->ni", Ri, q_H - p_H)

"""The gate at the initial guess: sightings that cannot be the LED they name (docs/calibration_report.md: robustness).

Before any solve, every sighting is compared with what the initial guess predicts: the LED at
its nominal position, seen from its pose's initial guess re-fitted robustly on the nominal map
(``resection.refine_pose`` with a Huber weight, so that a few reflections among a pose's
sightings do not drag the pose, and hence every other sighting, off). What the prediction may
miss is known: the LED may lie anywhere within its installation tolerance of the nominal
position (the LED prior, σ_L per axis) and the reading has its own σ. So the predicted residual
of a sighting has the covariance

    S = diag(σ_u², σ_v²) + σ_L² J_L J_Lᵀ      (J_L: d(u, v)/d(LED), 2 x 3, at the guess)

and its Mahalanobis distance d = sqrt(rᵀ S⁻¹ r) is the number of "installation sigmas" it is
off. A sighting with d > ``gate_sigma`` (default 5: the ½ in tolerance is 3 σ_L, so an inlier
sits below ~3 plus the pose guess's error), or whose LED is behind its view or nearer than
``MIN_DEPTH_M`` to its camera plane, is held out of the first solve. The gate is not final: a
held-out sighting that fits the solution is re-admitted (``solve``). Reflections that land
within the gate (a few % of them, in a ~5 σ_L window around the true image) are left to the
robust first solve and the rejection.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hiball_graph.calibration.problem import CampaignData
from hiball_graph.head import project
from hiball_graph.resection import refine_pose

__all__ = ["MIN_DEPTH_M", "Gate", "initial_gate", "residual_distance"]

MIN_DEPTH_M = 0.1  # an LED nearer than this to a view's camera plane is not a ceiling LED
REFIT_HUBER_K = 2.0  # Huber threshold of the robust pose re-fit, in sigma of S


@dataclass(frozen=True)
class Gate:
    """``bad`` (N,) held out of the first solve; ``distance`` (N,) Mahalanobis d at the guess
    (inf behind the camera); ``depth`` (N,) m; the start poses R (P, 3, 3), t (P, 3) after the
    robust re-fit, and ``refitted`` (P,) which poses moved."""

    bad: np.ndarray
    distance: np.ndarray
    depth: np.ndarray
    R: np.ndarray
    t: np.ndarray
    refitted: np.ndarray
    threshold: float

    def reason(self, n: int) -> str:
        if self.depth[n] < MIN_DEPTH_M:
            return f"initial gate: LED {self.depth[n]:.3g} m from the camera plane"
        return (
            f"initial gate: {self.distance[n]:.1f} installation sigmas from the prediction "
            f"(> {self.threshold:g})"
        )


def residual_distance(
    data: CampaignData,
    R: np.ndarray,
    t: np.ndarray,
    leds: np.ndarray,
    led_sigma_m: float,
    rows: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d (K,), depth (K,), sqrt(diag S) (K, 2)) of the sightings ``rows`` (default all) at poses
    (R, t) and LEDs ``leds`` (n, 3): d = sqrt(rᵀ S⁻¹ r), S as in the module docstring."""
    rows = np.arange(data.n_sightings) if rows is None else np.asarray(rows)
    pi = data.pose_index[rows]
    pr = project(data.head, data.view[rows], R[pi], t[pi], leds[data.led_id[rows]], jacobians=True)
    r = pr.uv - data.uv[rows]
    J = pr.J_point
    S = led_sigma_m**2 * np.einsum("nak,nbk->nab", J, J)
    S[:, 0, 0] += data.sigma[rows, 0] ** 2
    S[:, 1, 1] += data.sigma[rows, 1] ** 2
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] ** 2
    q = (
        S[:, 1, 1] * r[:, 0] ** 2 - 2 * S[:, 0, 1] * r[:, 0] * r[:, 1] + S[:, 0, 0] * r[:, 1] ** 2
    ) / det
    d = np.sqrt(np.maximum(q, 0.0))
    d = np.where((pr.depth > 0) & np.isfinite(d), d, np.inf)
    return d, pr.depth, np.sqrt(np.stack([S[:, 0, 0], S[:, 1, 1]], axis=1))


def initial_gate(data: CampaignData, led_sigma_m: float, gate_sigma: float | None) -> Gate:
    """The gate of the module docstring (``gate_sigma`` None or 0: nothing held out, but the
    poses are still re-fitted)."""
    R, t = data.initial_R.copy(), data.initial_t.copy()
    P = data.n_poses
    refitted = np.zeros(P, dtype=bool)
    order = np.argsort(data.pose_index, kind="stable")
    bounds = np.searchsorted(data.pose_index[order], np.arange(P + 1))
    d, depth, s_eff = residual_distance(data, R, t, data.nominal_leds, led_sigma_m)
    for i in range(P):
        idx = order[bounds[i] : bounds[i + 1]]
        ok = idx[np.isfinite(d[idx])]
        if len(ok) < 4:
            continue
        res = refine_pose(
            data.head,
            data.view[ok],
            data.uv[ok],
            s_eff[ok],
            data.nominal_leds[data.led_id[ok]],
            R[i],
            t[i],
            huber_k=REFIT_HUBER_K,
        )
        if res.converged:
            R[i], t[i] = res.R, res.t
            refitted[i] = True
    rows = np.flatnonzero(refitted[data.pose_index])
    if len(rows):
        d[rows], depth[rows], _ = residual_distance(
            data, R, t, data.nominal_leds, led_sigma_m, rows
        )
    bad = depth < MIN_DEPTH_M
    threshold = float(gate_sigma) if gate_sigma else np.inf
    bad |= d > threshold
    return Gate(bad, d, depth, R, t, refitted, threshold)

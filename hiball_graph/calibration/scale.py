"""The bar's scale factor, its uncertainty and whether it can be applied (docs/calibration_report.md: the bar scale).

With ``bar="free"`` (thesis §5.2) the map is multiplied by eta = mean(known / estimated station
distance) over every station pair of every placement (``bar.BarMetric.scale_factor``). The
estimated distances are functions of the solved poses, so eta is an estimate, and its variance
has three parts:

- the poses' own uncertainty, propagated through eta's gradient (``frame.py``; correlated with
  the map, which the LED covariances keep);
- the bar's translation play: each placement puts the head within ``play`` (peak to peak, per
  axis, taken as uniform: variance play²/12 per axis) of where the station is; independent per
  pose, so Var = Σ_i |∂eta/∂t_i|² play²/12;
- what the bar's own distances show beyond that model: with v_k the predicted variance of the
  k-th distance (poses + play), χ²/dof = Σ (eta d_k - L_k)² / v_k / (K - 1); when it exceeds 1
  the whole variance is multiplied by it (Birge ratio), and when an *affine* scale (eta along the
  bar's direction φ: 1 + a cos 2φ + b sin 2φ) fits the relative errors significantly better than
  the isotropic one, the anisotropy a² + b² (less its own noise) is added: an isotropic eta
  cannot be right along every direction by more than that.

The scale is applied only when it is plausible: |eta - 1| <= ``SCALE_LIMIT`` (the nominal map and
the head's focal lengths fix the scale to far better than 1 %: beyond, the head model, the bar
lengths or the poses are wrong) and the bar's distances after scaling leave an unexplained RMS
τ of at most ``BAR_EXCESS_LIMIT`` (half the 0.5 mm requirement): τ is what must be added (in
quadrature) to every distance's predicted sigma for the errors to fit it, beyond three standard
deviations of chi-square's own sampling noise (``unexplained_rms``).
Otherwise the map keeps the solver's scale and the calibration is not usable. Without
covariances (``covariance="none"``) the distances cannot be judged (no predicted variance): only
the first test applies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hiball_graph.bar import BarMetric
from hiball_graph.calibration.covariance import LedInformation

__all__ = ["BAR_EXCESS_LIMIT", "SCALE_LIMIT", "BarEvidence", "ScaleDecision", "bar_evidence"]

SCALE_LIMIT = 0.01  # |eta - 1| above this: the scale is implausible
BAR_EXCESS_LIMIT = 0.25e-3  # m, unexplained bar RMS above this: the bar's fit is implausible


@dataclass(frozen=True)
class BarEvidence:
    """What the bar's distances say, after a scale ``eta``: errors e_k = eta d_k - L_k (K,) m,
    their predicted variance v_k (K,) m² (poses + play), chi²/dof, the unexplained RMS
    (m, play and pose noise removed in quadrature), the affine anisotropy (relative) and the
    number of bar positions with a complete pair."""

    errors_m: np.ndarray
    predicted_var_m2: np.ndarray
    chi2_dof: float
    excess_rms_m: float
    anisotropy: float
    anisotropy_sigma: float
    n_positions: int

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.errors_m**2))) if len(self.errors_m) else float("nan")

    def to_dict(self) -> dict:
        return {
            "rms_mm": 1e3 * self.rms_m,
            "predicted_rms_mm": 1e3 * float(np.sqrt(np.mean(self.predicted_var_m2)))
            if len(self.errors_m)
            else None,
            "chi2_per_dof": self.chi2_dof,
            "excess_rms_mm": 1e3 * self.excess_rms_m,
            "anisotropy": self.anisotropy,
            "anisotropy_sigma": self.anisotropy_sigma,
            "n_positions": self.n_positions,
        }


@dataclass(frozen=True)
class ScaleDecision:
    """eta and whether it is applied (and why not); its sigma (None without covariances) and
    the parts it is made of (variances, relative²)."""

    eta: float | None
    applied: bool
    reason: str
    sigma: float | None
    var_parts: dict[str, float]
    evidence: BarEvidence | None


def _distance_variances(metric: BarMetric, t: np.ndarray, R: np.ndarray, info) -> np.ndarray:
    """(K,) variance of each estimated station distance from the poses' covariance."""
    K = metric.n_pairs
    if info is None or K == 0:
        return np.zeros(K)
    idx = np.zeros((K, 6), dtype=np.int64)
    val = np.zeros((K, 6))
    for k, (ia, ib) in enumerate(zip(metric.index_a, metric.index_b)):
        d = t[ib] - t[ia]
        n = d / np.linalg.norm(d)
        oa, ob = info.pose_offsets.get(int(ia)), info.pose_offsets.get(int(ib))
        if oa is None or ob is None:
            continue
        idx[k] = np.r_[oa + 3 : oa + 6, ob + 3 : ob + 6]
        val[k] = np.r_[-(R[ia].T @ n), R[ib].T @ n]  # tangent v moves t by R v
    S = info.Sigma_pp[idx[:, :, None], idx[:, None, :]]
    return np.einsum("ki,kij,kj->k", val, S, val)


def _direction_angles(metric: BarMetric, t: np.ndarray) -> np.ndarray:
    d = t[metric.index_b] - t[metric.index_a]
    return np.arctan2(d[:, 1], d[:, 0])


def unexplained_rms(e: np.ndarray, v: np.ndarray, k_eff: int) -> float:
    """τ (m): the RMS that must be added to every distance's predicted sigma (variance v + τ²)
    for the errors e to be explained, beyond 3 standard deviations of chi-square's own sampling
    noise: the smallest τ with mean(e² / (v + τ²)) <= c = 1 + 3 sqrt(2 / k_eff) (k_eff
    independent distances: 3 per placement of 4 stations). Precision-weighted, so a few
    distances between weakly determined poses do not dominate."""
    c = 1 + 3 * math.sqrt(2 / k_eff)

    def chi(t2: float) -> float:
        return float(np.mean(e**2 / (v + t2)))

    if chi(0.0) <= c:
        return 0.0
    lo, hi = 0.0, max(float(np.mean(e**2)), 1e-30)
    while chi(hi) > c:
        hi *= 4
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if chi(mid) > c else (lo, mid)
    return math.sqrt(hi)


def bar_evidence(
    metric: BarMetric, eta: float, t: np.ndarray, R: np.ndarray, info, play_m: float
) -> BarEvidence:
    """``BarEvidence`` of ``metric`` (poses t (P, 3), R (P, 3, 3) of the solver, unscaled)
    after the scale ``eta``; ``info`` (LedInformation or None) for the poses' covariance."""
    K = metric.n_pairs
    n_pos = len(set(metric.bar_position.tolist()))
    if K == 0:
        e = np.zeros(0)
        return BarEvidence(e, e, float("nan"), float("nan"), float("nan"), float("nan"), n_pos)
    e = eta * metric.estimated_m - metric.known_m
    v = eta**2 * _distance_variances(metric, t, R, info) + 2 * play_m**2 / 12
    chi2 = float(np.sum(e**2 / v) / max(K - 1, 1))
    n_placements = len(set(zip(metric.bar_position.tolist(), metric.orientation_deg.tolist())))
    excess = unexplained_rms(e, v, max(3 * n_placements - 1, 1))
    # affine: relative errors against 1, cos 2φ, sin 2φ (weighted least squares)
    rel = e / metric.known_m
    w = metric.known_m**2 / v
    phi = _direction_angles(metric, t)
    X = np.stack([np.ones(K), np.cos(2 * phi), np.sin(2 * phi)], axis=1)
    A = X.T @ (X * w[:, None])
    try:
        cov = np.linalg.inv(A) * max(chi2, 1.0)
        coef = cov @ (X.T @ (w * rel)) / max(chi2, 1.0)
        aniso = float(np.hypot(coef[1], coef[2]))
        aniso_sigma = float(np.sqrt(max(0.5 * (cov[1, 1] + cov[2, 2]), 0.0)))
    except np.linalg.LinAlgError:  # every bar along one direction: no anisotropy to see
        aniso, aniso_sigma = 0.0, float("inf")
    return BarEvidence(e, v, chi2, excess, aniso, aniso_sigma, n_pos)


def decide_scale(
    metric: BarMetric,
    t: np.ndarray,
    R: np.ndarray,
    info: LedInformation | None,
    var_prop: float | None,
    play_m: float,
) -> ScaleDecision:
    """The scale decision of the module docstring for the solver's poses (t, R) and the
    propagated variance of eta (``var_prop``, None without covariances)."""
    eta = metric.scale_factor()
    if eta is None:
        return ScaleDecision(None, False, "no bar pair", None, {}, None)
    ev = bar_evidence(metric, eta, t, R, info, play_m)
    grad = metric.scale_factor_gradient(t)
    parts = {"poses": var_prop or 0.0, "play": float(np.sum(grad**2)) * play_m**2 / 12}
    var = parts["poses"] + parts["play"]
    if ev.chi2_dof > 1:
        parts["birge"] = var * (ev.chi2_dof - 1)
        var *= ev.chi2_dof
    extra = ev.anisotropy**2 - 4 * ev.anisotropy_sigma**2
    if np.isfinite(extra) and extra > 0:  # significant at 2 sigma: what an affine fit shows
        parts["anisotropy"] = ev.anisotropy**2 - ev.anisotropy_sigma**2
        var += parts["anisotropy"]
    sigma = math.sqrt(var) if var_prop is not None else None
    problems = []
    if abs(eta - 1) > SCALE_LIMIT:
        problems.append(f"scale factor {eta:.6g} is more than {100 * SCALE_LIMIT:g} % from 1")
    if info is not None and ev.excess_rms_m > BAR_EXCESS_LIMIT:  # needs the poses' covariance
        problems.append(
            f"the bar's distances leave {1e3 * ev.excess_rms_m:.3f} mm RMS unexplained after "
            f"scaling (> {1e3 * BAR_EXCESS_LIMIT:g} mm)"
        )
    if problems:
        return ScaleDecision(eta, False, "not applied: " + "; ".join(problems), sigma, parts, ev)
    return ScaleDecision(eta, True, "applied", sigma, parts, ev)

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
- what the bar's own distances show beyond that model:
  - the bar's own lengths: a station a little off its nominal place makes every distance to it
    wrong by the same amount at every placement, so the errors' mean per station pair shows the
    stations' errors; under a random model of them (each station off by N(0, σ²), σ estimated
    from those means) their effect on eta, which no averaging over placements removes, is
    added (``_station_lengths``);
  - with v_k the predicted variance of the k-th distance (poses + play), χ²/dof of the errors
    less their station-pair means; when it exceeds 1 the variance above is multiplied by it
    (Birge ratio);
  - when an *affine* scale (eta along the bar's direction φ: 1 + a cos 2φ + b sin 2φ) fits the
    relative errors significantly better than the isotropic one, the anisotropy a² + b² (less
    its own noise) is added: an isotropic eta cannot be right along every direction by more
    than that.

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
    (m, play and pose noise removed in quadrature), the affine anisotropy (relative), the
    number of bar positions with a complete pair, and the bar's own station errors (their
    estimated sigma, m, and the variance of eta they cause) (``bar_evidence``)."""

    errors_m: np.ndarray
    predicted_var_m2: np.ndarray
    chi2_dof: float
    excess_rms_m: float
    anisotropy: float
    anisotropy_sigma: float
    n_positions: int
    station_sigma_m: float = 0.0  # the bar's stations off their nominal places (estimated)
    station_var_eta: float = 0.0  # what that does to eta (relative²)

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
            "station_sigma_mm": 1e3 * self.station_sigma_m,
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


def _station_lengths(metric: BarMetric, e: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The bar's own length errors, seen in the distances' errors e (K,) m (module docstring):
    (the systematic error of each station pair, (K,) m, the stations' estimated error
    variance σ² m² and the variance it gives eta, relative²). A station s sits δ_s off its
    nominal place, δ_s ~ N(0, σ²): pair (a, b) is off by δ_b - δ_a at every placement. After
    eta (Σ e_k / L_k = 0) the pair means are m = M δ + noise, M = D - L gᵀ (D the difference
    operator, g = Σ_pairs n D / L / N), and eta is biased by gᵀ δ: σ² from E|m|² =
    σ² tr(MᵀM) + Σ se², Var = σ² |g|². A bar whose errors are proportional to the station
    positions (a long bar) is a scale error nothing shows; the random model infers its size
    from the rest."""
    pairs = list(zip(metric.station_a.tolist(), metric.station_b.tolist()))
    types = sorted(set(pairs))
    stations = sorted({s for ab in types for s in ab})
    T, S = len(types), len(stations)
    idx = np.array([types.index(ab) for ab in pairs])
    n = np.bincount(idx, minlength=T).astype(float)
    m = np.bincount(idx, weights=e, minlength=T) / n
    resid = e - m[idx]
    se2 = np.bincount(idx, weights=resid**2, minlength=T) / np.maximum(n * (n - 1), 1)
    L = np.array([metric.known_m[idx == k][0] for k in range(T)])
    D = np.zeros((T, S))
    for k, (a, b) in enumerate(types):
        D[k, stations.index(b)] += 1.0
        D[k, stations.index(a)] -= 1.0
    g = (n / L) @ D / n.sum()
    M = D - np.outer(L, g)
    tr = float(np.trace(M.T @ M))
    if tr <= 1e-12 or T < 2:  # one station pair: nothing to compare
        return m[idx], 0.0, 0.0
    var_st = max(0.0, float(m @ m - se2.sum())) / tr
    return m[idx], var_st, var_st * float(g @ g)


ANISOTROPY_CHI2 = 9.21  # chi-square, 2 dof, 1 %: the affine terms are significant beyond it


def _anisotropy(metric: BarMetric, r: np.ndarray, v: np.ndarray, t: np.ndarray, chi2: float):
    """(A, var): the significant anisotropy of the relative errors r / L, A² the part of
    a² + b² (the weighted least-squares fit of 1, cos 2φ, sin 2φ, φ the bar's direction) beyond
    its own noise (tr of its covariance, scaled by the Birge ratio), when the pair (a, b) is
    significant (chi-square with its covariance > ``ANISOTROPY_CHI2``), else 0; var = that
    noise. A direction no bar lies along (a cross of two directions: sin 2φ = 0) has a huge
    variance and adds nothing."""
    K = len(r)
    rel = r / metric.known_m
    w = metric.known_m**2 / v
    phi = _direction_angles(metric, t)
    X = np.stack([np.ones(K), np.cos(2 * phi), np.sin(2 * phi)], axis=1)
    try:
        cov = np.linalg.pinv(X.T @ (X * w[:, None])) * max(chi2, 1.0)
    except np.linalg.LinAlgError:
        return 0.0, 0.0
    coef = cov @ (X.T @ (w * rel)) / max(chi2, 1.0)
    ab, C = coef[1:], cov[1:, 1:]
    q = float(ab @ np.linalg.pinv(C) @ ab)
    noise = float(np.trace(C))
    if q <= ANISOTROPY_CHI2:
        return 0.0, noise
    return math.sqrt(max(0.0, float(ab @ ab) - noise)), noise


def bar_evidence(
    metric: BarMetric, eta: float, t: np.ndarray, R: np.ndarray, info, play_m: float
) -> BarEvidence:
    """``BarEvidence`` of ``metric`` (poses t (P, 3), R (P, 3, 3) of the solver, unscaled)
    after the scale ``eta``; ``info`` (LedInformation or None) for the poses' covariance. The
    chi-square, the unexplained RMS and the affine fit use the errors less each station pair's
    systematic part (``_station_lengths``: the bar's own length errors, not the map's)."""
    K = metric.n_pairs
    n_pos = len(set(metric.bar_position.tolist()))
    if K == 0:
        e = np.zeros(0)
        nan = float("nan")
        return BarEvidence(e, e, nan, nan, nan, nan, n_pos)
    e = eta * metric.estimated_m - metric.known_m
    v = eta**2 * _distance_variances(metric, t, R, info) + 2 * play_m**2 / 12
    sysm, var_st, var_eta_st = _station_lengths(metric, e)
    r = e - sysm
    n_types = len(set(zip(metric.station_a.tolist(), metric.station_b.tolist())))
    chi2 = float(np.sum(r**2 / v) / max(K - n_types, 1))
    n_placements = len(set(zip(metric.bar_position.tolist(), metric.orientation_deg.tolist())))
    excess = unexplained_rms(r, v, max(3 * n_placements - n_types, 1))
    aniso, aniso_var = _anisotropy(metric, r, v, t, chi2)
    return BarEvidence(
        e, v, chi2, excess, aniso, math.sqrt(aniso_var), n_pos, math.sqrt(var_st), var_eta_st
    )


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
    if ev.station_var_eta > 0:
        parts["bar lengths"] = ev.station_var_eta
        var += ev.station_var_eta
    if np.isfinite(ev.anisotropy) and ev.anisotropy > 0:  # significant: what an affine fit shows
        parts["anisotropy"] = ev.anisotropy**2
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

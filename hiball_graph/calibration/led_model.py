"""LEDs that are not points, in the ceiling calibration (thesis §6.1, figure 6.1).

Model (``hiball_graph.emission``): sighting n of LED j is the projection of its apparent point
a = p_j + k_g(j) P d_n, d_n the unit direction from the LED to the lens centre of the view (W),
P d_n its component in the ceiling plane (the emission axis is -z of the map's frame). The
coefficients k (m) are variables ``E(g)`` of the bundle adjustment, one per group g:

- ``point``: no coefficient (the default; GTSAM's C++ projection factors);
- ``shared``: one coefficient for every LED;
- ``strip``: one per strip of 8 LEDs (``CeilingLayout.strip_of``);
- ``led``: one per LED.

Each coefficient has a weak prior N(0, ``prior_sigma_m``²) (10 mm by default), which only keeps
a group whose LEDs are seen from too narrow a cone of directions determined.

Two tests say whether the data show non-point LEDs (``docs/led_model.md``):

- ``score_test``: after a point-LED fit (head held), the score test of one shared coefficient:
  the whitened residuals' component along d uv / d k, once the LEDs and the poses have absorbed
  what they can (a shared k is mostly an LED depth bias, k cos(angle off axis), that moves the
  poses; what is left is its variation with the viewing angle). It needs one pass over the
  sightings and two solves with the Schur information the covariances already computed, and
  gives the one-step estimate of k with its sigma. The figure plots, against sin(angle off
  axis), the residual along d uv / d k (binned) beside what k_hat would leave.
- ``likelihood_ratio``: with a non-point model fitted, the same used sightings are solved again
  with point LEDs (warm start); LR = 2 (cost_point - cost_model) is chi-square with q degrees of
  freedom (q = number of coefficients) under point LEDs. The statistic is divided by the model
  fit's reduced chi-square when that exceeds 1, so understated sigmas do not make it fire.

Both fire at ``alpha`` (default 1e-3); their false-alarm rates, measured on simulated point-LED
campaigns, are in docs/led_model.md (``tools/bench_beyond.py``).

Model selection (``LedModelSelection``, ``CalibrationOptions.led_model_select``, on by default):
a non-point model is kept only when its likelihood ratio fires. Otherwise the data do not show
non-point LEDs at the stated level, and the map is the point-LED calibration of the same data:
its coefficients would only add their noise (σ ≈ 13 µm for a shared k at thesis scale) to every
LED's apparent point. The fitted coefficient, its sigma and the test are reported either way.
Under point LEDs the model is then kept with probability alpha (the test's false-alarm rate).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

from hiball_graph.calibration.problem import CampaignData
from hiball_graph.ceiling import CeilingLayout
from hiball_graph.emission import apparent_points, in_plane_direction
from hiball_graph.head import HeadModel, project

__all__ = [
    "LED_MODELS",
    "LedModelSelection",
    "LikelihoodRatio",
    "NonPointResiduals",
    "ScoreTest",
    "apparent_sighting_points",
    "led_groups",
    "likelihood_ratio",
    "model_residuals",
    "nonpoint_residuals",
    "score_test",
    "sighting_lens_centres",
]

LED_MODELS = ("point", "shared", "strip", "led")


def led_groups(layout: CeilingLayout, model: str) -> tuple[np.ndarray, int]:
    """(group of each LED (n,) int, number of groups) of a model; 'point': all -1, 0 groups."""
    n = layout.n_leds
    if model == "point":
        return np.full(n, -1, dtype=np.int64), 0
    if model == "shared":
        return np.zeros(n, dtype=np.int64), 1
    if model == "strip":
        return layout.strip_of(np.arange(n)).astype(np.int64), layout.n_strips
    if model == "led":
        return np.arange(n, dtype=np.int64), n
    raise ValueError(f"LED model {model!r} is not one of {LED_MODELS}")


def sighting_lens_centres(
    data: CampaignData, head: HeadModel, R: np.ndarray, t: np.ndarray
) -> np.ndarray:
    """(N, 3) the lens centre of every sighting's view in W at poses (R (P, 3, 3), t (P, 3))."""
    Ri = R[data.pose_index]
    return np.einsum("nij,nj->ni", Ri, head.view_centres[data.view]) + t[data.pose_index]


def apparent_sighting_points(
    data: CampaignData,
    head: HeadModel,
    R: np.ndarray,
    t: np.ndarray,
    leds: np.ndarray,
    led_k: np.ndarray | None,
) -> np.ndarray:
    """(N, 3) the point each sighting sees (W, m): its LED, moved by the LED's coefficient
    ``led_k`` (n,) (m) toward the viewing direction; the LED itself when ``led_k`` is None."""
    p = leds[data.led_id]
    if led_k is None or data.n_sightings == 0:
        return p
    c = sighting_lens_centres(data, head, R, t)
    return apparent_points(p, led_k[data.led_id], c).a


def model_residuals(
    data: CampaignData,
    head: HeadModel,
    R: np.ndarray,
    t: np.ndarray,
    leds: np.ndarray,
    led_k: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """(residuals (N, 2), depth (N,)) of every sighting under the model (``metrics``'s
    convention: predicted - measured ideal (u, v))."""
    if data.n_sightings == 0:
        return np.zeros((0, 2)), np.zeros(0)
    a = apparent_sighting_points(data, head, R, t, leds, led_k)
    pr = project(head, data.view, R[data.pose_index], t[data.pose_index], a)
    return pr.uv - data.uv, pr.depth


@dataclass(frozen=True)
class NonPointResiduals:
    """Per used sighting (for the test and the figure): sin of the angle off the LED's axis
    (|P d|, the in-plane viewing direction's length) and the whitened residual's component
    along the direction a non-point coefficient would move the sighting on the sensor
    (d uv / d k, whitened), plus the quantities the score test needs."""

    index: np.ndarray  # (m,) rows of the used sightings (in front of their lens)
    sin_off_axis: np.ndarray  # (m,)
    along: np.ndarray  # (m,) whitened residual . unit(d uv / d k)
    e: np.ndarray  # (m, 2) whitened residuals
    J: dict  # whitened per-sighting Jacobians: 'k' (m, 2), 'p' (m, 2, 3), 'pose' (m, 2, 6), ...


def nonpoint_residuals(
    data: CampaignData,
    head: HeadModel,
    R: np.ndarray,
    t: np.ndarray,
    leds: np.ndarray,
    used: np.ndarray,
    led_k: np.ndarray | None = None,
) -> NonPointResiduals:
    """Whitened residuals and Jacobians (``factors.nonpoint.led_sightings_error``) of the used
    sightings at a solution, with one more coefficient on top of ``led_k`` (module docstring)."""
    from hiball_graph.factors.nonpoint import led_sightings_error

    idx = np.flatnonzero(used)
    v = data.view[idx]
    cal = np.stack([head.fx, head.fy, head.skew, head.u0, head.v0], axis=1)[v]
    k = 0.0 if led_k is None else led_k[data.led_id[idx]]
    Ri, ti = R[data.pose_index[idx]], t[data.pose_index[idx]]
    p = leds[data.led_id[idx]]
    if np.ndim(k):
        # a per-LED coefficient: evaluate at the apparent points, the extra k on top of it
        c_W = np.einsum("nij,nj->ni", Ri, head.view_centres[v]) + ti
        p = apparent_points(p, k, c_W).a
    err, depth, J = led_sightings_error(
        data.uv[idx],
        p,
        Ri,
        ti,
        head.view_centres[v],
        head.view_rotations[v],
        cal,
        0.0,
        jacobians=True,
    )
    front = depth > 0
    inv = 1.0 / data.sigma[idx][front]
    e = err[front] * inv
    Jw = {name: Jb[front] * inv[:, :, None] for name, Jb in J.items()}
    Jw["k"] = Jw["k"][:, :, 0]
    norm = np.linalg.norm(Jw["k"], axis=1)
    along = np.einsum("ni,ni->n", e, Jw["k"]) / np.maximum(norm, 1e-300)
    c_W = np.einsum("nij,nj->ni", Ri[front], head.view_centres[v[front]]) + ti[front]
    sin = np.linalg.norm(in_plane_direction(leds[data.led_id[idx[front]]], c_W), axis=1)
    return NonPointResiduals(idx[front], sin, along, e, Jw)


@dataclass(frozen=True)
class ScoreTest:
    """The score test of one shared coefficient at a point-LED solution (module docstring):
    the one-step estimate k_hat (m), its 1-sigma, z, the two-sided p-value, ``alpha``; and per
    sighting the expected ``along`` residual if k_hat were true (for the figure)."""

    k_m: float
    sigma_m: float
    z: float
    p_value: float
    alpha: float
    n: int
    expected_along: np.ndarray

    @property
    def fires(self) -> bool:
        return bool(self.p_value < self.alpha)

    def to_dict(self) -> dict:
        return {
            "k_one_step_mm": 1e3 * self.k_m,
            "k_sigma_mm": 1e3 * self.sigma_m,
            "z": self.z,
            "p_value": self.p_value,
            "alpha": self.alpha,
            "fires": self.fires,
            "n_sightings": self.n,
        }


def score_test(
    data: CampaignData,
    res: NonPointResiduals,
    info,
    alpha: float = 1e-3,
) -> ScoreTest:
    """Score (Lagrange-multiplier) test of a shared coefficient k at a point-LED solution whose
    Schur information is ``info`` (``covariance.LedInformation`` of the solved graph, head
    fixed): with the whitened residuals e and Jacobians J_k (sightings x 1) and J_theta (every
    other variable), H the information of theta, h = J_thetaᵀ J_k, g = J_thetaᵀ e:
        I_k = J_kᵀ J_k - hᵀ H⁻¹ h,   k_hat = -(J_kᵀ e - hᵀ H⁻¹ g) / I_k,   z = k_hat sqrt(I_k),
    chi-square with one degree of freedom under point LEDs (asymptotically the likelihood
    ratio of the shared model). It costs one pass over the sightings and two solves with H."""
    idx = res.index
    Jk, Jp, Jx = res.J["k"], res.J["p"], res.J["pose"]
    pos = {int(j): b for b, j in enumerate(info.seen)}
    blk = np.array([pos[int(j)] for j in data.led_id[idx]])
    pose = data.pose_index[idx]
    off = np.array([info.pose_offsets[int(i)] for i in pose])
    n_l, n_p = len(info.seen), info.Sigma_pp.shape[0]

    def rhs(vec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r_l = np.zeros((n_l, 3))
        np.add.at(r_l, blk, np.einsum("nij,ni->nj", Jp, vec))
        r_p = np.zeros(n_p)
        contrib = np.einsum("nij,ni->nj", Jx, vec)
        for a in range(6):
            np.add.at(r_p, off + a, contrib[:, a])
        return r_l.reshape(-1), r_p

    h_l, h_p = rhs(Jk)
    g_l, g_p = rhs(res.e)
    xh_l, xh_p = info.solve_full(h_l, h_p)
    xg_l, xg_p = info.solve_full(g_l, g_p)
    I_k = float(np.sum(Jk * Jk) - (h_l @ xh_l + h_p @ xh_p))
    if not I_k > 0:
        return ScoreTest(np.nan, np.nan, np.nan, 1.0, alpha, len(idx), np.zeros(len(idx)))
    k_hat = -float(np.sum(res.e * Jk) - (h_l @ xg_l + h_p @ xg_p)) / I_k
    sigma = 1.0 / np.sqrt(I_k)
    z = k_hat / sigma
    # the part of J_k the other variables cannot absorb, per sighting: J_k - J_theta H^-1 h
    xl = xh_l.reshape(n_l, 3)[blk]
    xp = np.stack([xh_p[off + a] for a in range(6)], axis=1)
    Jt = Jk - np.einsum("nij,nj->ni", Jp, xl) - np.einsum("nij,nj->ni", Jx, xp)
    unit = Jk / np.maximum(np.linalg.norm(Jk, axis=1), 1e-300)[:, None]
    expected = -k_hat * np.einsum("ni,ni->n", Jt, unit)
    p_value = float(2.0 * sps.norm.sf(abs(z)))
    return ScoreTest(k_hat, float(sigma), float(z), p_value, alpha, len(idx), expected)


@dataclass(frozen=True)
class LikelihoodRatio:
    """The likelihood-ratio test of a non-point model against point LEDs (module docstring)."""

    model: str
    statistic: float  # 2 (cost_point - cost_model), divided by the reduced chi-square if > 1
    raw_statistic: float
    dof: int
    reduced_chi2: float
    p_value: float
    alpha: float
    cost_point: float
    cost_model: float

    @property
    def fires(self) -> bool:
        return bool(self.p_value < self.alpha)

    def to_dict(self) -> dict:
        return {
            "model": self.model,
            "statistic": self.statistic,
            "raw_statistic": self.raw_statistic,
            "dof": self.dof,
            "reduced_chi2": self.reduced_chi2,
            "p_value": self.p_value,
            "alpha": self.alpha,
            "fires": self.fires,
            "cost_point": self.cost_point,
            "cost_model": self.cost_model,
        }


def likelihood_ratio(
    model: str,
    cost_point: float,
    cost_model: float,
    dof: int,
    whitened_sq_sum: float,
    n_residuals: int,
    n_parameters: int,
    alpha: float = 1e-3,
) -> LikelihoodRatio:
    """LR = 2 (cost_point - cost_model) (GTSAM costs, ½ Σ ‖whitened‖²) against chi-square(dof);
    divided by the model fit's reduced chi-square (``whitened_sq_sum`` over ``n_residuals``
    residual components, ``n_parameters`` unknowns) when that exceeds 1."""
    raw = 2.0 * (cost_point - cost_model)
    red = whitened_sq_sum / max(n_residuals - n_parameters, 1)
    stat = raw / max(red, 1.0)
    p_value = float(sps.chi2.sf(max(stat, 0.0), dof)) if dof > 0 else 1.0
    return LikelihoodRatio(
        model, float(stat), float(raw), int(dof), float(red), p_value, alpha, cost_point, cost_model
    )


@dataclass(frozen=True)
class LedModelSelection:
    """Which LED model the map carries (module docstring): the ``requested`` non-point model,
    the ``selected`` one ('point' when its likelihood ratio did not fire), the fitted
    coefficients' median and median 1-sigma (m) and the test that decided."""

    requested: str
    selected: str
    k_median_m: float | None
    k_sigma_m: float | None
    test: LikelihoodRatio

    def __post_init__(self) -> None:
        if self.requested not in LED_MODELS or self.selected not in (self.requested, "point"):
            raise ValueError(
                f"LedModelSelection: {self.selected!r} cannot be selected for {self.requested!r}"
            )

    @property
    def kept(self) -> bool:
        return self.selected == self.requested

    def to_dict(self) -> dict:
        mm = None if self.k_median_m is None else 1e3 * self.k_median_m
        smm = None if self.k_sigma_m is None else 1e3 * self.k_sigma_m
        return {
            "requested": self.requested,
            "selected": self.selected,
            "kept": self.kept,
            "fitted_k_median_mm": mm,
            "fitted_k_sigma_median_mm": smm,
            "likelihood_ratio": self.test.statistic,
            "p_value": self.test.p_value,
            "alpha": self.test.alpha,
        }

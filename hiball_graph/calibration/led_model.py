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

- ``residual_pattern``: after any fit, the residual displacement of each sighting at its LED
  (W, m; the measured ray against the ray to the estimated, apparent, LED) is regressed on the
  in-plane viewing direction, centred per LED (the LED's own position absorbs the mean) and both
  taken perpendicular to the ray: one slope beta (m) over all used sightings, weighted by the
  sightings' sigmas at the LED's distance. Under point LEDs (or a right model) beta = 0; an
  unmodelled coefficient k shows up as beta ~ k. z = beta / sigma_beta, two-sided p-value.
- ``likelihood_ratio``: with a non-point model fitted, the same used sightings are solved again
  with point LEDs (warm start); LR = 2 (cost_point - cost_model) is chi-square with q degrees of
  freedom (q = number of coefficients) under point LEDs. The statistic is divided by the model
  fit's reduced chi-square when that exceeds 1, so understated sigmas do not make it fire.

Both fire at ``alpha`` (default 1e-3); their false-alarm rates, measured on simulated point-LED
campaigns, are in docs/led_model.md (``tools/bench_beyond.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

from hiball_graph.calibration.metrics import residual_vectors_world
from hiball_graph.calibration.problem import CampaignData
from hiball_graph.ceiling import CeilingLayout
from hiball_graph.emission import LED_AXIS_W, apparent_points, in_plane_direction
from hiball_graph.head import HeadModel, project

__all__ = [
    "LED_MODELS",
    "LikelihoodRatio",
    "ResidualPattern",
    "apparent_sighting_points",
    "led_groups",
    "likelihood_ratio",
    "residual_pattern",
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
class ResidualPattern:
    """The residual-pattern test (module docstring): slope beta (m) of the residual at the LED
    against the centred in-plane viewing direction, its 1-sigma, z, two-sided p-value, whether
    it fires at ``alpha``; per used sighting (for the figure): x = |centred in-plane direction|
    (perpendicular to the ray) and y = the residual's component along it (m)."""

    beta_m: float
    sigma_m: float
    z: float
    p_value: float
    alpha: float
    n: int
    x: np.ndarray
    y: np.ndarray

    @property
    def fires(self) -> bool:
        return bool(self.p_value < self.alpha)

    def to_dict(self) -> dict:
        return {
            "slope_mm": 1e3 * self.beta_m,
            "slope_sigma_mm": 1e3 * self.sigma_m,
            "z": self.z,
            "p_value": self.p_value,
            "alpha": self.alpha,
            "fires": self.fires,
            "n_sightings": self.n,
        }


def residual_pattern(
    data: CampaignData,
    head: HeadModel,
    R: np.ndarray,
    t: np.ndarray,
    leds: np.ndarray,
    used: np.ndarray,
    led_k: np.ndarray | None = None,
    alpha: float = 1e-3,
) -> ResidualPattern:
    """The residual-pattern test of the solution (R, t, leds, led_k) on the ``used`` sightings."""
    idx = np.flatnonzero(used)
    if idx.size < 3:
        return ResidualPattern(
            np.nan, np.nan, np.nan, 1.0, alpha, int(idx.size), np.zeros(0), np.zeros(0)
        )
    a = apparent_sighting_points(data, head, R, t, leds, led_k)
    r = residual_vectors_world(data, R, t, leds, used, points=a, head=head)
    c = sighting_lens_centres(data, head, R, t)[idx]
    p = leds[data.led_id[idx]]
    dt = in_plane_direction(p, c, LED_AXIS_W)
    lid = data.led_id[idx]
    rng = np.linalg.norm(c - a[idx], axis=1)
    # sigma of the residual at the LED (m): the sightings' angular sigma times the range
    ang = np.sqrt(
        0.5
        * (
            (data.sigma[idx, 0] / head.fx[data.view[idx]]) ** 2
            + (data.sigma[idx, 1] / head.fy[data.view[idx]]) ** 2
        )
    )
    w = 1.0 / (ang * rng) ** 2
    # centre the in-plane direction per LED (weighted), then keep its part across the ray
    sw = np.bincount(lid, weights=w, minlength=data.n_leds)
    mean = (
        np.stack(
            [np.bincount(lid, weights=w * dt[:, k], minlength=data.n_leds) for k in range(3)],
            axis=1,
        )
        / np.maximum(sw, 1e-300)[:, None]
    )
    x = dt - mean[lid]
    u = (c - a[idx]) / rng[:, None]
    x = x - np.einsum("ni,ni->n", x, u)[:, None] * u
    sxx = float(np.sum(w * np.einsum("ni,ni->n", x, x)))
    if not sxx > 0:
        return ResidualPattern(
            np.nan, np.nan, np.nan, 1.0, alpha, int(idx.size), np.zeros(0), np.zeros(0)
        )
    beta = float(np.sum(w * np.einsum("ni,ni->n", x, r)) / sxx)
    sigma = 1.0 / np.sqrt(sxx)
    z = beta / sigma
    p_value = float(2.0 * sps.norm.sf(abs(z)))
    xn = np.linalg.norm(x, axis=1)
    y = np.einsum("ni,ni->n", x, r) / np.maximum(xn, 1e-300)
    return ResidualPattern(beta, float(sigma), float(z), p_value, alpha, int(idx.size), xn, y)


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

"""How the calibration models a sighting: the hook between ``solve`` and the models beyond a
point LED seen through a fixed head (``led_model``, ``head_refinement``).

``SightingModel`` (from ``CalibrationOptions``) says which: by default (point LEDs, head fixed)
every sighting is GTSAM's C++ projection factor (``graph.sighting_factors``) and nothing here
changes the graph. Otherwise the sightings are grouped per LED into ``factors.nonpoint`` factors
with the LED-group coefficients ``E(g)`` and/or the head's 38 variables (``factors.head_params``),
and ``model_factors`` adds their priors: each coefficient N(0, prior²); the head held at the
head the campaign came with (the goniometer's ``head.json``) with the stated sigmas of how much
it may have changed since. With the head refined and a free bar, the bar's known station
distances also join the graph as range factors: scaling every focal length by 1 + e is, but
for the lenses' 36 mm parallax, the same as scaling the world by 1 - e, which the LED priors
would otherwise settle at the nominal map's scale (the bar's scale factor, applied after the
solve, would then correct the map but not the head).

``ModelState`` carries the model's own unknowns between passes (the coefficients per group and
the head); ``model_residuals`` gives every sighting's residual and depth under the model.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import gtsam
import numpy as np

from hiball_graph import keys
from hiball_graph.calibration import graph as G
from hiball_graph.calibration.led_model import LED_MODELS, led_groups, model_residuals
from hiball_graph.calibration.problem import CampaignData
from hiball_graph.factors.head_params import (
    HeadPriorSigmas,
    head_from_values,
    head_prior_factors,
    insert_head_values,
)
from hiball_graph.factors.nonpoint import LedSightings, coefficient_prior, led_sightings_factor
from hiball_graph.factors.projection import ViewCameras
from hiball_graph.head import HeadModel

__all__ = [
    "ModelState",
    "SightingModel",
    "initial_state",
    "insert_model_values",
    "model_factors",
    "read_model_state",
    "sighting_factors",
    "state_residuals",
]


@dataclass(frozen=True)
class SightingModel:
    """The sighting model: ``led_model`` one of ``LED_MODELS``, the coefficients' prior sigma
    (m), whether the head's parameters are refined and their prior sigmas."""

    led_model: str = "point"
    coefficient_prior_m: float = 0.01
    refine_head: bool = False
    head_prior: HeadPriorSigmas = field(default_factory=HeadPriorSigmas)
    # refined head with a free bar: the bar's known distances as range factors (m, 1-sigma), or
    # None; they tie the focal lengths to the bar's scale (module docstring)
    bar_range_sigma_m: float | None = None

    def __post_init__(self) -> None:
        if self.led_model not in LED_MODELS:
            raise ValueError(f"led_model {self.led_model!r} is not one of {LED_MODELS}")
        if not self.coefficient_prior_m > 0:
            raise ValueError("coefficient_prior_m must be > 0")

    @property
    def is_default(self) -> bool:
        """Point LEDs through the fixed head: the C++ factors, nothing of this module."""
        return self.led_model == "point" and not self.refine_head

    @classmethod
    def from_options(cls, options) -> SightingModel:
        """From a ``CalibrationOptions``."""
        return cls(
            options.led_model,
            options.led_coefficient_prior_m,
            options.refine_head,
            HeadPriorSigmas(
                options.head_prior_lens_m,
                options.head_prior_rotation_rad,
                options.head_prior_focal_rel,
                options.head_prior_skew,
                options.head_prior_principal,
            ),
            options.head_bar_range_sigma_m
            if options.refine_head and options.bar == "free"
            else None,
        )


@dataclass(frozen=True)
class ModelState:
    """The model's own unknowns: ``groups`` (n,) each LED's group (-1: point LED), the
    coefficient of each group (m) and the head (the campaign's head when it is not refined)."""

    groups: np.ndarray
    coefficients: np.ndarray
    head: HeadModel

    @property
    def led_k(self) -> np.ndarray | None:
        """(n,) each LED's coefficient (m), None for point LEDs."""
        if len(self.coefficients) == 0:
            return None
        return np.where(self.groups >= 0, self.coefficients[np.maximum(self.groups, 0)], 0.0)

    def scaled(self, eta: float) -> ModelState:
        """The coefficients of a map scaled by ``eta`` (they are lengths)."""
        return ModelState(self.groups, self.coefficients * eta, self.head)


def initial_state(data: CampaignData, model: SightingModel) -> ModelState:
    """Coefficients 0 (point LEDs) and the campaign's head."""
    groups, n = led_groups(data.layout, model.led_model)
    return ModelState(groups, np.zeros(n), data.head)


def _seen_groups(state: ModelState, seen: np.ndarray) -> np.ndarray:
    g = state.groups[np.asarray(seen, dtype=np.int64)]
    return np.unique(g[g >= 0])


def sighting_factors(
    data: CampaignData,
    model: SightingModel,
    state: ModelState,
    cameras: ViewCameras,
    active: np.ndarray,
    robust: str = "none",
    robust_threshold: float = 3.0,
) -> gtsam.NonlinearFactorGraph:
    """The factors of the ``active`` sightings: C++ per sighting by default, else one
    ``factors.nonpoint`` factor per LED (module docstring)."""
    if model.is_default:
        return G.sighting_factors(data, cameras, active, robust, robust_threshold)
    graph = gtsam.NonlinearFactorGraph()
    idx = np.flatnonzero(active)
    order = idx[np.argsort(data.led_id[idx], kind="stable")]
    leds = data.led_id[order]
    starts = np.flatnonzero(np.r_[True, leds[1:] != leds[:-1]]) if len(order) else []
    bounds = [*starts, len(order)]
    with_k = model.led_model != "point"
    for a, b in itertools.pairwise(bounds):
        rows = order[a:b]
        j = int(data.led_id[rows[0]])
        poses, slot = np.unique(data.pose_index[rows], return_inverse=True)
        batch = LedSightings(
            tuple(keys.X(int(i)) for i in poses),
            slot,
            data.view[rows],
            data.uv[rows],
            data.sigma[rows],
        )
        graph.add(
            led_sightings_factor(
                keys.L(j),
                batch,
                data.head,
                keys.E(int(state.groups[j])) if with_k else None,
                model.refine_head,
                robust,
                robust_threshold,
            )
        )
    return graph


def model_factors(
    data: CampaignData, model: SightingModel, state: ModelState, seen: np.ndarray
) -> gtsam.NonlinearFactorGraph:
    """Priors of the model's variables: coefficients of the groups with a seen LED, the head."""
    graph = gtsam.NonlinearFactorGraph()
    if model.led_model != "point":
        for g in _seen_groups(state, seen):
            graph.add(coefficient_prior(keys.E(int(g)), model.coefficient_prior_m))
    if model.refine_head:
        graph.push_back(head_prior_factors(data.head, model.head_prior))
    if model.bar_range_sigma_m is not None:
        for stations in G.bar_groups(data).values():
            graph.push_back(G.bar_range_factors(data, stations, model.bar_range_sigma_m))
    return graph


def insert_model_values(
    values: gtsam.Values, model: SightingModel, state: ModelState, seen: np.ndarray
) -> gtsam.Values:
    """The model's variables at ``state`` into ``values`` (returned)."""
    if model.led_model != "point":
        for g in _seen_groups(state, seen):
            values.insert(keys.E(int(g)), np.array([state.coefficients[g]]))
    if model.refine_head:
        insert_head_values(values, state.head)
    return values


def read_model_state(
    values: gtsam.Values,
    model: SightingModel,
    state: ModelState,
    seen: np.ndarray,
    template: HeadModel,
) -> ModelState:
    """The model's variables read back from ``values`` (groups without a seen LED keep theirs);
    ``template``: the campaign's head (tables, description)."""
    coefficients = state.coefficients.copy()
    if model.led_model != "point":
        for g in _seen_groups(state, seen):
            coefficients[g] = values.atVector(keys.E(int(g)))[0]
    head = state.head
    if model.refine_head:
        head = head_from_values(
            values,
            template,
            "refined with a ceiling campaign (hiball calibrate --refine-head) from: "
            + (template.description or "the campaign's head"),
        )
    return ModelState(state.groups, coefficients, head)


def state_residuals(
    data: CampaignData, state: ModelState, R: np.ndarray, t: np.ndarray, leds: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(residuals (N, 2), depth (N,)) of every sighting under the model at ``state``."""
    return model_residuals(data, state.head, R, t, leds, state.led_k)

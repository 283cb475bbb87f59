"""Types of the ceiling calibration: options, per-iteration records, summary and result.

Units: SI (m, rad); residuals in normalized LEPD units; covariances in m². Map and poses
(world_from_head) in the world frame of ``CalibrationOptions.frame`` (``ceiling.nominal_fit_frame``
by default, or the thesis's ``ceiling.ceiling_frame``); the transform from the solver's frame is
``CalibrationResult.frame_R`` / ``frame_o`` (``calibration.solve``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hiball_graph.bar import BarMetric
from hiball_graph.calibration.covariance import METHODS
from hiball_graph.calibration.head_refinement import HeadChange
from hiball_graph.calibration.led_model import LED_MODELS
from hiball_graph.factors.priors import LED_PRIOR_SIGMA_M
from hiball_graph.factors.projection import ROBUST_KINDS
from hiball_graph.head import HeadModel

__all__ = [
    "BAR_MODES",
    "FRAMES",
    "GAUGES",
    "OPTIMIZERS",
    "CalibrationOptions",
    "CalibrationResult",
    "CalibrationSummary",
    "IterationRecord",
    "Progress",
    "RemovedSighting",
]

BAR_MODES = ("free", "constrained", "off")
OPTIMIZERS = ("dogleg", "lm")
GAUGES = ("led-priors", "first-pose")
FRAMES = ("nominal", "thesis")

Progress = Callable[[str, int, float], None]


@dataclass(frozen=True)
class CalibrationOptions:
    """Settings of ``calibrate`` (defaults: docs/system.md: calibration, thesis §4.1, §5.2)."""

    bar: str = "free"
    optimizer: str = "dogleg"
    robust: str = "cauchy"  # kernel of the first solve (later passes are plain least squares)
    robust_threshold: float = 3.0  # kernel parameter, in sigma
    gate_sigma: float | None = 5.0  # initial gate, installation sigmas (None or 0: no gate)
    reject_sigma: float | None = 4.0  # None or 0: no rejection (the kernel stays on)
    max_passes: int = 5  # solve passes in all: robust first, then rejection / re-admission
    gauge: str = "led-priors"
    frame: str = "nominal"  # world frame: fit onto the nominal map, or the thesis's LED 0 frame
    bar_play_m: float = 0.03e-3  # the bar's translation play per placement, peak to peak
    predict_poses: int = 200  # synthetic validation poses of the predicted pose error (0: none)
    predict_draws: int = 200  # draws of the map's error for it
    led_prior_sigma_m: float = LED_PRIOR_SIGMA_M  # 12.7 mm taken as 3 sigma
    led_prior_from_data: bool = True  # widen it to the installation scatter the data show
    pose_prior_sigma_rot_rad: float = math.radians(2.0)
    pose_prior_sigma_trans_m: float = 0.02
    bar_sigma_rot_rad: float = 1e-6  # constrained bar: 1e-6 makes eq. 4.26 a hard constraint
    bar_sigma_trans_m: float = 1e-6
    bar_range_sigma_m: float | None = 1e-6  # constrained bar: known lengths (None: not used)
    max_iterations: int = 100
    relative_tolerance: float = 1e-8
    robust_relative_tolerance: float = 1e-4  # the robust first pass only has to find outliers
    robust_max_iterations: int = 30  # ... and need not run long when the model does not fit
    absolute_tolerance: float = 1e-9
    delta_initial: float = 1.0  # Dog-Leg initial trust region (thesis: 1)
    covariance: str = "schur"  # "schur", "gtsam" or "none"
    min_poses_per_led: int = 2  # LEDs seen from fewer distinct poses are flagged
    flag_sigma_m: float = 0.5e-3  # LEDs with a larger 1-sigma (any axis) are flagged
    max_indeterminate_retries: int = 20  # indeterminate systems recovered (sightings removed)
    # beyond the thesis (docs/led_model.md, docs/head_refinement.md): LEDs that are not points
    # ("point", "shared", "strip", "led"), the head's parameters refined with the ceiling
    led_model: str = "point"
    led_coefficient_prior_m: float = 0.01  # 1-sigma of each coefficient's prior, mean 0
    led_test_alpha: float = 1e-3  # level of the non-point LED tests
    # a non-point model is kept only when its likelihood-ratio test fires at led_test_alpha;
    # otherwise the map is the point-LED calibration of the same data (docs/led_model.md)
    led_model_select: bool = True
    refine_head: bool = False
    head_prior_lens_m: float = 1e-4  # how much the head may have changed: lens centres (per axis)
    head_prior_rotation_rad: float = 1e-3  # sensor rotations (per axis)
    head_prior_focal_rel: float = 1e-4  # fx, fy (relative)
    head_prior_skew: float = 1e-4  # skew (sensor units)
    head_prior_principal: float = 1e-4  # u0, v0 (sensor units)
    head_test_alpha: float = 0.01  # family-wise level of the head-change tests
    head_bar_range_sigma_m: float = 3e-5  # refined head, free bar: the bar distances in the graph
    # refined head: the point-LED warm start only has to bring the LEDs and poses near
    head_warm_start_max_iterations: int = 5
    # ... and when the head it came with does not fit (a changed head), the first joint pass
    # uses a Huber kernel widened by the misfit (False: the ``robust`` kernel, as the later
    # passes' rejection expects of a fitting model; slow on a changed head)
    head_widen_first_pass: bool = True

    def __post_init__(self) -> None:
        checks = (
            ("bar", BAR_MODES),
            ("optimizer", OPTIMIZERS),
            ("robust", ROBUST_KINDS),
            ("gauge", GAUGES),
            ("frame", FRAMES),
            ("covariance", (*METHODS, "none")),
            ("led_model", LED_MODELS),
        )
        for name, allowed in checks:
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"CalibrationOptions.{name}: {getattr(self, name)!r} not in {allowed}"
                )
        positive = (
            "robust_threshold",
            "led_prior_sigma_m",
            "pose_prior_sigma_rot_rad",
            "pose_prior_sigma_trans_m",
            "bar_sigma_rot_rad",
            "bar_sigma_trans_m",
            "delta_initial",
            "flag_sigma_m",
            "led_coefficient_prior_m",
            "head_prior_lens_m",
            "head_prior_rotation_rad",
            "head_prior_focal_rel",
            "head_prior_skew",
            "head_prior_principal",
            "head_bar_range_sigma_m",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"CalibrationOptions.{name} must be > 0")
        if self.reject_sigma is not None and self.reject_sigma < 0:
            raise ValueError("CalibrationOptions.reject_sigma must be >= 0 (0: no rejection)")
        if self.max_iterations < 1:
            raise ValueError("CalibrationOptions.max_iterations must be >= 1")
        if self.robust_max_iterations < 1:
            raise ValueError("CalibrationOptions.robust_max_iterations must be >= 1")
        if self.head_warm_start_max_iterations < 1:
            raise ValueError("CalibrationOptions.head_warm_start_max_iterations must be >= 1")
        if self.max_passes < 1:
            raise ValueError("CalibrationOptions.max_passes must be >= 1")
        if self.gate_sigma is not None and self.gate_sigma < 0:
            raise ValueError("CalibrationOptions.gate_sigma must be >= 0 (0: no gate)")
        if not self.bar_play_m >= 0:
            raise ValueError("CalibrationOptions.bar_play_m must be >= 0")
        if self.predict_poses < 0 or self.predict_draws < 2:
            raise ValueError("CalibrationOptions: predict_poses >= 0 and predict_draws >= 2")
        for name in ("led_test_alpha", "head_test_alpha"):
            if not 0 < getattr(self, name) < 1:
                raise ValueError(f"CalibrationOptions.{name} must be in (0, 1)")


@dataclass(frozen=True)
class IterationRecord:
    """Cost after one optimizer iteration (iteration 0: the starting cost of that pass)."""

    solve_pass: int  # 0 first solve, 1 after rejection, ...
    iteration: int
    error: float  # GTSAM cost ½ Σ ‖whitened‖²
    elapsed_s: float


@dataclass(frozen=True)
class RemovedSighting:
    """A sighting the rejection removed: its ids, whitened residual (u, v) and why; ``index``
    is its row in the ``CampaignData`` sighting arrays."""

    sighting_id: int
    pose_id: int
    led_id: int
    view: int
    whitened: tuple[float, float]
    reason: str
    index: int = -1


@dataclass(frozen=True)
class CalibrationSummary:
    """What happened and whether the result can be used (``usable``, ``reasons``)."""

    usable: bool
    reasons: tuple[str, ...]
    bar: str
    optimizer: str
    gauge: str
    initial_error: float
    final_error: float
    iterations: int  # over all passes
    termination: str
    n_sightings: int
    n_used: int
    n_removed: int
    n_leds: int
    n_leds_seen: int
    n_flagged: int
    whitened_rms: float  # RMS of the whitened residuals of the used sightings (1 if consistent)
    bar_scale: float | None  # eta from the bar (before it is applied)
    bar_scale_applied: bool
    bar_max_m: float | None  # after calibration (and scaling)
    bar_rms_m: float | None
    bar_max_initial_m: float | None  # with the initial poses
    runtime_s: dict[str, float] = field(default_factory=dict)
    frame: str = "nominal"
    n_gated: int = 0  # held out by the initial gate and never re-admitted
    n_readmitted: int = 0  # held out at some point, used at the end
    n_recovered: int = 0  # removed to recover from an indeterminate system
    n_passes: int = 0
    bar_scale_reason: str = ""  # why the scale was (not) applied
    bar_positions: int = 0  # bar positions with at least one complete station pair
    led_prior_sigma_m: tuple[float, float, float] | None = None  # per axis, as used at the end
    led_prior_widened: bool = False  # widened to the installation scatter of the data


@dataclass(frozen=True)
class CalibrationResult:
    """Calibrated map and poses in the ceiling frame (docs/system.md: frames), with diagnostics."""

    options: CalibrationOptions
    summary: CalibrationSummary
    leds: np.ndarray  # (n, 3) m
    led_cov: np.ndarray  # (n, 3, 3) m², in the ceiling frame (its definition's uncertainty in)
    led_cov_shape: np.ndarray  # (n, 3, 3) m², after the best rigid fit (solve.shape_members)
    led_seen: np.ndarray  # (n,) bool: had at least one used sighting
    led_flags: dict[int, str]  # LED id -> why it is flagged
    R: np.ndarray  # (P, 3, 3) world_from_head
    t: np.ndarray  # (P, 3)
    # constrained bar: {(orientation_deg, station): T} station 0 -> s, station-0 head frame
    bar_translations: dict[tuple[int, int], np.ndarray]
    residuals: np.ndarray  # (N, 2) normalized units, at the solution (NaN: not used)
    used: np.ndarray  # (N,) bool
    removed: tuple[RemovedSighting, ...]
    history: tuple[IterationRecord, ...]
    bar_initial: BarMetric
    bar_final: BarMetric
    # world frame of the solution: p_W = frame_R^T (p' - frame_o), p' the solver's map scaled by
    # eta (about LED 0 in the thesis frame, about the LEDs' centroid in the nominal frame)
    frame_R: np.ndarray
    frame_o: np.ndarray
    scale: float  # eta applied (1 if none)
    scale_sigma: float | None = None  # 1-sigma of eta (free bar with covariances), propagated
    frame_cov: np.ndarray | None = None  # (6, 6) frame vs shape [origin m, axes rad] (frame.py)
    residuals_all: np.ndarray | None = None  # (N, 2) every sighting at the solution, used or not
    depth: np.ndarray | None = None  # (N,) m, each sighting's LED depth in its camera
    led_n_poses: np.ndarray | None = None  # (n,) distinct poses with a used sighting of the LED
    scale_parts: dict[str, float] = field(default_factory=dict)  # Var(eta) by source
    bar_evidence: object | None = None  # scale.BarEvidence after the final scale
    prediction: object | None = None  # prediction.PosePrediction (None: not computed)
    shape_members: np.ndarray | None = None  # (n,) bool, the LEDs whose rigid fit is the shape
    # non-point LEDs (docs/led_model.md): each LED's coefficient (m, after the bar scale), its
    # 1-sigma, its group (-1: point LEDs); the tests {"residual_pattern", "likelihood_ratio"}
    led_k: np.ndarray | None = None
    led_k_sigma: np.ndarray | None = None
    led_groups: np.ndarray | None = None
    led_tests: dict | None = None
    led_selection: object | None = None  # led_model.LedModelSelection (non-point model asked)
    # the head refined with the ceiling (docs/head_refinement.md); None when it was held
    head: HeadModel | None = None
    head_change: HeadChange | None = None

    @property
    def led_sigma_shape(self) -> np.ndarray:
        """(n, 3) 1-sigma per axis relative to the best rigid fit (m): the map's shape, free of
        the frame definition; LEDs without a sighting get their ceiling-frame sigma (prior)."""
        d = np.einsum("nii->ni", self.led_cov_shape)
        d = np.where(np.isfinite(d), d, np.einsum("nii->ni", self.led_cov))
        return np.sqrt(np.maximum(d, 0.0))

    @property
    def frame_sigma(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(origin 1-sigma (3,) m, axes 1-sigma (3,) rad) of the world frame's definition
        relative to the map's shape, on the world axes: the thesis frame's (LED 0, first row,
        first column; origin at LED 0, ``frame.frame_relative_covariance``) or the nominal
        frame's (the fit onto the nominal map over every LED against the fit over the seen ones;
        origin at the origin of W, ``frame.fit_motion_covariance``); None without
        covariances."""
        if self.frame_cov is None:
            return None
        s = np.sqrt(np.maximum(np.diag(self.frame_cov), 0.0))
        return s[:3], s[3:]

    @property
    def led_sigma(self) -> np.ndarray:
        """(n, 3) 1-sigma per axis, m."""
        return np.sqrt(np.maximum(np.einsum("nii->ni", self.led_cov), 0.0))

    @property
    def reject_reasons(self) -> tuple[str, ...]:
        """(N,) why each sighting was removed ('' for the used ones)."""
        out = [""] * len(self.used)
        for r in self.removed:
            out[r.index] = r.reason
        return tuple(out)

"""Online tracking on a factor graph solved by iSAM2 with a fixed lag (docs/system.md: tracking) — the product.

Graph (keys from ``hiball_graph.keys``; factors in ``factors.motion``, ``factors.interpolation``,
``factors.tracking_projection``; docs/tracking.md), built by the small ``*_graph`` functions below:
- states at a decimated rate: one (X(i), V(i)) per ``sightings_per_state`` accepted sightings
  (default 4, i.e. 500 states/s at 2,000 sightings/s), at the time of the last of them. X(i) is
  ``Pose3`` world_from_head; V(i) = [omega (body, rad/s), v (W, m/s)]: SCAAT's constant-velocity
  model (thesis eq. 2.9);
- between consecutive states a constant-velocity factor (white acceleration, spectral densities
  ``q_omega``, ``q_v``: the same Q(dt) as SCAAT's);
- the sightings of a state in one stacked projection factor, each at its own instant, at the
  pose the white-acceleration prior interpolates between the two states around it (GP
  interpolation, ``projection_factor_interp``), on the FIXED calibrated map; the first interval
  of a (re)start and the map refinement extrapolate from the later state instead
  (``projection_factor_world``);
- ``refine_map``: the LEDs under re-estimation (flagged by the LED health test, or with a map
  sigma above ``suspect_sigma_m``) are variables L(j), read back as they leave the window and
  put back into the map once their sigma is small (``refinement``); every other LED is fixed;
- the first state of a (re)start, at the burst's mean time, gets priors on its pose and twist
  from the robust burst fit (``initialization``); the burst is not replayed.
- the motion factors' densities are scaled by the learnt factor lam (``adaptive.MotionNoise``):
  the rotation ones by lam, the translation ones by lam ** ``lam_power_v`` (0.5 under "ca", 1
  under "cv"), in the gate alike.
- ``motion_model="ca"`` (the default; ``"cv"``, ``--motion-model cv``, is the
  constant-velocity model above alone): each
  state also holds A(i) = [alpha (body, rad/s^2), a (W, m/s^2)]; the motion factor is a white
  jerk (``q_jerk_omega``, ``q_jerk_v``; ``factors.motion.constant_acceleration_factor_world``),
  the sightings are interpolated with the accelerations (``projection_factor_interp_ca``), the
  prediction and the gate use them (C(tau) from the joint (X, V, A) marginal, process term
  |tau|^5/20 q), the start puts a zero-mean prior on A, a state holds 8 sightings (4 ms; at
  2-3 ms the white-jerk information defeats Cholesky, ``MODEL_DEFAULTS``), the adaptation is its
  own (``default_adaptive``). The first interval of a start and the LEDs under re-estimation
  keep the constant-velocity extrapolation from the later state.

Fixed lag: ``gtsam.IncrementalFixedLagSmoother`` (``lag_s``, default 0.05 s) marginalizes the
variables older than the lag, so time per update and memory stay flat (``window_variables``
for a fixed map: ~39 with ``ca``, 52 with ``cv``). ISAM2Params: ``findUnusedFactorSlots`` (reuse
marginalized factors' slots), ``factorization`` (CHOLESKY; QR for ``ca`` below 8 sightings
per state, where Cholesky reports an indeterminate system), relinearization off by default (``relinearize``):
new factors are linearized at the constant-velocity prediction, micrometres from the optimum;
measured, relinearization changes the errors in the 4th digit at most and triples the p99
latency (the periodic relinearization pass re-eliminates the whole window).

Gating and lost track: each sighting's innovation against the prediction from the latest state,
with S = H C(tau) H^T + sigma^2 I (+ H_L Sigma_L H_L^T, the LED's own covariance, for an LED being
re-estimated with ``refine_map``: it may sit as far off as its prior says),
C(tau) = Sigma_XX + tau (Sigma_XV + Sigma_VX) + tau^2 Sigma_VV
+ |tau|^3/3 diag(q) from the latest state's joint pose-twist marginal
(``jointMarginalCovariance``, refreshed at every state for ``settle_states`` after a (re)start,
then every ``covariance_every``), is chi-square gated (``gate_chi2``, 13.8 = 99.9 % for 2 dof).
``regate`` (default): a gated sighting is tested once more against the next state, which holds
the sightings around it; if it passes it joins the next update as an interpolated factor on the
interval it belongs to (a filter has no past state left to attach it to; outliers stay out,
tested). ``max_rejects`` consecutive rejections, a gap longer than ``max_gap_s``, a start its
innovations refuse (``adaptive.StartupCheck``: the track is ``initializing`` until they confirm
it, and no sooner than ``confirm_after_s`` after the start's state, when its sigma has
settled), or a GTSAM failure (an indeterminate system raises ``RuntimeError``; the smoother is then
rebuilt) start a re-initialization from a fresh burst. The LED health test (``health``) sees
every tested sighting; a flagged LED's sightings are recorded but not used (without
``refine_map``) or it becomes a variable (with it). Every decision is visible (``decisions``:
``last_reason``, ``last_d2``, ``last_whitened``, ``events``, ``revisions``).

Output: one ``PoseEstimate`` per state, the filtered estimate at the state's time, which uses
only sightings up to that time. (Measured and dropped, docs/tracking.md: a sequential SCAAT
gate, joining re-accepted sightings before the estimate is read, the body-twist motion model,
a full intra-state noise covariance; the lagged output is a benchmark extra in tools/.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gtsam
import numpy as np

from hiball_graph import keys
from hiball_graph.factors.interpolation import (
    projection_factor_interp,
    projection_factor_interp_ca,
)
from hiball_graph.factors.motion import (
    constant_acceleration_factor_world,
    constant_velocity_factor_world,
)
from hiball_graph.factors.tracking_projection import projection_factor_world
from hiball_graph.head import HeadModel
from hiball_graph.kernels import (
    TableConstants,
    ViewConstants,
    apparent_one,
    ideal_one,
    project_one,
    quat_exp_mul,
    rot_from_quat,
)
from hiball_graph.tracking.adaptive import AdaptiveOptions, MotionNoise, StartupCheck
from hiball_graph.tracking.common import CHI2_2DOF_999, LedMap, PoseEstimate, Sighting
from hiball_graph.tracking.decisions import MAX_EVENTS, Reason, TrackEvent
from hiball_graph.tracking.health import HealthOptions, LedHealth
from hiball_graph.tracking.initialization import BurstInitializer, BurstPose
from hiball_graph.tracking.refinement import MapChange, MapRefinement

__all__ = ["Isam2Options", "Isam2Summary", "Isam2Tracker", "MapChange"]

RELINEARIZE_THRESHOLD = 0.01  # ISAM2Params when ``relinearize`` is on
RELINEARIZE_SKIP = 10
MOTION_MODELS = ("cv", "ca")
NAN = math.nan


@dataclass(frozen=True)
class Isam2Options:
    """Settings of the iSAM2 tracker (module docstring)."""

    sightings_per_state: int = 0  # 0: the motion model's (``MODEL_DEFAULTS``: cv 4, ca 8)
    lag_s: float = 0.05
    q_v: float = 0.03  # (m/s)^2/s (tuned on a simulated hand-held stream, docs/tracking.md)
    q_omega: float = 0.05  # (rad/s)^2/s
    gate_chi2: float = CHI2_2DOF_999
    max_rejects: int = 40
    max_gap_s: float = 0.1
    burst: int = 30
    relinearize: bool = False  # measured: no accuracy change, p99 x3 (docs/tracking.md)
    factorization: str = "auto"  # CHOLESKY or QR; auto: CHOLESKY (QR for "ca" below 8 per state)
    covariance_every: int = 0  # gate covariance refresh (states) once settled; 0: cv 8, ca 2
    settle_states: int = 64  # after a (re)start the covariance is refreshed at every state
    refine_map: bool = False  # re-estimate flagged and suspect LEDs (``refinement``)
    led_sigma_m: float = 5e-4  # map sigma when the map has none
    released_sigma_m: float = 0.01  # prior of a flagged LED when its re-estimation starts
    suspect_sigma_m: float = 5e-4  # LEDs whose map sigma exceeds this are re-estimated
    heal_sigma_m: float = 1.5e-4  # re-estimated LEDs go back to the map at this sigma
    regate: bool = True  # a gated sighting gets one more test against the next state
    robust_k: float | None = None  # Huber on the projection factors (in sigmas), off by default
    initial_velocity_sigma: tuple[float, float] = (1.0, math.pi)  # m/s, rad/s (initial_pose)
    max_speed_mps: float = 3.0  # the burst fit's twist prior (1-sigma; not a limit)
    max_rate_rad_s: float = 6 * math.pi
    motion_model: str = "ca"  # "ca" constant acceleration (white jerk), "cv" constant velocity
    q_jerk_v: float = 10.0  # (m/s^3)^2/s, "ca" only (tuned as q_v, docs/tracking.md)
    q_jerk_omega: float = 5.0  # (rad/s^3)^2/s, "ca" only
    initial_acceleration_sigma: tuple[float, float] = (5.0, 15.0)  # m/s^2, rad/s^2 ("ca")
    # translation densities scaled by lam ** this, rotation by lam; None: the model's (ca 0.5,
    # cv 1; ``MODEL_DEFAULTS``)
    lam_power_v: float | None = None
    confirm_after_s: float = 0.1  # a (re)start is declared tracking no sooner (its sigma settles)
    adaptive: AdaptiveOptions | None = None  # None: ``default_adaptive(motion_model)``
    health: HealthOptions = field(default_factory=HealthOptions)

    def __post_init__(self) -> None:
        if self.sightings_per_state < 0 or self.covariance_every < 0:
            raise ValueError("sightings_per_state and covariance_every must be >= 1 (0: auto)")
        if not (self.lag_s > 0 and self.q_v > 0 and self.q_omega > 0 and self.gate_chi2 > 0):
            raise ValueError("lag_s, q_v, q_omega and gate_chi2 must be > 0")
        if self.burst < 6 or self.max_rejects < 1:
            raise ValueError("burst >= 6 and max_rejects >= 1 required")
        if self.factorization not in ("auto", "CHOLESKY", "QR"):
            raise ValueError("factorization must be auto, CHOLESKY or QR")
        if self.motion_model not in MOTION_MODELS:
            raise ValueError(f"motion_model must be one of {', '.join(MOTION_MODELS)}")
        if not (self.q_jerk_v > 0 and self.q_jerk_omega > 0):
            raise ValueError("q_jerk_v and q_jerk_omega must be > 0")
        if not min(self.initial_acceleration_sigma) > 0:
            raise ValueError("initial_acceleration_sigma must be > 0")
        if self.lam_power_v is not None and not 0 <= self.lam_power_v <= 1:
            raise ValueError("lam_power_v must be in [0, 1]")
        if not 0 <= self.confirm_after_s <= 0.15:  # the start-up check refuses at 400 tested
            raise ValueError("confirm_after_s must be in [0, 0.15] s")


@dataclass(frozen=True)
class Isam2Summary:
    """Counts of a run (see ``ScaatSummary``), plus states created and GTSAM failures."""

    processed: int
    accepted: int
    gated: int
    initializations: int
    waiting: int
    states: int
    gtsam_failures: int
    usable: bool
    message: str
    max_window_variables: int = 0  # most variables held by the smoother at once (bounded)
    regated: int = 0  # gated sightings accepted at their second test (``regate``)
    leds_refined: int = 0  # distinct LEDs re-estimated and put back into the map
    map_changes: int = 0
    losses: int = 0
    leds_flagged: int = 0
    leds_ever_flagged: int = 0
    lam_peak: float = 1.0


# per motion model: (sightings per state, covariance refresh every N states) when the options
# say 0, and the power of lam on the translation densities. "ca" puts 8 sightings (4 ms) in a
# state: over 2 ms the white-jerk information spans so many orders of magnitude that Cholesky
# reports an indeterminate system (measured: every start fails at 4 and 6 per state, none at 8
# on the tuning seeds); its gate covariance is refreshed every 2 states (8 ms, as "cv"'s 8
# states of 2 ms would be too stale: agile RMS 0.573 -> 0.562 mm from 4 to 2, tuning seed 2).
# "ca" scales its translation densities by sqrt(lam) (``Isam2Options.lam_power_v``): the agile
# motion is 2.5 times faster than the hand-held in translation but 5 times in rotation, so one
# lam that fits the rotation over-inflates the translation (docs/tracking.md).
MODEL_DEFAULTS = {"cv": (4, 8, 1.0), "ca": (8, 2, 0.5)}


def default_adaptive(motion_model: str) -> AdaptiveOptions:
    """The process-noise adaptation of a motion model: the shared defaults for "cv"; for "ca"
    (tuned on agile seeds 1-2 of both generators, hand-held seed 2, start-up seeds 1-6;
    docs/tracking.md):
    - a wider range, a faster and earlier rise (lam_max 20000, up_gain 0.3, up_threshold
      0.35): the white-jerk densities are tuned on slow motion and agile motion needs them
      ~10-10000 times larger within a few sightings (threshold 0.4 -> 0.35: agile seed 2 95.7
      -> 96.2 % inside 3 sigma, RMS +1-2 %; 0.3 costs 4 % RMS). lam_max was 3000 with
      q_jerk_omega 30; with 5 and translation by sqrt(lam) a cap of 3000 held the rotation
      density at a sixth of its earlier ceiling and a jerk-generator corner was lost (agile jerk
      seed 2, 30 s: 40 sightings rejected in a row at lam 3000); 20000 keeps the rotation's
      ceiling (100,000 against 90,000) and gives max errors 1.7-2.1 mm, no loss;
    - a slow decay (half-life 1 s) while the innovations are not clearly smaller than expected,
      a fast one (0.2 s) once they are (statistic under its mean - 0.1): the innovations are a
      weak signal of a too small q (the sensor noise dominates them), so with the shared 0.25 s
      lam falls back between the sinusoid's accelerations and sigma is optimistic (agile seed 2,
      30 s: 92.8 % inside 3 sigma; 96.9 % at 1 s), while on the jerk generator a slow decay
      alone keeps a corner's lam for too long (seed 1: RMS 0.63 -> 0.71 mm; 0.61 with the fast
      decay);
    - d2 capped at 30: with the slow decay reflections ratcheted lam up (start-up seed 5, 3 %
      reflections: lam ~2000 and two estimates 3 sigma off after an accepted reflection); a
      reflection now moves the statistic by at most alpha ln 30 = 0.11;
    - a lone rejected sighting is left out of the statistic (``skip_isolated_rejections``): with
      3 % reflections the rejected ones still lifted lam between real lags (start-up seed 5:
      two estimates over 3 sigma -> 0; seeds 1-6: worst error in the first second 0.99-1.40
      mm, was 1.10-1.52; agile seeds 1-2 of both generators: RMS within 1.5 %)."""
    if motion_model == "ca":
        return AdaptiveOptions(
            up_gain=0.3,
            lam_max=20000.0,
            halving_s=1.0,
            cap_d2=30.0,
            fast_halving_s=0.2,
            fast_below=-0.1,
            up_threshold=0.35,
            skip_isolated_rejections=True,
        )
    return AdaptiveOptions()


# -- graph pieces ---------------------------------------------------------------------------
def start_graph(
    i: int,
    X: gtsam.Pose3,
    cov_X: np.ndarray,
    V: np.ndarray,
    cov_V: np.ndarray,
    sigma_A: np.ndarray | None = None,
) -> gtsam.NonlinearFactorGraph:
    """Priors of the first state of a (re)start: X(i) ~ N(X, cov_X) [omega, v] tangent, V(i) ~
    N(V, cov_V); with ``sigma_A`` (6,) (constant-acceleration model) A(i) ~ N(0, diag(sigma_A^2))."""
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose3(keys.X(i), X, gtsam.noiseModel.Gaussian.Covariance(cov_X)))
    g.add(
        gtsam.PriorFactorVector(
            keys.V(i), np.asarray(V, float), gtsam.noiseModel.Gaussian.Covariance(cov_V)
        )
    )
    if sigma_A is not None:
        g.add(
            gtsam.PriorFactorVector(
                keys.A(i), np.zeros(6), gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma_A))
            )
        )
    return g


def state_keys(i: int, j: int) -> tuple[int, int, int, int, int, int]:
    """(X(i), V(i), A(i), X(j), V(j), A(j)): the two constant-acceleration states."""
    return keys.X(i), keys.V(i), keys.A(i), keys.X(j), keys.V(j), keys.A(j)


def motion_graph(
    i: int, j: int, dt: float, q: np.ndarray, model: str = "cv"
) -> gtsam.NonlinearFactorGraph:
    """The motion factor between states i and j, dt s apart: constant velocity (``model`` "cv",
    q (6,) [omega, v] white-acceleration densities) or constant acceleration ("ca", q the
    white-jerk densities)."""
    g = gtsam.NonlinearFactorGraph()
    if model == "ca":
        g.add(constant_acceleration_factor_world(*state_keys(i, j), dt, q))
    else:
        g.add(constant_velocity_factor_world(keys.X(i), keys.V(i), keys.X(j), keys.V(j), dt, q))
    return g


def interpolated_graph(
    views_c: ViewConstants,
    sightings: list[Sighting],
    leds: np.ndarray,
    uv: np.ndarray,
    i: int,
    j: int,
    offsets: np.ndarray,
    dt: float,
    robust_k: float | None,
    model: str = "cv",
) -> gtsam.NonlinearFactorGraph:
    """The sightings at ``offsets`` (N,) s in (0, dt] after state i, at their GP-interpolated
    poses between states i and j, dt s apart (ideal ``uv`` (N, 2), ``leds`` (N, 3) W), under
    the constant-velocity (``model`` "cv") or constant-acceleration ("ca") prior."""
    g = gtsam.NonlinearFactorGraph()
    if model == "ca":
        g.add(
            projection_factor_interp_ca(
                views_c,
                [s.view for s in sightings],
                leds,
                uv,
                np.array([s.sigma for s in sightings]),
                state_keys(i, j),
                offsets,
                dt,
                robust_k,
            )
        )
        return g
    g.add(
        projection_factor_interp(
            views_c,
            [s.view for s in sightings],
            leds,
            uv,
            np.array([s.sigma for s in sightings]),
            keys.X(i),
            keys.V(i),
            keys.X(j),
            keys.V(j),
            offsets,
            dt,
            robust_k,
        )
    )
    return g


def extrapolated_graph(
    views_c: ViewConstants,
    sightings: list[Sighting],
    leds: np.ndarray,
    uv: np.ndarray,
    j: int,
    t_j: float,
    led_keys: list[int] | None,
    robust_k: float | None,
) -> gtsam.NonlinearFactorGraph:
    """The sightings (t <= t_j) extrapolated from state j; ``led_keys``: LED variables (map
    refinement) instead of the fixed ``leds``."""
    g = gtsam.NonlinearFactorGraph()
    g.add(
        projection_factor_world(
            views_c,
            [s.view for s in sightings],
            leds,
            uv,
            np.array([s.sigma for s in sightings]),
            keys.X(j),
            keys.V(j),
            np.array([s.t - t_j for s in sightings]),
            led_keys,
            robust_k,
        )
    )
    return g


def predict_pose(
    X: gtsam.Pose3, V: np.ndarray, dt: float, A: np.ndarray | None = None
) -> gtsam.Pose3:
    """The constant-velocity prediction dt s after (X, V = [omega body, v W]), or with ``A``
    ([alpha body, a W]) the constant-acceleration one."""
    if A is not None:
        V = V + (dt / 2) * np.asarray(A)
    return gtsam.Pose3(
        X.rotation().compose(gtsam.Rot3.Expmap(dt * V[:3])), X.translation() + dt * V[3:]
    )


class Isam2Tracker:
    """Fixed-lag iSAM2 tracker; feed sightings with ``process`` (returns a PoseEstimate when a
    new state is solved, None otherwise). Pending and held sightings are kept as (sighting,
    ideal u, ideal v, serial): the ideal (u, v) through the correction tables at the LED's
    distance at the gate's prediction."""

    def __init__(
        self,
        model: HeadModel,
        leds: LedMap,
        options: Isam2Options | None = None,
        initial_pose: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.model = model
        self.options = o = options or Isam2Options()
        self.leds = leds.positions.copy()
        self._leds = self.leds.tolist()
        self._led_k = None if leds.k is None else leds.k.tolist()  # non-point LEDs
        self.views_c = ViewConstants(model)
        self._centres = [list(map(float, c)) for c in model.view_centres]
        self._tables = TableConstants(model)
        self.ca = o.motion_model == "ca"
        sps, cov_every, lam_power_v = MODEL_DEFAULTS[o.motion_model]
        self.lam_power_v = lam_power_v if o.lam_power_v is None else o.lam_power_v
        self.sightings_per_state = o.sightings_per_state or sps
        self.covariance_every = o.covariance_every or cov_every
        if self.ca:  # white-jerk densities; the gate's process term is then |tau|^5/20 q
            self.q = np.array([o.q_jerk_omega] * 3 + [o.q_jerk_v] * 3)
            sa_v, sa_w = o.initial_acceleration_sigma
            self._sigma_A = np.array([sa_w] * 3 + [sa_v] * 3)
        else:
            self.q = np.array([o.q_omega] * 3 + [o.q_v] * 3)
            self._sigma_A = None
        self.init = BurstInitializer(
            model,
            self.leds,
            o.burst,
            max_speed_mps=o.max_speed_mps,
            max_rate_rad_s=o.max_rate_rad_s,
            max_gap_s=o.max_gap_s,
        )
        sig = leds.sigma if leds.sigma is not None else np.full(self.leds.shape, o.led_sigma_m)
        self.led_sigma = sig.copy()  # current 1-sigma per axis (refined when refine_map)
        self.refinement = (
            MapRefinement(
                self.leds,
                self._leds,
                self.led_sigma,
                o.released_sigma_m,
                o.suspect_sigma_m,
                o.heal_sigma_m,
            )
            if o.refine_map
            else None
        )
        self.health = LedHealth(len(self.leds), o.health, leds.sigma)
        self.noise = MotionNoise(o.adaptive or default_adaptive(o.motion_model))
        self.check = StartupCheck()
        self.ok = False
        self.smoother: gtsam.IncrementalFixedLagSmoother | None = None
        self.i = 0  # index of the latest state
        self.next_index = 0
        self.X = gtsam.Pose3()
        self.V = np.zeros(6)
        self.t_state = -math.inf
        self.t_started = -math.inf  # time of the latest (re)start's state
        self.cov_X = np.eye(6)
        self.cov_V = np.eye(6)
        self.cov_XV = np.zeros((6, 6))
        self.A = np.zeros(6)  # latest acceleration ("ca"; stays zero under "cv")
        self.cov_full = np.zeros((18, 18)) if self.ca else None  # "ca": (X, V, A) marginal
        self.pending: list[tuple] = []
        self.held: list[tuple] = []  # gated, waiting for their second test
        self.late: list[tuple] = []  # (entries, i, j, t_i, dt) re-accepted, for the next update
        self.n_late = 0
        self.rejects = 0
        self.states_since_cov = 0
        self.states_since_start = 0
        self.n_processed = self.n_accepted = self.n_gated = self.n_init = self.n_wait = 0
        self.n_states = self.n_failures = self.n_lost = 0
        self.max_window = 0
        self.last_innovation = (NAN, NAN)
        self.last_d2 = NAN
        self.last_whitened = (NAN, NAN)
        self.last_reason: Reason | None = None
        self.last_error = ""
        self.events: list[TrackEvent] = []
        self.revisions: list[tuple[int, int, float]] = []
        self.keep_revisions = False
        self.status = "initializing"
        self._gate_state()
        if initial_pose is not None:
            cov = np.diag([1e-6] * 3 + [1e-6] * 3)
            cov_V = np.diag(
                [o.initial_velocity_sigma[1] ** 2] * 3 + [o.initial_velocity_sigma[0] ** 2] * 3
            )
            self._start(initial_pose[0], initial_pose[1], np.zeros(6), cov, cov_V, None)

    @property
    def map_changes(self) -> list[MapChange]:
        """Every LED re-estimated and put back into the map, in time order (empty when the
        refinement is off)."""
        return [] if self.refinement is None else self.refinement.changes

    # -- smoother lifecycle ---------------------------------------------------------------
    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        o = self.options
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(RELINEARIZE_THRESHOLD)
        params.relinearizeSkip = RELINEARIZE_SKIP
        params.enableRelinearization = o.relinearize
        params.enablePartialRelinearizationCheck = False
        params.findUnusedFactorSlots = True  # reuse the marginalized factors' slots (flat memory)
        fact = o.factorization
        if fact == "auto":  # the white-jerk information at 2-3 ms intervals defeats Cholesky
            fact = "QR" if self.ca and self.sightings_per_state < 8 else "CHOLESKY"
        params.setFactorization(fact)
        return gtsam.IncrementalFixedLagSmoother(o.lag_s, params)

    def _commit_leds(self) -> None:
        """Map refinement: read back and drop every LED variable (end, restart, loss)."""
        if self.refinement is not None:
            self._reestimated(self.refinement.commit(self.smoother, self.t_state))

    def _start(self, R, p, V, cov_X, cov_V, t0) -> None:
        self._commit_leds()  # a restart drops the window: keep what it learnt
        self.smoother = self._new_smoother()
        i = self.next_index
        self.next_index += 1
        X = gtsam.Pose3(gtsam.Rot3(np.asarray(R)), np.asarray(p, dtype=float))
        V = np.asarray(V, dtype=float)
        vals = gtsam.Values()
        vals.insert(keys.X(i), X)
        vals.insert(keys.V(i), V)
        ts = 0.0 if t0 is None else float(t0)
        stamps = {keys.X(i): ts, keys.V(i): ts}
        if self.ca:
            vals.insert(keys.A(i), np.zeros(6))
            stamps[keys.A(i)] = ts
        self.smoother.update(start_graph(i, X, cov_X, V, cov_V, self._sigma_A), vals, stamps)
        self.i, self.X, self.V = i, X, V.copy()
        self.A = np.zeros(6)
        if self.ca:
            self.cov_full = np.zeros((18, 18))
            self.cov_full[:6, :6], self.cov_full[6:12, 6:12] = cov_X, cov_V
            self.cov_full[12:, 12:] = np.diag(self._sigma_A**2)
        self.t_state = -math.inf if t0 is None else float(t0)
        self.t_started = self.t_state
        self.cov_X, self.cov_V = np.array(cov_X, dtype=float), np.array(cov_V, dtype=float)
        self.cov_XV = np.zeros((6, 6))
        self._gate_state()
        self.pending, self.held, self.late = [], [], []
        self.rejects = 0
        self.states_since_start = 0
        self.ok = True
        self.n_init += 1
        self.status = "initializing"
        self.check.reset()
        self.noise.restart()

    def _event(self, t: float, kind: str, cause: str, led: int = -1, data=None) -> None:
        if len(self.events) < MAX_EVENTS:  # bounded memory on an endless live stream
            self.events.append(TrackEvent(t, self.n_processed - 1, kind, cause, led, data or {}))

    def _lost(self, t: float, cause: str, since: float | None = None) -> None:
        self._commit_leds()
        self.held, self.late = [], []
        self.ok = False
        self.smoother = None
        self.pending = []
        self.init.reset()
        self.n_lost += 1
        self._event(t, "lost", cause, data={"since": t if since is None else since})

    def _initialize(self, s: Sighting) -> None:
        self.n_wait += 1
        bp: BurstPose | None = self.init.add(s, self.n_processed)
        if self.init.last_refusal:
            self._event(s.t, "burst_refused", self.init.last_refusal)
        if bp is None:
            return
        self._start(bp.R, bp.p, np.concatenate([bp.omega, bp.v]), bp.cov_X, bp.cov_V, bp.t_ref)
        n_out = int((~bp.inliers).sum())
        if self.keep_revisions:
            for k, serial in enumerate(bp.serials):
                r = Reason.BURST if bp.inliers[k] else Reason.BURST_OUTLIER
                self.revisions.append((serial, int(r), float(bp.d2[k])))
        self._event(
            s.t,
            "initialized" if self.n_init == 1 else "reinitialized",
            f"burst of {len(bp.sightings)} sightings solved with its motion: {n_out} outside "
            f"the consensus, chi-square per dof {bp.chi2_dof:.2f}",
            data={"outliers": n_out, "chi2_dof": bp.chi2_dof, "t_ref": bp.t_ref},
        )

    # -- gating ---------------------------------------------------------------------------
    def _q_scaled(self) -> np.ndarray:
        """The motion densities (6,) [omega, v] scaled by the learnt factor: rotation by lam,
        translation by lam ** ``lam_power_v``."""
        lam = self.noise.lam
        p = self.lam_power_v
        s_v = lam if p == 1.0 else lam**p
        return self.q * np.array([lam] * 3 + [s_v] * 3)

    def _q_gate(self) -> np.ndarray:
        """The scaled densities as a diagonal in the gate's [p_W, theta] order."""
        q = self._q_scaled()
        return np.diag(np.concatenate([q[3:], q[:3]]))

    def _gate_state(self) -> None:
        """Per-state constants of the gate: the latest state as a quaternion, position, body
        rate, W velocity, and its covariance in the [p_W, theta] order of ``project_one``'s H."""
        R = self.X.rotation().matrix()
        rq = self.X.rotation().toQuaternion()
        self._g_q = (rq.w(), rq.x(), rq.y(), rq.z())
        self._g_p = np.asarray(self.X.translation()).tolist()
        V = np.asarray(self.V, dtype=float)
        self._g_w = V[:3].tolist()
        self._g_v = V[3:].tolist()
        T = np.zeros((6, 6))  # [theta, t_body] -> [p_W, theta]
        T[0:3, 3:6] = R
        T[3:6, 0:3] = np.eye(3)
        Tv = np.zeros((6, 6))  # [omega, v] -> [p_W, theta] per unit tau
        Tv[0:3, 3:6] = np.eye(3)
        Tv[3:6, 0:3] = np.eye(3)
        if self.ca and self.cov_full is not None:
            # prediction x(tau) = B0 z + tau B1 z + tau^2 B2 z, z = (X, V, A): C(tau) = sum over
            # powers of tau of the B_a Sigma B_b^T terms (``_innovation``)
            A = np.asarray(self.A, dtype=float)
            self._g_al, self._g_a = A[:3].tolist(), A[3:].tolist()
            Z = np.zeros((6, 6))
            B = [np.hstack([T, Z, Z]), np.hstack([Z, Tv, Z]), np.hstack([Z, Z, Tv / 2])]
            S = self.cov_full
            P = [[B[a] @ S @ B[b].T for b in range(3)] for a in range(3)]
            self._g_C0 = P[0][0]
            self._g_C1 = P[0][1] + P[1][0]
            self._g_C2 = P[1][1] + P[0][2] + P[2][0]
            self._g_C3 = P[1][2] + P[2][1]
            self._g_C4 = P[2][2]
            return
        self._g_C0 = T @ self.cov_X @ T.T
        X_V = T @ self.cov_XV @ Tv.T
        self._g_C1 = X_V + X_V.T  # times tau: the pose-twist cross-covariance
        self._g_C2 = Tv @ self.cov_V @ Tv.T

    def _innovation(self, s: Sighting):
        """The sighting against the prediction from the latest state: None if not evaluable,
        else (ideal u, ideal v, d2, e0, e1, H (12 floats), l00, l10, l11) with e = L^-1 dz the
        whitened innovation, S = L L^T = H C(tau) H^T (+ J P_d J^T for an LED under
        re-estimation) + sigma^2 I (module docstring)."""
        tau = s.t - self.t_state if self.t_state > -math.inf else 0.0
        w0, w1, w2 = self._g_w
        v0, v1, v2 = self._g_v
        p = self._g_p
        if self.ca and tau:  # constant acceleration: the twist at tau / 2 times tau
            h = tau / 2
            al, a = self._g_al, self._g_a
            w0, w1, w2 = w0 + h * al[0], w1 + h * al[1], w2 + h * al[2]
            v0, v1, v2 = v0 + h * a[0], v1 + h * a[1], v2 + h * a[2]
        q = quat_exp_mul(self._g_q, tau * w0, tau * w1, tau * w2) if tau else self._g_q
        x = [p[0] + tau * v0, p[1] + tau * v1, p[2] + tau * v2]
        d = self._leds[s.led_id]
        if self._led_k is not None:  # a non-point LED: the point this view sees of it
            d = apparent_one(self.views_c, s.view, q, x, d, self._led_k[s.led_id])
        (pu, pv), depth, Hl = project_one(self.views_c, s.view, q, x, d)
        u, v = s.u, s.v
        if self.model.tables:  # the tables at the LED's distance from the lens
            r = rot_from_quat(*q)
            c = self._centres[s.view]
            dist = math.sqrt(
                sum(
                    (d[k] - (r[3 * k] * c[0] + r[3 * k + 1] * c[1] + r[3 * k + 2] * c[2] + x[k]))
                    ** 2
                    for k in range(3)
                )
            )
            u, v = ideal_one(self._tables, s.view, u, v, dist)
        du, dv = u - pu, v - pv
        if not (depth > 0 and math.isfinite(du) and math.isfinite(dv)):
            return None
        H = np.array(Hl).reshape(2, 6)
        C = self._g_C0
        if tau and self.ca:
            t2 = tau * tau
            C = C + tau * self._g_C1 + t2 * self._g_C2 + (t2 * tau) * self._g_C3
            C = C + (t2 * t2) * self._g_C4 + (abs(tau) ** 5 / 20) * self._q_gate()
        elif tau:
            C = C + tau * self._g_C1 + (tau * tau) * self._g_C2
            C = C + (abs(tau) ** 3 / 3) * self._q_gate()
        S = H @ C @ H.T
        ref = self.refinement
        if ref is not None and s.led_id in ref.active:
            Jd = H[:, 0:3]
            S = S + Jd @ ref.cov[s.led_id] @ Jd.T
        (s00, s01), (_, s11) = S.tolist()
        r2 = s.sigma * s.sigma
        s00 += r2
        s11 += r2
        if not s00 > 0:
            return None
        l00 = math.sqrt(s00)
        l10 = s01 / l00
        m = s11 - l10 * l10
        if not m > 0:
            return None
        l11 = math.sqrt(m)
        e0 = du / l00
        e1 = (dv - l10 * e0) / l11
        self.last_innovation = (du, dv)
        return u, v, e0 * e0 + e1 * e1, e0, e1, Hl, l00, l10, l11

    def _test(self, s: Sighting) -> tuple[Reason, tuple | None]:
        """Gate one sighting, feed the LED health test and the process-noise adaptation;
        (reason, pending entry or None)."""
        inn = self._innovation(s)
        if inn is None:
            return Reason.INVALID, None
        u, v, d2, e0, e1, Hl, l00, l10, l11 = inn
        self.last_d2 = d2
        self.last_whitened = (e0, e1)
        gated = d2 > self.options.gate_chi2
        led = s.led_id
        ref = self.refinement
        if ref is None or led not in ref.active:
            flagged = self.health.flagged[led]
            verdict = self.health.observe(led, gated, e0, e1, Hl, l00, l10, l11, s.t)
            if verdict is not None:
                self._led_verdict(led, verdict, s.t)
            if flagged or (verdict == "flagged" and ref is None):
                return Reason.LED_FLAGGED, None
        self.noise.update(d2, s.t, gated)
        entry = (s, u, v, self.n_processed)
        return (Reason.GATED if gated else Reason.ACCEPTED), entry

    def _regate(self, i: int, j: int, t_i: float, dt: float) -> None:
        """Second and last test of the sightings gated since the previous state, against the
        new state (which now holds the sightings around them: a valid sighting rejected in the
        tail of the first test's distribution usually passes, an outlier does not). Those that
        pass join the next update as interpolated factors on the interval (i, j) they belong
        to; their times are all before the new state's, so no estimate uses a future sighting.
        A filter cannot do this: it has no past states left to attach the sighting to."""
        keep = self.last_innovation
        ok = []
        for e in self.held:
            if t_i < e[0].t and (
                self.refinement is None or e[0].led_id not in self.refinement.active
            ):
                inn = self._innovation(e[0])
                if inn is not None and inn[2] <= self.options.gate_chi2:
                    ok.append(e)
                    if self.keep_revisions:
                        self.revisions.append((e[3], int(Reason.REACCEPTED), inn[2]))
        self.last_innovation = keep
        self.held = []
        if ok:
            self.late.append((ok, i, j, t_i, dt))
            self.n_late += len(ok)

    # -- LED health and re-estimation -----------------------------------------------------
    def _led_verdict(self, led: int, verdict: str, t: float) -> None:
        ev = self.health.evidence(led)
        if verdict == "healed":
            self._event(
                t, "led_healed", f"LED {led}: its sightings fit again (T {ev['T']:.1f})", led, ev
            )
            return
        d = np.array(ev.get("displacement_m", [NAN] * 3)) * 1e3
        text = (
            f"LED {led}: {ev.get('record_rejected', 0)} of its last "
            f"{ev.get('record_sightings', 0)} sightings rejected, consistent displacement test "
            f"T {ev['T']:.1f} > {ev['flag_chi2']:g} (3 dof); displacement about "
            f"({d[0]:.2f}, {d[1]:.2f}, {d[2]:.2f}) mm"
        )
        if self.refinement is not None:
            self.refinement.activate(led, t)
            text += (
                f"; re-estimating it (prior released to {self.options.released_sigma_m * 1e3:g} mm)"
            )
        self._event(t, "led_flagged", text, led, ev)

    def _reestimated(self, changes: list[MapChange]) -> None:
        for c in changes:
            self.health.flagged[c.led_id] = False
            self.health.reset(c.led_id, c.sigma)
            self._event(
                c.t,
                "led_reestimated",
                f"LED {c.led_id} re-estimated from {c.n_sightings} sightings: moved "
                f"{np.linalg.norm(c.delta) * 1e3:.2f} mm, sigma ({c.sigma[0] * 1e3:.3f}, "
                f"{c.sigma[1] * 1e3:.3f}, {c.sigma[2] * 1e3:.3f}) mm",
                c.led_id,
                {"before": c.before.tolist(), "after": c.after.tolist(), "sigma": c.sigma.tolist()},
            )

    # -- adding a state -------------------------------------------------------------------
    def _led_points(self, sightings: list[Sighting]) -> np.ndarray:
        """(N, 3) the points the sightings see: their LEDs, or on a non-point map the apparent
        points from the latest state (``kernels.apparent_one``; they move by ~k / range per
        radian of the pose, so the window's corrections leave them unchanged)."""
        pts = self.leds[[s.led_id for s in sightings]]
        if self._led_k is None:
            return pts
        q, p = self._g_q, self._g_p
        return np.array(
            [
                apparent_one(self.views_c, s.view, q, p, pts[n].tolist(), self._led_k[s.led_id])
                for n, s in enumerate(sightings)
            ]
        )

    def _late_graph(self) -> gtsam.NonlinearFactorGraph:
        """The re-accepted sightings (``late``) as interpolated factors on the intervals they
        belong to; clears the list."""
        g = gtsam.NonlinearFactorGraph()
        for late, li, lj, t_i, ldt in self.late:
            ss = [e[0] for e in late]
            g.push_back(
                interpolated_graph(
                    self.views_c,
                    ss,
                    self._led_points(ss),
                    np.array([[e[1], e[2]] for e in late]),
                    li,
                    lj,
                    np.maximum(np.array([x.t for x in ss]) - t_i, 1e-9),
                    ldt,
                    self.options.robust_k,
                    self.options.motion_model,
                )
            )
        self.late = []
        return g

    def _state_graph(
        self, batch: list[tuple], i: int, j: int, dt: float, values: gtsam.Values, stamps: dict
    ) -> tuple[gtsam.NonlinearFactorGraph, dict]:
        """Factors of a new state j after i: motion (densities times lam), the batch's
        sightings of fixed LEDs (interpolated), of LEDs under re-estimation (extrapolated, LED
        variables with their priors), the re-accepted late sightings; and the refinement's
        leaving LEDs."""
        o = self.options
        t_new = batch[-1][0].t
        ref = self.refinement
        act = [e for e in batch if ref is not None and e[0].led_id in ref.active]
        fixed = [e for e in batch if ref is None or e[0].led_id not in ref.active]
        g = motion_graph(i, j, dt, self._q_scaled(), o.motion_model)
        if fixed:
            ss = [e[0] for e in fixed]
            leds = self._led_points(ss)
            uv = np.array([[e[1], e[2]] for e in fixed])
            if self.t_state < t_new:
                offsets = np.maximum(np.array([s.t - t_new for s in ss]) + dt, 1e-9)
                g.push_back(
                    interpolated_graph(
                        self.views_c, ss, leds, uv, i, j, offsets, dt, o.robust_k, o.motion_model
                    )
                )
            else:
                g.push_back(
                    extrapolated_graph(self.views_c, ss, leds, uv, j, t_new, None, o.robust_k)
                )
        leaving: dict = {}
        if ref is not None:
            ss = [e[0] for e in act]
            leaving = ref.leaving(self.smoother, ss, t_new, o.lag_s)
            if act:
                priors, led_keys = ref.led_terms(ss, t_new, values, stamps)
                g.push_back(priors)
                uv = np.array([[e[1], e[2]] for e in act])
                leds = self.leds[[s.led_id for s in ss]]
                g.push_back(
                    extrapolated_graph(self.views_c, ss, leds, uv, j, t_new, led_keys, o.robust_k)
                )
        g.push_back(self._late_graph())
        return g, leaving

    def _update(self, g, values, stamps, j: int, leaving: dict) -> tuple | None:
        """Smoother update with the new state j; (X_j, V_j) or None after a GTSAM failure (the
        track is then lost). Refreshes the gate's joint marginal when due."""
        o = self.options
        try:
            self.smoother.update(g, values, stamps)
            if self.refinement is not None:
                self._reestimated(self.refinement.apply_gone(self.smoother, leaving, self.t_state))
            X = self.smoother.calculateEstimatePose3(keys.X(j))
            V = self.smoother.calculateEstimateVector(keys.V(j))
            if self.ca:
                self.A = np.asarray(self.smoother.calculateEstimateVector(keys.A(j)))
            self.states_since_cov += 1
            self.states_since_start += 1
            if (
                self.states_since_cov >= self.covariance_every
                or self.states_since_start <= o.settle_states
            ):
                ks = [keys.X(j), keys.V(j)] + ([keys.A(j)] if self.ca else [])
                C = self.smoother.getISAM2().jointMarginalCovariance(ks).fullMatrix()
                self.cov_X, self.cov_V, self.cov_XV = C[:6, :6], C[6:12, 6:12], C[:6, 6:12]
                if self.ca:
                    self.cov_full = C
                self.states_since_cov = 0
        except RuntimeError as exc:
            self.last_error = str(exc)
            self.n_failures += 1
            if self.refinement is not None:
                self.refinement.window.clear()  # the smoother is gone: nothing to read back
            self.smoother = None
            self._lost(self.t_state, f"smoother failure: {exc}".splitlines()[0][:200])
            return None
        return X, V

    def _add_state(self) -> PoseEstimate | None:
        batch = self.pending
        self.pending = []
        t_new = batch[-1][0].t
        if self.t_state == -math.inf:
            self.t_state = batch[0][0].t
        dt = max(t_new - self.t_state, 1e-6)
        i, j = self.i, self.next_index
        self.next_index += 1
        values = gtsam.Values()
        stamps = {keys.X(j): t_new, keys.V(j): t_new}
        g, leaving = self._state_graph(batch, i, j, dt, values, stamps)
        if self.ca:
            stamps[keys.A(j)] = t_new
            values.insert(keys.X(j), predict_pose(self.X, self.V, dt, self.A))
            values.insert(keys.V(j), self.V + dt * self.A)
            values.insert(keys.A(j), self.A)
        else:
            values.insert(keys.X(j), predict_pose(self.X, self.V, dt))
            values.insert(keys.V(j), self.V)
        t_i = self.t_state
        solved = self._update(g, values, stamps, j, leaving)
        if solved is None:
            return None
        X, V = solved
        if not (np.all(np.isfinite(X.translation())) and np.all(np.isfinite(V))):
            self._lost(t_new, "non-finite state")
            return None
        self.i, self.X, self.V, self.t_state = j, X, np.asarray(V), t_new
        self._gate_state()
        self.n_states += 1
        if self.held:
            self._regate(i, j, t_i, dt)
        if self.n_states % 64 == 0:  # the smoother's size, sampled: it must stay bounded
            self.max_window = max(self.max_window, self.window_variables())
        return self.estimate()

    def window_variables(self) -> int:
        """Number of variables the smoother holds now (poses, twists, LEDs in the window)."""
        return 0 if self.smoother is None else len(self.smoother.timestamps())

    def finish(self) -> None:
        """End of stream: read back the LEDs still in the window; the LEDs still under
        re-estimation are logged as "unfinished" changes (map refinement)."""
        self._commit_leds()
        if self.refinement is not None:
            self.refinement.changes.extend(self.refinement.unfinished(self.t_state))

    def refined_map(self) -> LedMap:
        """The LED map after online refinement (the input map if it is off)."""
        return LedMap(
            self.leds.copy(),
            self.led_sigma.copy(),
            None if self._led_k is None else np.array(self._led_k),
        )

    # -- public ---------------------------------------------------------------------------
    def process(self, s: Sighting) -> PoseEstimate | None:
        """Consume one sighting (in time order)."""
        self.n_processed += 1
        o = self.options
        self.last_d2 = NAN
        self.last_whitened = (NAN, NAN)
        if self.ok and self.t_state > -math.inf and s.t - self.t_state > o.max_gap_s:
            gap = s.t - self.t_state
            self._lost(
                s.t, f"gap in the stream of {gap:.3f} s (over {o.max_gap_s:g} s)", self.t_state
            )
            self.last_reason = Reason.GAP
            self._initialize(s)
            return None
        if not self.ok:
            self.last_reason = Reason.WAITING
            self._initialize(s)
            return None
        reason, entry = self._test(s)
        self.last_reason = reason
        if reason == Reason.LED_FLAGGED:
            return None
        rejected = reason != Reason.ACCEPTED
        if self.status != "tracking" and reason != Reason.INVALID:
            verdict = self.check.add(self.last_d2, rejected)
            if verdict == "confirmed" and s.t - self.t_started >= o.confirm_after_s:
                self.status = "tracking"
                self._event(s.t, "confirmed", "start-up confirmed: " + self.check.summary())
            elif verdict == "refused":
                self.last_reason = Reason.LOST
                self._lost(s.t, "start-up not confirmed: " + self.check.summary())
                return None
        if rejected:
            self.n_gated += 1
            self.rejects += 1
            if o.regate and entry is not None and self.t_state > -math.inf:
                self.held.append(entry)
            if self.rejects >= o.max_rejects:
                self.last_reason = Reason.LOST
                self._lost(s.t, f"{o.max_rejects} consecutive sightings rejected")
            return None
        self.rejects = 0
        self.n_accepted += 1
        self.pending.append(entry)
        if len(self.pending) < self.sightings_per_state:
            return None
        est = self._add_state()
        if est is None and not self.ok:
            self.last_reason = Reason.LOST
        return est

    def estimate(self) -> PoseEstimate:
        """Latest state as a PoseEstimate."""
        R = self.X.rotation().matrix()
        cov_p = R @ self.cov_X[3:, 3:] @ R.T
        return PoseEstimate(
            self.t_state,
            R,
            np.asarray(self.X.translation()),
            self.V[3:].copy(),
            self.V[:3].copy(),
            np.sqrt(np.maximum(np.diag(cov_p), 0.0)),
            np.sqrt(np.maximum(np.diag(self.cov_X)[:3], 0.0)),
            self.status,
        )

    @property
    def tracking(self) -> bool:
        return self.ok

    def summary(self) -> Isam2Summary:
        usable = self.n_states > 0 and self.ok
        msg = "" if usable else ("never initialized" if self.n_init == 0 else "track lost at end")
        ref = self.refinement
        flags = self.health.counts()
        return Isam2Summary(
            self.n_processed,
            self.n_accepted,
            self.n_gated,
            self.n_init,
            self.n_wait,
            self.n_states,
            self.n_failures,
            usable,
            msg,
            max(self.max_window, self.window_variables()),
            self.n_late,
            0 if ref is None else ref.leds_refined,
            0 if ref is None else len(ref.changes),
            self.n_lost,
            int(flags["flagged"].sum()),
            int((flags["times_flagged"] > 0).sum()),
            self.noise.lam_peak,
        )

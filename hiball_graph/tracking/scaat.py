"""SCAAT: the extended Kalman filter fed one sighting at a time (thesis §2.4, docs/system.md: tracking) — baseline.

State (eq. 2.6), 12 elements in the thesis's order: x = [p (3, m, W), v (3, m/s, W),
dtheta (3, rad), omega (3, rad/s)]; the orientation is kept outside as a unit quaternion
(here its rotation matrix R, world_from_head), eq. 2.7.

Incremental orientation vs GTSAM's tangent: the thesis composes q <- q (x) dq(dtheta) (eq. 2.23),
a right (body-frame) increment, R <- R Exp(dtheta): exactly GTSAM's Pose3 rotation tangent, so
the measurement Jacobian w.r.t. dtheta is the omega block of ``head.project``'s pose Jacobian.
The position, however, is in W here (the thesis's x, y, z), while GTSAM's translation tangent is
in the body frame (t' = t + R v); so d h / d p = -d h / d LED (= -J_point), not the v block.
omega is the body rate (R(t + dt) = R(t) Exp(omega dt)).

Step for a sighting at time t (eq. 2.14-2.24):
1. predict over dt: x <- A(dt) x (eq. 2.9: p += v dt, dtheta += omega dt), P <- A P A^T + Q(dt)
   with Q(dt) the discretized white acceleration of spectral densities q_v ((m/s)^2/s) and
   q_omega ((rad/s)^2/s) per axis: [[dt^3/3, dt^2/2], [dt^2/2, dt]] q;
   the predicted increment is folded into R at once (R <- R Exp(dtheta), dtheta <- 0), so h and
   H below are evaluated exactly at the predicted orientation (the increment's covariance is
   carried over unchanged: first order, dtheta ~ omega dt ~ 1e-3 rad);
2. measurement model h (eq. 2.10-2.12, pinhole view model) and H (2 x 12, eq. 2.13, 2.18);
3. innovation dz = z - h, S = H P H^T + sigma^2 I, chi-square gate d^2 = dz^T S^-1 dz
   (rejected sightings leave the state untouched and are counted);
4. gain G = P H^T S^-1 (eq. 2.19), x <- x + G dz (eq. 2.20), P <- (I - G H) P (eq. 2.21);
5. quaternion reset: R <- R Exp(dtheta), dtheta <- 0 (eq. 2.22-2.24).

LED auto-calibration (eq. 2.25-2.28, ``autocalibrate``): the sighted LED's position d joins the
state (A_d = I, Q_d = 0) and H gains the block d h / d d = -d h / d p. Only LEDs under
re-estimation take part (docs/tracking.md: LED health): those flagged by the LED health test
(``health``; P_d released to ``released_sigma_m``) and those whose map sigma exceeds
``suspect_sigma_m`` (P_d = their map sigma^2); the gate of their sightings includes P_d, so it is
as wide as their uncertainty. The thesis writes d, P_d back after the step and drops their
correlation with the pose; then the error of the pose at each sighting leaks into d while P_d
shrinks as if it did not (measured: moved LEDs 0.5-0.7 mm off with sigma 0.15 mm). Here an LED
stays in the state while it is sighted: P grows to 12 + 3 k rows for k such *joint* LEDs (at most
``joint_leds``), every step keeps the LED-pose cross-covariance, so a later sighting of any LED
that corrects the pose corrects the joint LEDs too (one Kalman filter on the joint state; A is
the identity on the LEDs, so the prediction touches the pose rows and columns only). A joint
LED not sighted for ``joint_lag_s`` leaves the state (its marginal P_d kept, its correlation
dropped, as the iSAM2 tracker's LED variables leave its window) and re-enters when sighted
again; beyond ``joint_leds`` LEDs, or with ``joint_leds`` 0, an LED is updated alone as in the
thesis. An LED is committed back to the map (logged as a ``MapChange``: before, after, sigma)
once its sigma is at most ``heal_sigma_m`` when it leaves the state (after its pass of
sightings); the others stay fixed. Without ``autocalibrate`` a flagged LED's sightings are tested
and recorded but not used, until the test says it is healed.

Process noise: Q(dt) is scaled by the factor lam of ``adaptive.MotionNoise``, learnt from the
innovations (lam = 1 is the tuned q_v, q_omega; fast motion raises it, slow motion brings it back).

Implementation (for speed: ~40,000 sightings/s on one core, docs/tracking.md): the state is held
internally in the order [p, dtheta, v, omega], so that H is non-zero on the first 6 columns only
and A(dt) = [[I6, dt I6], [0, I6]] (A and Q are cached: at a fixed sighting rate dt repeats);
the orientation is a unit quaternion of Python floats, the 12-vector a Python list; the
projection and its 2 x 6 Jacobian are scalar Python (``kernels.project_one``, tested equal to
``head.project``). The update uses the 2 x 2 Cholesky factor L of S: W = P H^T L^-T,
x += W (L^-1 dz), P -= W W^T (exactly symmetric); P is re-symmetrized every 16 predictions
(A P A^T is symmetric only up to rounding). ``x``, ``R`` and ``covariance()`` give the state in
the thesis's order.

Initialization (§2.4.3): the thesis searches by brute force; here a burst of sightings is solved
robustly with its motion (``initialization``: consensus over the burst, constant-velocity fit);
the filter starts at the burst's mean time with its pose, twist and covariance (the burst is not
replayed: its information is in that start). The track is reported ``initializing`` until its
own innovations confirm it (``adaptive.StartupCheck``), then ``tracking``. Lost track:
``max_rejects`` consecutive rejected sightings, a non-finite state, a gap in the stream longer
than ``max_gap_s`` or a start its innovations refuse restart the initialization. Every decision
is visible (``decisions``): ``last_reason``, ``last_d2``, ``last_whitened`` after each
``process``, ``events`` and (when ``keep_revisions``) ``revisions``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hiball_graph.geometry import quat_from_rotation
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
from hiball_graph.tracking.refinement import MapChange

__all__ = ["ScaatOptions", "ScaatSummary", "ScaatTracker", "scaat_A", "scaat_Q"]

# internal state order [p, dtheta, v, omega] -> thesis order [p, v, dtheta, omega]: x_thesis =
# x_internal[_PERM]. Internally H is non-zero on the first 6 columns only (p, dtheta) and
# A(dt) = [[I6, dt I6], [0, I6]].
_PERM = np.array([0, 1, 2, 6, 7, 8, 3, 4, 5, 9, 10, 11])
_SYMMETRIZE_EVERY = 16  # steps between explicit symmetrizations of P (rounding only)
NAN = math.nan


@dataclass(frozen=True)
class ScaatOptions:
    """Settings of the SCAAT filter (module docstring)."""

    q_v: float = 0.03  # (m/s)^2/s, white acceleration spectral density per axis (as iSAM2's)
    q_omega: float = 0.05  # (rad/s)^2/s
    gate_chi2: float = CHI2_2DOF_999
    max_rejects: int = 40
    max_gap_s: float = 0.1
    burst: int = 30
    output_every: int = 4  # one PoseEstimate per this many processed sightings
    autocalibrate: bool = False  # re-estimate flagged and suspect LEDs (module docstring)
    led_sigma_m: float = 5e-4  # map sigma when the map has none
    released_sigma_m: float = 0.01  # P_d of a flagged LED when its re-estimation starts
    suspect_sigma_m: float = 5e-4  # LEDs whose map sigma exceeds this are re-estimated
    heal_sigma_m: float = 1.5e-4  # re-estimated LEDs go back to the map at this sigma
    joint_leds: int = 32  # LEDs under re-estimation held jointly with the pose (module doc.)
    joint_lag_s: float = 0.5  # a joint LED not sighted for this long leaves the joint state
    initial_velocity_sigma: tuple[float, float] = (1.0, math.pi)  # m/s, rad/s (initial_pose)
    max_speed_mps: float = 3.0  # the burst fit's twist prior (1-sigma; not a limit)
    max_rate_rad_s: float = 6 * math.pi
    adaptive: AdaptiveOptions = field(default_factory=AdaptiveOptions)
    health: HealthOptions = field(default_factory=HealthOptions)

    def __post_init__(self) -> None:
        if not (self.q_v > 0 and self.q_omega > 0 and self.gate_chi2 > 0):
            raise ValueError("q_v, q_omega and gate_chi2 must be > 0")
        if self.burst < 6 or self.output_every < 1 or self.max_rejects < 1:
            raise ValueError("burst >= 6, output_every >= 1 and max_rejects >= 1 required")
        if self.joint_leds < 0 or not self.joint_lag_s > 0:
            raise ValueError("joint_leds >= 0 and joint_lag_s > 0 required")


@dataclass(frozen=True)
class ScaatSummary:
    """Counts of a run: processed, accepted, gated (rejected) sightings; initializations (first
    included); sightings spent waiting for initialization; LEDs re-estimated; losses; LEDs
    flagged now and ever; the largest process-noise factor."""

    processed: int
    accepted: int
    gated: int
    initializations: int
    waiting: int
    leds_calibrated: int
    usable: bool
    message: str
    losses: int = 0
    leds_flagged: int = 0
    leds_ever_flagged: int = 0
    map_changes: int = 0
    lam_peak: float = 1.0


def scaat_A(dt: float) -> np.ndarray:
    """State transition A(dt) (12, 12), eq. 2.9."""
    A = np.eye(12)
    A[0:3, 3:6] = dt * np.eye(3)
    A[6:9, 9:12] = dt * np.eye(3)
    return A


def scaat_Q(dt: float, q_v: float, q_omega: float) -> np.ndarray:
    """Process noise Q(dt) (12, 12) of a white acceleration (module docstring)."""
    Q = np.zeros((12, 12))
    for a, q in ((0, q_v), (6, q_omega)):
        I3 = np.eye(3) * q
        Q[a : a + 3, a : a + 3] = dt**3 / 3 * I3
        Q[a : a + 3, a + 3 : a + 6] = dt**2 / 2 * I3
        Q[a + 3 : a + 6, a : a + 3] = dt**2 / 2 * I3
        Q[a + 3 : a + 6, a + 3 : a + 6] = dt * I3
    return Q


def state_covariance(R: np.ndarray, cov_X: np.ndarray, cov_V: np.ndarray) -> np.ndarray:
    """SCAAT's internal P (12, 12) [p_W, theta, v_W, omega] from a pose covariance in the Pose3
    tangent [theta, t_body] and a twist covariance [omega, v_W] (no cross terms)."""
    P = np.zeros((12, 12))
    P[0:3, 0:3] = R @ cov_X[3:, 3:] @ R.T
    P[3:6, 3:6] = cov_X[:3, :3]
    P[0:3, 3:6] = R @ cov_X[3:, :3]
    P[3:6, 0:3] = P[0:3, 3:6].T
    P[6:9, 6:9] = cov_V[3:, 3:]
    P[9:12, 9:12] = cov_V[:3, :3]
    P[6:9, 9:12] = cov_V[3:, :3]
    P[9:12, 6:9] = P[6:9, 9:12].T
    return P


class ScaatTracker:
    """SCAAT filter; feed sightings with ``process`` (returns a PoseEstimate every
    ``output_every`` processed sightings while a track is up, None otherwise).

    Internals, for speed (module docstring, "Implementation"): the state is held in the order
    [p, dtheta, v, omega] (``_PERM`` maps it to the thesis's), the orientation as a unit
    quaternion of Python floats, the position, velocities as a Python list.
    """

    def __init__(
        self,
        model: HeadModel,
        leds: LedMap,
        options: ScaatOptions | None = None,
        initial_pose: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.model = model
        self.options = o = options or ScaatOptions()
        self.views = ViewConstants(model)
        self._centres = [list(map(float, c)) for c in model.view_centres]
        self._tables = TableConstants(model)
        self.leds = leds.positions.copy()
        self._leds = self.leds.tolist()  # per-LED [x, y, z]: scalar access without numpy
        self._led_k = None if leds.k is None else leds.k.tolist()  # non-point LEDs
        base = leds.sigma if leds.sigma is not None else np.full(self.leds.shape, o.led_sigma_m)
        self.led_sigma = base.copy()
        self.active: dict[int, list] = {}  # LED under re-estimation -> [P_d, before, t0, n]
        self.changes: list[MapChange] = []
        if o.autocalibrate:
            for j in np.flatnonzero(np.max(base, axis=1) > o.suspect_sigma_m):
                self.active[int(j)] = [np.diag(base[j] ** 2), self.leds[j].copy(), 0.0, 0]
        self.led_touched = np.zeros(len(self.leds), dtype=bool)
        # LEDs under re-estimation held jointly with the pose: LED self._joint[i] is P's rows and
        # columns 12 + 3 i .. 15 + 3 i (its P_d there, act[0] stale while it is joint)
        self._joint: list[int] = []
        self._jcol: dict[int, int] = {}
        self._jids = np.zeros(0, dtype=np.int64)
        self._jlast: dict[int, float] = {}  # joint LED -> time last sighted (s)
        self.health = LedHealth(len(self.leds), o.health, leds.sigma)
        self.noise = MotionNoise(o.adaptive)
        self.check = StartupCheck()
        self.init = BurstInitializer(
            model,
            self.leds,
            o.burst,
            max_speed_mps=o.max_speed_mps,
            max_rate_rad_s=o.max_rate_rad_s,
            max_gap_s=o.max_gap_s,
        )
        self._x = [0.0] * 12  # internal order [p, dtheta (always 0 between steps), v, omega]
        self._q = (1.0, 0.0, 0.0, 0.0)  # world_from_head, (w, x, y, z)
        self.P = np.eye(12)  # internal order
        self._dt = math.nan  # dt of the cached A, A^T, Q (Q for lam = 1)
        self._A = self._AT = self._Q = None
        self._since_sym = 0
        self.t = -math.inf
        self.ok = False
        self.rejects = 0
        self.n_processed = self.n_accepted = self.n_gated = self.n_init = self.n_wait = 0
        self.n_lost = 0
        self.since_output = 0
        self.last_innovation = (NAN, NAN)
        self.last_d2 = NAN
        self.last_whitened = (NAN, NAN)
        self.last_reason: Reason | None = None
        self.events: list[TrackEvent] = []
        self.revisions: list[tuple[int, int, float]] = []
        self.keep_revisions = False
        self.status = "initializing"
        if initial_pose is not None:
            R = np.asarray(initial_pose[0], dtype=float)
            P = state_covariance(R, np.eye(6) * 1e-6, np.eye(6))
            P[6:9, 6:9] = np.eye(3) * o.initial_velocity_sigma[0] ** 2
            P[9:12, 9:12] = np.eye(3) * o.initial_velocity_sigma[1] ** 2
            self._start_state(R, initial_pose[1], np.zeros(3), np.zeros(3), P, -math.inf)

    # -- state in the thesis's order (eq. 2.6) -----------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """State (12,) in the thesis's order [p, v, dtheta, omega] (dtheta is 0 between steps)."""
        return np.array(self._x)[_PERM]

    @property
    def R(self) -> np.ndarray:
        """Orientation world_from_head (3, 3)."""
        return np.array(rot_from_quat(*self._q)).reshape(3, 3)

    def covariance(self) -> np.ndarray:
        """P (12, 12) in the thesis's order."""
        return self.P[0:12, 0:12][np.ix_(_PERM, _PERM)]

    @property
    def map_changes(self) -> list[MapChange]:
        """Every LED committed back to the map by the re-estimation, in time order."""
        return self.changes

    # -- state handling --------------------------------------------------------------------
    def _start_state(self, R, p, v, omega, P, t0) -> None:
        for j in list(self._joint):  # a new pose: the joint LEDs keep their own covariance
            self._leave(j)
            self._maybe_commit(j, self.t)
        self._q = tuple(quat_from_rotation(np.asarray(R, dtype=float)).tolist())
        self._x = [float(p[0]), float(p[1]), float(p[2]), 0.0, 0.0, 0.0]
        self._x += [float(v[0]), float(v[1]), float(v[2])]
        self._x += [float(omega[0]), float(omega[1]), float(omega[2])]
        self.P = np.array(P, dtype=float)
        self.t = t0
        self.ok = True
        self.rejects = 0
        self.n_init += 1
        self.status = "initializing"
        self.check.reset()
        self.noise.restart()

    def _event(self, t: float, kind: str, cause: str, led: int = -1, data=None) -> None:
        if len(self.events) < MAX_EVENTS:  # bounded memory on an endless live stream
            self.events.append(TrackEvent(t, self.n_processed - 1, kind, cause, led, data or {}))

    def _lost(self, t: float, cause: str, since: float | None = None) -> None:
        self.ok = False
        self.n_lost += 1
        self.init.reset()
        self._event(t, "lost", cause, data={"since": t if since is None else since})

    def _initialize(self, s: Sighting) -> None:
        self.n_wait += 1
        bp: BurstPose | None = self.init.add(s, self.n_processed)
        if self.init.last_refusal:
            self._event(s.t, "burst_refused", self.init.last_refusal)
        if bp is None:
            return
        self._start_state(
            bp.R, bp.p, bp.v, bp.omega, state_covariance(bp.R, bp.cov_X, bp.cov_V), bp.t_ref
        )
        self._burst_decisions(bp)

    def _burst_decisions(self, bp: BurstPose) -> None:
        """Revise the burst's sightings (used or not) and say how the track started."""
        n_out = int((~bp.inliers).sum())
        if self.keep_revisions:
            for k, serial in enumerate(bp.serials):
                r = Reason.BURST if bp.inliers[k] else Reason.BURST_OUTLIER
                self.revisions.append((serial, int(r), float(bp.d2[k])))
        kind = "initialized" if self.n_init == 1 else "reinitialized"
        self._event(
            bp.sightings[-1].t,
            kind,
            f"burst of {len(bp.sightings)} sightings solved with its motion: {n_out} outside "
            f"the consensus, chi-square per dof {bp.chi2_dof:.2f}",
            data={"outliers": n_out, "chi2_dof": bp.chi2_dof, "t_ref": bp.t_ref},
        )

    # -- one filter step ------------------------------------------------------------------
    def _predict(self, dt: float) -> None:
        # At a fixed sighting rate dt repeats (up to the rounding of the timestamps): A and Q are
        # cached and rebuilt only when dt changes by more than 1e-9 relative.
        if abs(dt - self._dt) > 1e-9 * dt or self._A is None:
            o = self.options
            A = np.eye(12)
            A[0:6, 6:12] += dt * np.eye(6)  # internal order: [p, dtheta] += dt [v, omega]
            qd = np.array([o.q_v] * 3 + [o.q_omega] * 3)
            Q = np.zeros((12, 12))
            i6 = np.arange(6)
            Q[i6, i6] = dt**3 / 3 * qd
            Q[i6, i6 + 6] = Q[i6 + 6, i6] = dt**2 / 2 * qd
            Q[i6 + 6, i6 + 6] = dt * qd
            self._dt, self._A, self._AT, self._Q = dt, A, np.ascontiguousarray(A.T), Q
        lam = self.noise.lam
        if self._joint:  # A = [[I6, dt I6], [0, I6]] on the pose, I on the joint LEDs
            P = self.P
            P[0:6, :] += dt * P[6:12, :]
            P[:, 0:6] += dt * P[:, 6:12]
            P[0:12, 0:12] += lam * self._Q
        else:
            P = self._A @ self.P @ self._AT
            if lam == 1.0:
                P += self._Q
            else:
                P += lam * self._Q
        self._since_sym += 1
        if self._since_sym >= _SYMMETRIZE_EVERY:  # A P A^T is symmetric only up to rounding
            P += P.T
            P *= 0.5
            self._since_sym = 0
        self.P = P
        x = self._x
        x[0] += dt * x[6]
        x[1] += dt * x[7]
        x[2] += dt * x[8]
        # fold the predicted increment dtheta = omega dt into the quaternion at once
        self._q = quat_exp_mul(self._q, dt * x[9], dt * x[10], dt * x[11])

    def _ideal(self, s: Sighting) -> tuple[float, float]:
        """The measured (u, v) through the head's correction tables at the LED's distance from
        the lens at the predicted pose."""
        if not self.model.tables:
            return s.u, s.v
        r = rot_from_quat(*self._q)
        c = self._centres[s.view]
        x, d = self._x, self._leds[s.led_id]
        dist = math.sqrt(
            sum(
                (d[i] - (r[3 * i] * c[0] + r[3 * i + 1] * c[1] + r[3 * i + 2] * c[2] + x[i])) ** 2
                for i in range(3)
            )
        )
        return ideal_one(self._tables, s.view, s.u, s.v, dist)

    def _step(self, s: Sighting) -> Reason:
        """Predict to the sighting, test it, update with it if accepted; returns its reason."""
        if self.t > -math.inf:
            dt = s.t - self.t
            if dt > 0:
                self._predict(dt)
        if s.t > self.t:
            self.t = s.t
        led = s.led_id
        view = s.view
        x = self._x
        act = self.active.get(led)
        c = None  # the LED's first column in P when it is held jointly with the pose
        if act is not None:
            c = self._jcol.get(led)
            if c is None and len(self._joint) < self.options.joint_leds:
                c = self._join(led)
            if c is not None:
                self._leds[led] = self.leds[led].tolist()
                self._jlast[led] = s.t
        d = self._leds[led]
        if self._led_k is not None:  # a non-point LED: the point this view sees of it
            d = apparent_one(self.views, view, self._q, x, d, self._led_k[led])
        uv, depth, Hl = project_one(self.views, view, self._q, x, d)
        # H on internal columns 0..5 ([p, dtheta]): [J_t | J_theta], J_t = -J_p
        u, v = self._ideal(s)
        du = u - uv[0]
        dv = v - uv[1]
        H = np.array(Hl).reshape(2, 6)
        PHt = self.P[:, 0:6] @ H.T  # (n, 2)
        if c is not None:  # joint: H gains d h / d LED = -J_t on the LED's columns
            Jd = -H[:, 0:3]
            PHt += self.P[:, c : c + 3] @ Jd.T
            S = H @ PHt[0:6] + Jd @ PHt[c : c + 3]
        elif act is not None:  # not joint (too many): the LED-pose correlation is dropped
            Jd = -H[:, 0:3]
            Pd = act[0]
            S = H @ PHt[0:6] + Jd @ Pd @ Jd.T
        else:
            S = H @ PHt[0:6]
        (s00, s01), (_s10, s11) = S.tolist()
        r2 = s.sigma * s.sigma
        s00 += r2
        s11 += r2
        # S = L L^T (2 x 2 Cholesky); e = L^-1 dz is the whitened innovation, d2 = |e|^2
        if not (depth > 0 and s00 > 0 and math.isfinite(du) and math.isfinite(dv)):
            return self._reject(Reason.INVALID)
        l00 = math.sqrt(s00)
        l10 = s01 / l00
        m = s11 - l10 * l10
        if not m > 0:
            return self._reject(Reason.INVALID)
        l11 = math.sqrt(m)
        e0 = du / l00
        e1 = (dv - l10 * e0) / l11
        d2 = e0 * e0 + e1 * e1
        self.last_innovation = (du, dv)
        self.last_d2 = d2
        self.last_whitened = (e0, e1)
        gated = d2 > self.options.gate_chi2
        if act is None:
            flagged = self.health.flagged[led]
            verdict = self.health.observe(led, gated, e0, e1, Hl, l00, l10, l11, s.t)
            if verdict is not None:
                self._led_verdict(led, verdict, s.t)
            if flagged or (verdict == "flagged" and not self.options.autocalibrate):
                return Reason.LED_FLAGGED
        self.noise.update(d2, s.t)
        if gated:
            return self._reject(Reason.GATED)
        self.rejects = 0
        # W = P H^T L^-T: gain G = W L^-1, x += W e, P -= W W^T (= G S G^T, symmetric)
        i00 = 1.0 / l00
        i11 = 1.0 / l11
        Lit = np.array([[i00, -l10 * i00 * i11], [0.0, i11]])  # L^-T
        W = PHt @ Lit
        dxa = W @ (e0, e1)
        P = self.P
        P -= W @ W.T
        if self._joint:  # every sighting corrects the joint LEDs through their correlation
            self.leds[self._jids] += dxa[12:].reshape(-1, 3)
            dxa = dxa[0:12]
        dx = dxa.tolist()
        if c is not None:
            self._leds[led] = self.leds[led].tolist()
            act[3] += 1
            self.led_touched[led] = True
        elif act is not None:
            PdH = Pd @ Jd.T  # (3, 2)
            Si = np.linalg.inv(np.array([[s00, s01], [s01, s11]]))
            Gd = PdH @ Si
            d_new = self.leds[led] + Gd @ np.array([du, dv])
            self.leds[led] = d_new
            self._leds[led] = d_new.tolist()
            act[0] = Pd - Gd @ PdH.T
            act[3] += 1
            self.led_touched[led] = True
        for k in range(12):
            x[k] += dx[k]
        # quaternion reset (eq. 2.22-2.24)
        self._q = quat_exp_mul(self._q, x[3], x[4], x[5])
        x[3] = x[4] = x[5] = 0.0
        self.n_accepted += 1
        if act is not None and c is None:
            self._maybe_commit(led, s.t)
        if self._joint and self.n_processed % 64 == 0:  # joint LEDs out of sight leave
            cutoff = s.t - self.options.joint_lag_s
            for j in [j for j in self._joint if self._jlast[j] < cutoff]:
                self._leave(j)
                self._maybe_commit(j, s.t)
        return Reason.ACCEPTED

    def _reject(self, reason: Reason) -> Reason:
        self.n_gated += 1
        self.rejects += 1
        return reason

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
        if self.options.autocalibrate:
            o = self.options
            self.active[led] = [np.eye(3) * o.released_sigma_m**2, self.leds[led].copy(), t, 0]
            text += f"; re-estimating it (prior released to {o.released_sigma_m * 1e3:g} mm)"
        self._event(t, "led_flagged", text, led, ev)

    def _join(self, led: int) -> int:
        """Hold ``led`` (under re-estimation) jointly with the pose: P grows by its P_d, no
        correlation yet; returns its first column."""
        n = len(self.P)
        P = np.zeros((n + 3, n + 3))
        P[:n, :n] = self.P
        P[n:, n:] = self.active[led][0]
        self.P = P
        self._joint.append(led)
        self._jlast[led] = self.t
        self._reindex()
        return n

    def _leave(self, led: int) -> None:
        """``led`` leaves the joint state: its marginal covariance is kept (act[0]), its
        correlation with the pose dropped (marginalized out of P)."""
        c = self._jcol[led]
        self.active[led][0] = self.P[c : c + 3, c : c + 3].copy()
        keep = np.r_[0:c, c + 3 : len(self.P)]
        self.P = np.ascontiguousarray(self.P[np.ix_(keep, keep)])
        self._joint.remove(led)
        del self._jlast[led]
        self._leds[led] = self.leds[led].tolist()
        self._reindex()

    def _reindex(self) -> None:
        self._jcol = {j: 12 + 3 * i for i, j in enumerate(self._joint)}
        self._jids = np.array(self._joint, dtype=np.int64)

    def _led_cov(self, led: int) -> np.ndarray:
        """P_d (3, 3) of an LED under re-estimation."""
        c = self._jcol.get(led)
        if c is None:
            return self.active[led][0]
        return self.P[c : c + 3, c : c + 3].copy()

    def _maybe_commit(self, led: int, t: float) -> None:
        """A re-estimated LED whose sigma is at most heal_sigma_m goes back to the map."""
        act = self.active[led]
        sig = np.sqrt(np.maximum(np.diag(self._led_cov(led)), 0.0))
        if act[3] < 10 or sig.max() > self.options.heal_sigma_m:
            return
        if led in self._jcol:
            self._leave(led)
        before = act[1]
        after = self.leds[led].copy()
        self.changes.append(MapChange(t, led, before, after, after - before, sig, act[3]))
        self.led_sigma[led] = sig
        del self.active[led]
        self.health.flagged[led] = False
        self.health.reset(led, sig)
        self._event(
            t,
            "led_reestimated",
            f"LED {led} re-estimated from {act[3]} sightings: moved "
            f"{np.linalg.norm(after - before) * 1e3:.2f} mm, sigma "
            f"({sig[0] * 1e3:.3f}, {sig[1] * 1e3:.3f}, {sig[2] * 1e3:.3f}) mm",
            led,
            {"before": before.tolist(), "after": after.tolist(), "sigma": sig.tolist()},
        )

    # -- public ---------------------------------------------------------------------------
    def process(self, s: Sighting) -> PoseEstimate | None:
        """Consume one sighting (in time order)."""
        self.n_processed += 1
        o = self.options
        self.last_d2 = NAN
        self.last_whitened = (NAN, NAN)
        if self.ok and self.t > -math.inf and s.t - self.t > o.max_gap_s:
            gap = f"gap in the stream of {s.t - self.t:.3f} s (over {o.max_gap_s:g} s)"
            self._lost(s.t, gap, since=self.t)
            self.last_reason = Reason.GAP
            self._initialize(s)
            return None
        if not self.ok:
            self.last_reason = Reason.WAITING
            self._initialize(s)
            return None
        reason = self._step(s)
        self.last_reason = reason
        if self.rejects >= o.max_rejects:
            self.last_reason = Reason.LOST
            self._lost(s.t, f"{o.max_rejects} consecutive sightings rejected")
            return None
        if not math.isfinite(sum(self._x)):
            self.last_reason = Reason.LOST
            self._lost(s.t, "non-finite state")
            return None
        if self.status != "tracking" and reason != Reason.LED_FLAGGED and reason != Reason.INVALID:
            verdict = self.check.add(self.last_d2, reason == Reason.GATED)
            if verdict == "confirmed":
                self.status = "tracking"
                self._event(s.t, "confirmed", "start-up confirmed: " + self.check.summary())
            elif verdict == "refused":
                self.last_reason = Reason.LOST
                self._lost(s.t, "start-up not confirmed: " + self.check.summary())
                return None
        self.since_output += 1
        if self.since_output < o.output_every:
            return None
        self.since_output = 0
        return self.estimate()

    def estimate(self) -> PoseEstimate:
        """Current state as a PoseEstimate (at the latest sighting's time)."""
        x = self._x
        sd = np.sqrt(np.maximum(self.P.diagonal()[0:6], 0.0))
        return PoseEstimate(
            self.t,
            self.R,
            np.array(x[0:3]),
            np.array(x[6:9]),
            np.array(x[9:12]),
            sd[0:3],
            sd[3:6],
            self.status,
        )

    @property
    def tracking(self) -> bool:
        return self.ok

    def finish(self) -> None:
        """End of stream: the joint LEDs leave the state (committed if they meet the rule), the
        LEDs still under re-estimation are logged as "unfinished"."""
        for j in list(self._joint):
            self._leave(j)
            self._maybe_commit(j, self.t)
        for j, (_Pd, before, _t0, n) in sorted(self.active.items()):
            after = self.leds[j].copy()
            sig = np.sqrt(np.maximum(np.diag(self._led_cov(j)), 0.0))
            self.changes.append(
                MapChange(self.t, j, before, after, after - before, sig, n, "unfinished")
            )

    def refined_map(self) -> LedMap:
        """The LED map with the re-estimated LEDs (those still under way at their current
        estimate and sigma); the input map if nothing was re-estimated."""
        sig = self.led_sigma.copy()
        for j in self.active:
            sig[j] = np.sqrt(np.maximum(np.diag(self._led_cov(j)), 1e-30))
        return LedMap(self.leds.copy(), sig, None if self._led_k is None else np.array(self._led_k))

    def summary(self) -> ScaatSummary:
        usable = self.n_accepted > 0 and self.ok
        msg = "" if usable else ("never initialized" if self.n_init == 0 else "track lost at end")
        flags = self.health.counts()
        return ScaatSummary(
            self.n_processed,
            self.n_accepted,
            self.n_gated,
            self.n_init,
            self.n_wait,
            int(self.led_touched.sum()),
            usable,
            msg,
            self.n_lost,
            int(flags["flagged"].sum()),
            int((flags["times_flagged"] > 0).sum()),
            len(self.changes),
            self.noise.lam_peak,
        )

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

LED auto-calibration (eq. 2.25-2.28, optional): the sighted LED's position d and its 3x3
covariance P_d join the state for the step (A_d = I, Q_d ~ 0), H gains the block d h / d d, and
d, P_d are written back afterwards. Each LED starts with P_d = diag(map sigma^2).

Implementation (for speed: ~40,000 sightings/s on one core, docs/tracking.md): the state is held
internally in the order [p, dtheta, v, omega], so that H is non-zero on the first 6 columns only
and A(dt) = [[I6, dt I6], [0, I6]] (A and Q are cached: at a fixed sighting rate dt repeats);
the orientation is a unit quaternion of Python floats, the 12-vector a Python list; the
projection and its 2 x 6 Jacobian are scalar Python (``kernels.project_one``, tested equal to
``head.project``). The update uses the 2 x 2 Cholesky factor L of S: W = P H^T L^-T,
x += W (L^-1 dz), P -= W W^T (exactly symmetric); P is re-symmetrized every 16 predictions
(A P A^T is symmetric only up to rounding). ``x``, ``R`` and ``covariance()`` give the state in
the thesis's order.

Initialization (§2.4.3): the thesis searches by brute force; here a burst of sightings is
resected (``initialization``), the filter starts at the burst's first sighting with zero
velocities and the resection covariance (blur included), then replays the burst. Lost track:
``max_rejects`` consecutive gated sightings, a non-finite state or a gap in the stream longer
than ``max_gap_s`` restart the initialization.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hiball_graph.geometry import quat_from_rotation
from hiball_graph.head import HeadModel
from hiball_graph.kernels import ViewConstants, project_one, quat_exp_mul, rot_from_quat
from hiball_graph.tracking.common import CHI2_2DOF_999, LedMap, PoseEstimate, Sighting
from hiball_graph.tracking.initialization import BurstInitializer, BurstPose

__all__ = ["ScaatOptions", "ScaatSummary", "ScaatTracker", "scaat_A", "scaat_Q"]

# internal state order [p, dtheta, v, omega] -> thesis order [p, v, dtheta, omega]: x_thesis =
# x_internal[_PERM]. Internally H is non-zero on the first 6 columns only (p, dtheta) and
# A(dt) = [[I6, dt I6], [0, I6]].
_PERM = np.array([0, 1, 2, 6, 7, 8, 3, 4, 5, 9, 10, 11])
_SYMMETRIZE_EVERY = 16  # steps between explicit symmetrizations of P (rounding only)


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
    autocalibrate: bool = False
    led_sigma_m: float = 5e-4  # P_d start when the map has no sigma
    initial_velocity_sigma: tuple[float, float] = (1.0, math.pi)  # m/s, rad/s
    max_speed_mps: float = 1.0
    max_rate_rad_s: float = math.pi

    def __post_init__(self) -> None:
        if not (self.q_v > 0 and self.q_omega > 0 and self.gate_chi2 > 0):
            raise ValueError("q_v, q_omega and gate_chi2 must be > 0")
        if self.burst < 6 or self.output_every < 1 or self.max_rejects < 1:
            raise ValueError("burst >= 6, output_every >= 1 and max_rejects >= 1 required")


@dataclass(frozen=True)
class ScaatSummary:
    """Counts of a run: processed, accepted, gated sightings; initializations (first included);
    sightings spent waiting for initialization; LEDs updated by auto-calibration."""

    processed: int
    accepted: int
    gated: int
    initializations: int
    waiting: int
    leds_calibrated: int
    usable: bool
    message: str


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


class ScaatTracker:
    """SCAAT filter; feed sightings with ``process`` (returns a PoseEstimate every
    ``output_every`` processed sightings, None otherwise).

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
        self.options = options or ScaatOptions()
        self.views = ViewConstants(model)
        self.leds = leds.positions.copy()
        self._leds = self.leds.tolist()  # per-LED [x, y, z]: scalar access without numpy
        o = self.options
        base = leds.sigma if leds.sigma is not None else np.full(self.leds.shape, o.led_sigma_m)
        self.led_cov = np.zeros((len(self.leds), 3, 3)) if o.autocalibrate else None
        if self.led_cov is not None:
            self.led_cov[:, [0, 1, 2], [0, 1, 2]] = base**2
        self.led_touched = np.zeros(len(self.leds), dtype=bool)
        self.init = BurstInitializer(
            model, leds, o.burst, max_speed_mps=o.max_speed_mps, max_rate_rad_s=o.max_rate_rad_s
        )
        self._x = [0.0] * 12  # internal order [p, dtheta (always 0 between steps), v, omega]
        self._q = (1.0, 0.0, 0.0, 0.0)  # world_from_head, (w, x, y, z)
        self.P = np.eye(12)  # internal order
        self._dt = math.nan  # dt of the cached A, A^T, Q
        self._A = self._AT = self._Q = None
        self._since_sym = 0
        self.t = -math.inf
        self.ok = False
        self.rejects = 0
        self.n_processed = self.n_accepted = self.n_gated = self.n_init = self.n_wait = 0
        self.since_output = 0
        self.last_innovation = (math.nan, math.nan)
        self.last_d2 = math.nan
        self.status = "init"
        if initial_pose is not None:
            self._start(initial_pose[0], initial_pose[1], np.diag([1e-6] * 3 + [1e-6] * 3), None)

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
        return self.P[np.ix_(_PERM, _PERM)]

    # -- state handling --------------------------------------------------------------------
    def _start(self, R, p, cov6, t0) -> None:
        """Start at pose (R, p) with Pose3-tangent covariance cov6 ([omega, v_body])."""
        o = self.options
        Rm = np.array(R, dtype=float)
        self._q = tuple(quat_from_rotation(Rm).tolist())
        self._x = [float(p[0]), float(p[1]), float(p[2])] + [0.0] * 9
        P = np.zeros((12, 12))
        P[0:3, 0:3] = Rm @ cov6[3:, 3:] @ Rm.T  # body translation tangent -> W position
        P[3:6, 3:6] = cov6[:3, :3]
        P[0:3, 3:6] = Rm @ cov6[3:, :3]
        P[3:6, 0:3] = P[0:3, 3:6].T
        P[6:9, 6:9] = np.eye(3) * o.initial_velocity_sigma[0] ** 2
        P[9:12, 9:12] = np.eye(3) * o.initial_velocity_sigma[1] ** 2
        self.P = P
        self.t = -math.inf if t0 is None else t0
        self.ok = True
        self.rejects = 0
        self.n_init += 1
        self.status = "init"

    def _lost(self) -> None:
        self.ok = False
        self.init.reset()

    def _initialize(self, s: Sighting) -> None:
        self.n_wait += 1
        bp: BurstPose | None = self.init.add(s)
        if bp is None:
            return
        self._start(bp.R, bp.p, bp.covariance, bp.sightings[0].t)
        for old in bp.sightings:
            self._step(old, gate=False)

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
        P = self._A @ self.P @ self._AT
        P += self._Q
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

    def _step(self, s: Sighting, gate: bool = True) -> bool:
        if self.t > -math.inf:
            dt = s.t - self.t
            if dt > 0:
                self._predict(dt)
        if s.t > self.t:
            self.t = s.t
        led = s.led_id
        view = s.view
        x = self._x
        uv, depth, Hl = project_one(self.views, view, self._q, x, self._leds[led])
        # H on internal columns 0..5 ([p, dtheta]): [J_t | J_theta], J_t = -J_p
        u, v = s.u, s.v
        if self.model.tables:
            u, v = self.model.ideal_from_measured(np.array([view]), np.array([[u, v]]))[0]
        du = u - uv[0]
        dv = v - uv[1]
        H = np.array(Hl).reshape(2, 6)
        PHt = self.P[:, 0:6] @ H.T  # (12, 2)
        auto = self.led_cov is not None
        if auto:
            Jd = -H[:, 0:3]
            Pd = self.led_cov[led]
            S = H @ PHt[0:6] + Jd @ Pd @ Jd.T
        else:
            S = H @ PHt[0:6]
        (s00, s01), (_s10, s11) = S.tolist()
        r2 = s.sigma * s.sigma
        s00 += r2
        s11 += r2
        # S = L L^T (2 x 2 Cholesky); e = L^-1 dz is the whitened innovation, d2 = |e|^2
        if not (depth > 0 and s00 > 0 and math.isfinite(du) and math.isfinite(dv)):
            return self._reject()
        l00 = math.sqrt(s00)
        l10 = s01 / l00
        m = s11 - l10 * l10
        if not m > 0:
            return self._reject()
        l11 = math.sqrt(m)
        e0 = du / l00
        e1 = (dv - l10 * e0) / l11
        d2 = e0 * e0 + e1 * e1
        self.last_innovation = (du, dv)
        self.last_d2 = d2
        if gate and d2 > self.options.gate_chi2:
            return self._reject()
        self.rejects = 0
        # W = P H^T L^-T: gain G = W L^-1, x += W e, P -= W W^T (= G S G^T, symmetric)
        i00 = 1.0 / l00
        i11 = 1.0 / l11
        Lit = np.array([[i00, -l10 * i00 * i11], [0.0, i11]])  # L^-T
        W = PHt @ Lit
        dx = (W @ (e0, e1)).tolist()
        P = self.P
        P -= W @ W.T
        if auto:
            PdH = Pd @ Jd.T  # (3, 2)
            Si = np.linalg.inv(np.array([[s00, s01], [s01, s11]]))
            Gd = PdH @ Si
            d_new = self.leds[led] + Gd @ np.array([du, dv])
            self.leds[led] = d_new
            self._leds[led] = d_new.tolist()
            self.led_cov[led] = Pd - Gd @ PdH.T
            self.led_touched[led] = True
        for k in range(12):
            x[k] += dx[k]
        # quaternion reset (eq. 2.22-2.24)
        self._q = quat_exp_mul(self._q, x[3], x[4], x[5])
        x[3] = x[4] = x[5] = 0.0
        self.n_accepted += 1
        return True

    def _reject(self) -> bool:
        self.n_gated += 1
        self.rejects += 1
        return False

    # -- public ---------------------------------------------------------------------------
    def process(self, s: Sighting) -> PoseEstimate | None:
        """Consume one sighting (in time order)."""
        self.n_processed += 1
        o = self.options
        if self.ok and self.t > -math.inf and s.t - self.t > o.max_gap_s:
            self._lost()
        if not self.ok:
            self._initialize(s)
            if not self.ok:
                return None
        else:
            self._step(s)
            if self.rejects >= o.max_rejects or not math.isfinite(sum(self._x)):
                self._lost()
                return None
        self.since_output += 1
        if self.since_output < o.output_every:
            return None
        self.since_output = 0
        est = self.estimate()
        self.status = "tracking"
        return est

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

    def refined_map(self) -> LedMap:
        """The LED map after auto-calibration (the input map if it is off)."""
        sig = None
        if self.led_cov is not None:
            sig = np.sqrt(np.maximum(np.diagonal(self.led_cov, axis1=1, axis2=2), 1e-30))
        return LedMap(self.leds.copy(), sig)

    def summary(self) -> ScaatSummary:
        usable = self.n_accepted > 0 and self.ok
        msg = "" if usable else ("never initialized" if self.n_init == 0 else "track lost at end")
        return ScaatSummary(
            self.n_processed,
            self.n_accepted,
            self.n_gated,
            self.n_init,
            self.n_wait,
            int(self.led_touched.sum()),
            usable,
            msg,
        )

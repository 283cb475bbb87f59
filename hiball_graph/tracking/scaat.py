"""SCAAT: the extended Kalman filter fed one sighting at a time (thesis §2.4, SPEC §5) — baseline.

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

from hiball_graph.geometry import so3_exp
from hiball_graph.head import HeadModel
from hiball_graph.tracking.common import (
    CHI2_2DOF_999,
    LedMap,
    PoseEstimate,
    Sighting,
    SingleProjector,
)
from hiball_graph.tracking.initialization import BurstInitializer, BurstPose

__all__ = ["ScaatOptions", "ScaatSummary", "ScaatTracker", "scaat_A", "scaat_Q"]

_IDX = np.array([0, 1, 2, 6, 7, 8])  # state columns that H touches: p and dtheta


@dataclass(frozen=True)
class ScaatOptions:
    """Settings of the SCAAT filter (module docstring)."""

    q_v: float = 20.0  # (m/s)^2/s, white acceleration spectral density per axis
    q_omega: float = 200.0  # (rad/s)^2/s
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
    ``output_every`` processed sightings, None otherwise)."""

    def __init__(
        self,
        model: HeadModel,
        leds: LedMap,
        options: ScaatOptions | None = None,
        initial_pose: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.model = model
        self.options = options or ScaatOptions()
        self.proj = SingleProjector(model)
        self.leds = leds.positions.copy()
        o = self.options
        base = leds.sigma if leds.sigma is not None else np.full(self.leds.shape, o.led_sigma_m)
        self.led_cov = np.zeros((len(self.leds), 3, 3)) if o.autocalibrate else None
        if self.led_cov is not None:
            self.led_cov[:, [0, 1, 2], [0, 1, 2]] = base**2
        self.led_touched = np.zeros(len(self.leds), dtype=bool)
        self.init = BurstInitializer(
            model, leds, o.burst, max_speed_mps=o.max_speed_mps, max_rate_rad_s=o.max_rate_rad_s
        )
        self.x = np.zeros(12)
        self.P = np.eye(12)
        self.R = np.eye(3)
        self.t = -math.inf
        self.ok = False
        self.rejects = 0
        self.n_processed = self.n_accepted = self.n_gated = self.n_init = self.n_wait = 0
        self.since_output = 0
        self.last_innovation = np.full(2, np.nan)
        self.last_d2 = math.nan
        self.status = "init"
        if initial_pose is not None:
            self._start(initial_pose[0], initial_pose[1], np.diag([1e-6] * 3 + [1e-6] * 3), None)

    # -- state handling --------------------------------------------------------------------
    def _start(self, R, p, cov6, t0) -> None:
        """Start at pose (R, p) with Pose3-tangent covariance cov6 ([omega, v_body])."""
        o = self.options
        self.R = np.array(R, dtype=float)
        self.x = np.zeros(12)
        self.x[0:3] = p
        P = np.zeros((12, 12))
        Rm = self.R
        P[0:3, 0:3] = Rm @ cov6[3:, 3:] @ Rm.T  # body translation tangent -> W position
        P[6:9, 6:9] = cov6[:3, :3]
        P[0:3, 6:9] = Rm @ cov6[3:, :3]
        P[6:9, 0:3] = P[0:3, 6:9].T
        P[3:6, 3:6] = np.eye(3) * o.initial_velocity_sigma[0] ** 2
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
        o = self.options
        x = self.x
        x[0:3] += dt * x[3:6]
        P = self.P
        # A P A^T with A = I + dt E (E: v -> p, omega -> dtheta), written blockwise.
        AP = P.copy()
        AP[0:3] += dt * P[3:6]
        AP[6:9] += dt * P[9:12]
        APA = AP.copy()
        APA[:, 0:3] += dt * AP[:, 3:6]
        APA[:, 6:9] += dt * AP[:, 9:12]
        q3, q2, q1 = dt**3 / 3, dt**2 / 2, dt
        for a, q in ((0, o.q_v), (6, o.q_omega)):
            for k in range(3):
                i, j = a + k, a + 3 + k
                APA[i, i] += q3 * q
                APA[i, j] += q2 * q
                APA[j, i] += q2 * q
                APA[j, j] += q1 * q
        self.P = APA
        self.R = self.R @ so3_exp(dt * x[9:12])  # fold the predicted increment into R

    def _step(self, s: Sighting, gate: bool = True) -> bool:
        if self.t > -math.inf:
            dt = s.t - self.t
            if dt > 0:
                self._predict(dt)
        self.t = max(self.t, s.t)
        led = s.led_id
        d = self.leds[led]
        uv, depth, J_th, J_t, J_d = self.proj.project(s.view, self.R, self.x[0:3], d)
        z = np.array([s.u, s.v])
        if self.model.tables:
            z = self.model.ideal_from_measured(np.array([s.view]), z[None, :])[0]
        dz = z - uv
        Hs = np.hstack([J_t, J_th])  # (2, 6) on state columns _IDX
        P = self.P
        r2 = s.sigma * s.sigma
        auto = self.led_cov is not None
        if auto:
            Pd = self.led_cov[led]
            PHt = P[:, _IDX] @ Hs.T  # (12, 2)
            S = Hs @ PHt[_IDX] + J_d @ Pd @ J_d.T
        else:
            PHt = P[:, _IDX] @ Hs.T
            S = Hs @ PHt[_IDX]
        S[0, 0] += r2
        S[1, 1] += r2
        det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
        if not (depth > 0 and det > 0 and np.all(np.isfinite(dz))):
            self.n_gated += 1
            self.rejects += 1
            return False
        Si = np.array([[S[1, 1], -S[0, 1]], [-S[1, 0], S[0, 0]]]) / det
        d2 = float(dz @ Si @ dz)
        self.last_innovation = dz
        self.last_d2 = d2
        if gate and d2 > self.options.gate_chi2:
            self.n_gated += 1
            self.rejects += 1
            return False
        self.rejects = 0
        G = PHt @ Si  # (12, 2)
        dx = G @ dz
        self.x += dx
        Pn = P - G @ PHt.T
        self.P = 0.5 * (Pn + Pn.T)
        if auto:
            PdH = Pd @ J_d.T  # (3, 2)
            Gd = PdH @ Si
            self.leds[led] = d + Gd @ dz
            self.led_cov[led] = Pd - Gd @ PdH.T
            self.led_touched[led] = True
        # quaternion reset (eq. 2.22-2.24)
        self.R = self.R @ so3_exp(self.x[6:9])
        self.x[6:9] = 0.0
        self.n_accepted += 1
        return True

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
            if self.rejects >= o.max_rejects or not np.all(np.isfinite(self.x)):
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
        d = np.diag(self.P)
        return PoseEstimate(
            self.t,
            self.R.copy(),
            self.x[0:3].copy(),
            self.x[3:6].copy(),
            self.x[9:12].copy(),
            np.sqrt(np.maximum(d[0:3], 0.0)),
            np.sqrt(np.maximum(d[6:9], 0.0)),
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

"""Online tracking on a factor graph solved by iSAM2 with a fixed lag (SPEC §5) — the product.

Graph (keys from ``hiball_graph.keys``):
- states at a decimated rate: one (X(i), V(i)) per ``sightings_per_state`` accepted sightings
  (default 4, i.e. 500 states/s at 2,000 sightings/s), at the time of the last of them. X(i) is
  ``Pose3`` world_from_head, V(i) the body twist [omega, v] (``factors.tracking``);
- between consecutive states a constant-velocity factor (white acceleration, spectral densities
  ``q_omega``, ``q_v``; same model as SCAAT's Q(dt));
- the sightings of a state in one stacked projection factor on (X(i), V(i)), each at its own
  time offset tau = t_sighting - t_i <= 0 (so decimation costs no accuracy: each sighting is
  modelled at its instant), on the FIXED calibrated map (LED positions are constants);
- the first state of a (re)start gets priors from a burst resection (``initialization``).

Why decimated states: measured on this machine (2 cores, Python CustomFactor at ~10 µs per call),
one state per sighting costs 1-4 ms per update in ``IncrementalFixedLagSmoother`` (below the
sensor rate); one state per 4 sightings costs ~0.5 ms per update, i.e. well above 2,000
sightings/s, and buffered sightings return in microseconds.

Fixed lag: ``gtsam.IncrementalFixedLagSmoother`` (``lag_s``, default 0.05 s) marginalizes states
older than the lag, so time per update and memory stay flat. Relinearization: new factors are
linearized at the constant-velocity prediction, already within a few micrometres of the optimum;
``relinearize_threshold`` / ``relinearize_skip`` are the iSAM2 settings.

Gating and lost track: each sighting's innovation against the prediction from the latest state,
with S = J Sigma_pred J^T + sigma^2 I (Sigma_pred from the latest state's marginal covariance,
refreshed every ``covariance_every`` states (default every state: a stale one gates
good sightings), grown by tau^2 Sigma_V + tau^3/3 diag(q)), is
chi-square gated (``gate_chi2``, 13.8 = 99.9 % for 2 dof); a rejected sighting is not added.
``max_rejects`` consecutive rejections, a gap longer than ``max_gap_s``, or a GTSAM failure
(an indeterminate system raises ``RuntimeError``; the smoother is then rebuilt) start a
re-initialization from a fresh burst.

Output: one ``PoseEstimate`` per state (the filtered estimate at the state's time; the smoother
later revises states inside the lag, which ``smoothed`` reports are not needed for online use).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from factors.tracking import constant_velocity_factor, projection_factor
from hiball_graph import keys
from hiball_graph.head import HeadModel
from hiball_graph.tracking.common import (
    CHI2_2DOF_999,
    LedMap,
    PoseEstimate,
    Sighting,
    SingleProjector,
)
from hiball_graph.tracking.initialization import BurstInitializer, BurstPose

__all__ = ["Isam2Options", "Isam2Summary", "Isam2Tracker"]


@dataclass(frozen=True)
class Isam2Options:
    """Settings of the iSAM2 tracker (module docstring)."""

    sightings_per_state: int = 4
    lag_s: float = 0.05
    q_v: float = 1.0  # (m/s)^2/s
    q_omega: float = 5.0  # (rad/s)^2/s
    gate_chi2: float = CHI2_2DOF_999
    max_rejects: int = 40
    max_gap_s: float = 0.1
    burst: int = 30
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 10
    covariance_every: int = 1
    robust_k: float | None = None  # Huber on the projection factors (in sigmas), off by default
    initial_velocity_sigma: tuple[float, float] = (1.0, math.pi)  # m/s, rad/s
    max_speed_mps: float = 1.0
    max_rate_rad_s: float = math.pi

    def __post_init__(self) -> None:
        if self.sightings_per_state < 1 or self.covariance_every < 1:
            raise ValueError("sightings_per_state and covariance_every must be >= 1")
        if not (self.lag_s > 0 and self.q_v > 0 and self.q_omega > 0 and self.gate_chi2 > 0):
            raise ValueError("lag_s, q_v, q_omega and gate_chi2 must be > 0")
        if self.burst < 6 or self.max_rejects < 1:
            raise ValueError("burst >= 6 and max_rejects >= 1 required")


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


class Isam2Tracker:
    """Fixed-lag iSAM2 tracker; feed sightings with ``process`` (returns a PoseEstimate when a
    new state is solved, None otherwise)."""

    def __init__(
        self,
        model: HeadModel,
        leds: LedMap,
        options: Isam2Options | None = None,
        initial_pose: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.model = model
        self.options = o = options or Isam2Options()
        self.leds = leds.positions
        self.proj = SingleProjector(model)
        self.q = np.array([o.q_omega] * 3 + [o.q_v] * 3)
        self.init = BurstInitializer(
            model, leds, o.burst, max_speed_mps=o.max_speed_mps, max_rate_rad_s=o.max_rate_rad_s
        )
        self.ok = False
        self.smoother: gtsam.IncrementalFixedLagSmoother | None = None
        self.i = 0  # index of the latest state
        self.next_index = 0
        self.X = gtsam.Pose3()
        self.V = np.zeros(6)
        self.t_state = -math.inf
        self.cov_X = np.eye(6)
        self.cov_V = np.eye(6)
        self.pending: list[Sighting] = []
        self.rejects = 0
        self.states_since_cov = 0
        self.n_processed = self.n_accepted = self.n_gated = self.n_init = self.n_wait = 0
        self.n_states = self.n_failures = 0
        self.last_innovation = np.full(2, np.nan)
        self.last_d2 = math.nan
        self.status = "init"
        if initial_pose is not None:
            cov = np.diag([1e-6] * 3 + [1e-6] * 3)
            self._start(initial_pose[0], initial_pose[1], cov, None)

    # -- smoother lifecycle ---------------------------------------------------------------
    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        o = self.options
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(o.relinearize_threshold)
        params.relinearizeSkip = o.relinearize_skip
        return gtsam.IncrementalFixedLagSmoother(o.lag_s, params)

    def _start(self, R, p, cov6, t0) -> None:
        o = self.options
        self.smoother = self._new_smoother()
        i = self.next_index
        self.next_index += 1
        X = gtsam.Pose3(gtsam.Rot3(np.asarray(R)), np.asarray(p, dtype=float))
        cov_V = np.diag(
            [o.initial_velocity_sigma[1] ** 2] * 3 + [o.initial_velocity_sigma[0] ** 2] * 3
        )
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose3(keys.X(i), X, gtsam.noiseModel.Gaussian.Covariance(cov6)))
        g.add(
            gtsam.PriorFactorVector(
                keys.V(i), np.zeros(6), gtsam.noiseModel.Gaussian.Covariance(cov_V)
            )
        )
        vals = gtsam.Values()
        vals.insert(keys.X(i), X)
        vals.insert(keys.V(i), np.zeros(6))
        ts = 0.0 if t0 is None else float(t0)
        self.smoother.update(g, vals, {keys.X(i): ts, keys.V(i): ts})
        self.i, self.X, self.V = i, X, np.zeros(6)
        self.t_state = -math.inf if t0 is None else float(t0)
        self.cov_X, self.cov_V = np.array(cov6, dtype=float), cov_V
        self.pending = []
        self.rejects = 0
        self.ok = True
        self.n_init += 1
        self.status = "init"

    def _lost(self) -> None:
        self.ok = False
        self.smoother = None
        self.pending = []
        self.init.reset()

    # -- gating ---------------------------------------------------------------------------
    def _gate(self, s: Sighting) -> bool:
        """True if the sighting's innovation passes the chi-square gate."""
        tau = s.t - self.t_state if self.t_state > -math.inf else 0.0
        Xp = self.X.compose(gtsam.Pose3.Expmap(tau * self.V)) if tau else self.X
        R = Xp.rotation().matrix()
        uv, depth, J_th, J_t, _ = self.proj.project(
            s.view, R, Xp.translation(), self.leds[s.led_id]
        )
        z = np.array([s.u, s.v])
        if self.model.tables:
            z = self.model.ideal_from_measured(np.array([s.view]), z[None, :])[0]
        dz = z - uv
        if not (depth > 0 and np.all(np.isfinite(dz))):
            return False
        J = np.hstack([J_th, J_t @ R])  # Pose3 tangent [omega, v_body]
        cov = self.cov_X + tau * tau * self.cov_V + abs(tau) ** 3 / 3 * np.diag(self.q)
        S = J @ cov @ J.T
        S[0, 0] += s.sigma**2
        S[1, 1] += s.sigma**2
        d2 = float(dz @ np.linalg.solve(S, dz))
        self.last_innovation = dz
        self.last_d2 = d2
        return d2 <= self.options.gate_chi2

    # -- adding a state -------------------------------------------------------------------
    def _add_state(self) -> PoseEstimate | None:
        o = self.options
        batch = self.pending
        self.pending = []
        t_new = batch[-1].t
        if self.t_state == -math.inf:
            self.t_state = batch[0].t
        dt = max(t_new - self.t_state, 1e-6)
        i, j = self.i, self.next_index
        self.next_index += 1
        Xp = self.X.compose(gtsam.Pose3.Expmap(dt * self.V))
        views = np.array([s.view for s in batch])
        leds = self.leds[[s.led_id for s in batch]]
        uv = np.array([[s.u, s.v] for s in batch])
        if self.model.tables:
            uv = self.model.ideal_from_measured(views, uv)
        sig = np.array([s.sigma for s in batch])
        tau = np.array([s.t - t_new for s in batch])
        g = gtsam.NonlinearFactorGraph()
        g.add(constant_velocity_factor(keys.X(i), keys.V(i), keys.X(j), keys.V(j), dt, self.q))
        g.add(
            projection_factor(
                self.model, views, leds, uv, sig, keys.X(j), keys.V(j), tau, robust_k=o.robust_k
            )
        )
        vals = gtsam.Values()
        vals.insert(keys.X(j), Xp)
        vals.insert(keys.V(j), self.V)
        try:
            self.smoother.update(g, vals, {keys.X(j): t_new, keys.V(j): t_new})
            X = self.smoother.calculateEstimatePose3(keys.X(j))
            V = self.smoother.calculateEstimateVector(keys.V(j))
            self.states_since_cov += 1
            if self.states_since_cov >= o.covariance_every or self.status == "init":
                self.cov_X = self.smoother.marginalCovariance(keys.X(j))
                self.cov_V = self.smoother.marginalCovariance(keys.V(j))
                self.states_since_cov = 0
        except RuntimeError as exc:
            self.last_error = str(exc)
            self.n_failures += 1
            self._lost()
            return None
        if not (np.all(np.isfinite(X.translation())) and np.all(np.isfinite(V))):
            self._lost()
            return None
        self.i, self.X, self.V, self.t_state = j, X, np.asarray(V), t_new
        self.n_states += 1
        return self.estimate()

    # -- public ---------------------------------------------------------------------------
    def process(self, s: Sighting) -> PoseEstimate | None:
        """Consume one sighting (in time order)."""
        self.n_processed += 1
        o = self.options
        if self.ok and self.t_state > -math.inf and s.t - self.t_state > o.max_gap_s:
            self._lost()
        if not self.ok:
            self.n_wait += 1
            bp: BurstPose | None = self.init.add(s)
            if bp is None:
                return None
            self._start(bp.R, bp.p, bp.covariance, bp.sightings[0].t)
            out = None
            for old in bp.sightings:  # replay the burst, ungated
                self.n_accepted += 1
                self.pending.append(old)
                if len(self.pending) >= o.sightings_per_state:
                    out = self._add_state() or out
                    if not self.ok:
                        return None
            return out
        if not self._gate(s):
            self.n_gated += 1
            self.rejects += 1
            if self.rejects >= o.max_rejects:
                self._lost()
            return None
        self.rejects = 0
        self.n_accepted += 1
        self.pending.append(s)
        if len(self.pending) < o.sightings_per_state:
            return None
        est = self._add_state()
        if est is not None:
            self.status = "tracking"
        return est

    def estimate(self) -> PoseEstimate:
        """Latest state as a PoseEstimate."""
        R = self.X.rotation().matrix()
        cov_p = R @ self.cov_X[3:, 3:] @ R.T
        return PoseEstimate(
            self.t_state,
            R,
            np.asarray(self.X.translation()),
            R @ self.V[3:],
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
        )

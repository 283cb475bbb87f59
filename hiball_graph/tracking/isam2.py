"""Online tracking on a factor graph solved by iSAM2 with a fixed lag (docs/system.md: tracking) — the product.

Graph (keys from ``hiball_graph.keys``; factors in ``factors.tracking``; docs/tracking.md):
- states at a decimated rate: one (X(i), V(i)) per ``sightings_per_state`` accepted sightings
  (default 4, i.e. 500 states/s at 2,000 sightings/s), at the time of the last of them. X(i) is
  ``Pose3`` world_from_head; V(i) = [omega (body, rad/s), v (W, m/s)] with the default
  ``motion='world'`` (SCAAT's constant-velocity model, thesis eq. 2.9), or the body twist with
  ``motion='screw'`` (the earlier model, kept as an option);
- between consecutive states a constant-velocity factor (white acceleration, spectral densities
  ``q_omega``, ``q_v``: the same Q(dt) as SCAAT's);
- the sightings of a state in one stacked projection factor, each at its own instant: with
  ``interpolate`` (default) at the pose the white-acceleration prior interpolates between the
  two states around it (GP interpolation, ``projection_factor_interp``), else extrapolated
  from the later state (``projection_factor_world``); on the FIXED calibrated map by default;
- ``refine_map``: LED variables L(j) with priors N(map, map covariance) join for the sightings
  of LEDs in the window; an LED's timestamp is refreshed at each sighting, and when the
  smoother is about to marginalize it its estimate and marginal covariance are read back into
  the map (the next time it is seen it re-enters with that as its prior: the LED-pose
  correlation is dropped then, as SCAAT's auto-calibration does) and the change is logged
  (``map_changes``: time, LED, before, after, 1-sigma, sightings);
- the first state of a (re)start gets priors from a burst resection (``initialization``).

Fixed lag: ``gtsam.IncrementalFixedLagSmoother`` (``lag_s``, default 0.05 s) marginalizes the
variables older than the lag, so time per update and memory stay flat (``window_variables``:
52 for a fixed map). ISAM2Params: ``findUnusedFactorSlots`` (reuse marginalized factors'
slots), ``factorization`` (CHOLESKY; QR for very short state intervals with small q, where
Cholesky reports an indeterminate system), relinearization off by default (``relinearize``):
new factors are linearized at the constant-velocity prediction, micrometres from the optimum;
measured, relinearization changes the errors in the 4th digit at most and triples the p99
latency (the periodic relinearization pass re-eliminates the whole window).

Gating and lost track: each sighting's innovation against the prediction from the latest state,
with S = H C(tau) H^T + sigma^2 I, C(tau) = Sigma_XX + tau (Sigma_XV + Sigma_VX) + tau^2 Sigma_VV
+ |tau|^3/3 diag(q) from the latest state's joint pose-twist marginal
(``jointMarginalCovariance``, refreshed at every state for ``settle_states`` after a (re)start,
then every ``covariance_every``), is chi-square gated (``gate_chi2``, 13.8 = 99.9 % for 2 dof).
``sequential_gate`` (off by default: it adds ~0.5 ms to the p99 latency for no measured gain):
a SCAAT step (``scaat.ScaatTracker``, the same model) restarts from every new state's estimate
and joint marginal and runs through the sightings accepted since, so each sighting is tested
against the state *and* the sightings before it, exactly as SCAAT's own gate (gating only: the
estimates come from the graph). ``regate`` (default): a gated sighting is tested once more
against the next state, which holds the sightings around it; if it passes it joins the next
update as an interpolated factor on the interval it belongs to (a filter has no past state left
to attach it to; outliers stay out, tested). ``late_update`` (off by default): those re-accepted
sightings join at once, in a second smoother update before the state's estimate is read, so the
estimate reported for t_j holds every accepted sighting up to t_j (they are all older than t_j);
by default they join with the next state's factors. ``sequential_sync='covariance'``: the
sequential gate restarts from the graph only when the joint marginal is refreshed and runs as
its own filter in between (no joint marginal at every state). ``max_rejects`` consecutive rejections, a gap longer than ``max_gap_s``, or a GTSAM
failure (an indeterminate system raises ``RuntimeError``; the smoother is then rebuilt) start a
re-initialization from a fresh burst.

Output: one ``PoseEstimate`` per state, the filtered estimate at the state's time, which uses
only sightings up to that time. ``smoothed_output`` also keeps each state's estimate just
before it leaves the lag (``smoothed``): a lagged output, not an online one.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import gtsam
import numpy as np

from hiball_graph import keys
from hiball_graph.factors.tracking import (
    constant_velocity_factor,
    constant_velocity_factor_world,
    intra_state_covariance,
    projection_error_world,
    projection_factor,
    projection_factor_interp,
    projection_factor_world,
)
from hiball_graph.head import HeadModel
from hiball_graph.tracking.common import (
    CHI2_2DOF_999,
    LedMap,
    PoseEstimate,
    Sighting,
    ViewConstants,
    project_one,
    quat_exp_mul,
)
from hiball_graph.tracking.initialization import BurstInitializer, BurstPose

__all__ = ["Isam2Options", "Isam2Summary", "Isam2Tracker", "MapChange"]

MOTION_MODELS = ("world", "screw")


@dataclass(frozen=True)
class Isam2Options:
    """Settings of the iSAM2 tracker (module docstring)."""

    sightings_per_state: int = 4
    lag_s: float = 0.05
    q_v: float = 0.03  # (m/s)^2/s (tuned on a simulated hand-held stream, docs/tracking.md)
    q_omega: float = 0.05  # (rad/s)^2/s
    gate_chi2: float = CHI2_2DOF_999
    max_rejects: int = 40
    max_gap_s: float = 0.1
    burst: int = 30
    motion: str = "world"  # 'world' (SCAAT's model, factors.tracking) or 'screw' (body twist)
    intra_state_noise: bool = False  # world model: full sighting covariance (module docstring)
    interpolate: bool = True  # world model: sightings at GP-interpolated poses (module docstring)
    relinearize: bool = False  # measured: no accuracy change, p99 x3 (docs/tracking.md)
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 10
    partial_relinearization_check: bool = False
    find_unused_factor_slots: bool = True  # reuse the marginalized factors' slots (flat memory)
    factorization: str = "CHOLESKY"  # or "QR"
    covariance_every: int = 8  # gate covariance refresh (states) once settled
    settle_states: int = 64  # after a (re)start the covariance is refreshed at every state
    refine_map: bool = False  # LED variables with priors from the map's sigma (module docstring)
    led_sigma_m: float = 5e-4  # LED prior sigma when the map has none
    regate: bool = True  # a gated sighting gets one more test against the next state
    late_update: bool = False  # re-accepted sightings join at once, not at the next update
    sequential_gate: bool = False  # gate against the state AND the sightings since (docstring)
    sequential_sync: str = "state"  # restart it at every 'state' or at each 'covariance' refresh
    smoothed_output: bool = False  # also keep each state's estimate just before it leaves the lag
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
        if self.motion not in MOTION_MODELS:
            raise ValueError(f"motion must be one of {MOTION_MODELS}, got {self.motion!r}")
        if self.sequential_sync not in ("state", "covariance"):
            raise ValueError("sequential_sync must be 'state' or 'covariance'")
        if self.factorization not in ("CHOLESKY", "QR"):
            raise ValueError("factorization must be CHOLESKY or QR")


class MapChange(NamedTuple):
    """One logged LED update of the online map refinement: at time t (s, the stream's clock)
    LED ``led_id`` moved by ``delta`` (3,) m from ``before`` to ``after`` (W), ``sigma`` (3,) m
    its 1-sigma after the update, from ``n_sightings`` sightings while it was in the window."""

    t: float
    led_id: int
    before: np.ndarray
    after: np.ndarray
    delta: np.ndarray
    sigma: np.ndarray
    n_sightings: int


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
    leds_refined: int = 0  # distinct LEDs moved by the map refinement
    map_changes: int = 0


class _Growable:
    """Column buffers that double when full (lagged output), so appending allocates rarely."""

    def __init__(self, *cols) -> None:
        self.n = 0
        self.cols = {name: np.zeros((1024, *shape)) for name, shape in cols}

    def append(self, **vals) -> None:
        if self.n == len(next(iter(self.cols.values()))):
            for name, a in self.cols.items():
                b = np.zeros((2 * len(a), *a.shape[1:]))
                b[: len(a)] = a
                self.cols[name] = b
        for name, v in vals.items():
            self.cols[name][self.n] = v
        self.n += 1

    def get(self, name: str) -> np.ndarray:
        return self.cols[name][: self.n].copy()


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
        self.leds = leds.positions.copy()
        self._leds = self.leds.tolist()
        self.views_c = ViewConstants(model)
        self.q = np.array([o.q_omega] * 3 + [o.q_v] * 3)
        self._q_gate = np.diag([o.q_v] * 3 + [o.q_omega] * 3)  # [p_W, theta] order
        self.init = BurstInitializer(
            model, leds, o.burst, max_speed_mps=o.max_speed_mps, max_rate_rad_s=o.max_rate_rad_s
        )
        sig = leds.sigma if leds.sigma is not None else np.full(self.leds.shape, o.led_sigma_m)
        self.led_sigma = sig.copy()  # current 1-sigma per axis (refined when refine_map)
        self.led_cov = None
        if o.refine_map:
            self.led_cov = np.zeros((len(self.leds), 3, 3))
            self.led_cov[:, [0, 1, 2], [0, 1, 2]] = sig**2
        self.led_window: dict[int, list] = {}  # LED -> [last time seen, sightings] (in window)
        self.map_changes: list[MapChange] = []
        self._window_states: deque = deque()  # (index, t) of the states in the window
        self._sm = _Growable(("t", ()), ("R", (3, 3)), ("p", (3,))) if o.smoothed_output else None
        self.ok = False
        self.smoother: gtsam.IncrementalFixedLagSmoother | None = None
        self.i = 0  # index of the latest state
        self.next_index = 0
        self.X = gtsam.Pose3()
        self.V = np.zeros(6)
        self.t_state = -math.inf
        self.cov_X = np.eye(6)
        self.cov_V = np.eye(6)
        self.cov_XV = np.zeros((6, 6))
        self.pending: list[Sighting] = []
        self.held: list[Sighting] = []  # gated, waiting for their second test
        self.late: list[tuple] = []  # (sightings, i, j, t_i, dt) re-accepted, for the next update
        self.n_late = 0
        self._gf = None  # sequential gate: a SCAAT step restarted from every new state
        if o.sequential_gate and o.motion == "world":
            from hiball_graph.tracking.scaat import ScaatOptions, ScaatTracker

            self._gf = ScaatTracker(
                model, leds, ScaatOptions(q_v=o.q_v, q_omega=o.q_omega, gate_chi2=o.gate_chi2)
            )
            self._gf.leds, self._gf._leds = self.leds, self._leds  # shared (map refinement)
        self._gf_ready = False
        self._gf_sync = True  # restart the sequential gate at the next _gate_state
        self.rejects = 0
        self.states_since_cov = 0
        self.states_since_start = 0
        self.n_processed = self.n_accepted = self.n_gated = self.n_init = self.n_wait = 0
        self.n_states = self.n_failures = 0
        self.max_window = 0
        self.last_innovation = (math.nan, math.nan)
        self.last_d2 = math.nan
        self.status = "init"
        self._gate_state()
        if initial_pose is not None:
            cov = np.diag([1e-6] * 3 + [1e-6] * 3)
            self._start(initial_pose[0], initial_pose[1], cov, None)

    # -- smoother lifecycle ---------------------------------------------------------------
    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        o = self.options
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(o.relinearize_threshold)
        params.relinearizeSkip = o.relinearize_skip
        params.enableRelinearization = o.relinearize
        params.enablePartialRelinearizationCheck = o.partial_relinearization_check
        params.findUnusedFactorSlots = o.find_unused_factor_slots
        params.setFactorization(o.factorization)
        return gtsam.IncrementalFixedLagSmoother(o.lag_s, params)

    def _start(self, R, p, cov6, t0) -> None:
        o = self.options
        self._commit_leds()  # a restart drops the window: keep what it learnt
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
        self.cov_XV = np.zeros((6, 6))
        self._gf_sync = True
        self._gate_state()
        self.pending = []
        self.rejects = 0
        self.states_since_start = 0
        self.ok = True
        self.n_init += 1
        self.status = "init"

    def _lost(self) -> None:
        self.held, self.late = [], []
        self._commit_leds()
        self._window_states.clear()
        self.ok = False
        self.smoother = None
        self.pending = []
        self.init.reset()

    # -- gating ---------------------------------------------------------------------------
    def _gate_state(self) -> None:
        """Per-state constants of the gate: the latest state as a quaternion, position, body
        rate, W velocity, and its covariance in the [p_W, theta] order of ``project_one``'s H."""
        R = self.X.rotation().matrix()
        rq = self.X.rotation().toQuaternion()
        self._g_q = (rq.w(), rq.x(), rq.y(), rq.z())
        self._g_p = np.asarray(self.X.translation()).tolist()
        V = np.asarray(self.V, dtype=float)
        self._g_w = V[:3].tolist()
        vw = V[3:] if self.options.motion == "world" else R @ V[3:]
        self._g_v = np.asarray(vw).tolist()
        T = np.zeros((6, 6))  # [theta, t_body] -> [p_W, theta]
        T[0:3, 3:6] = R
        T[3:6, 0:3] = np.eye(3)
        C0 = T @ self.cov_X @ T.T
        Tv = np.zeros((6, 6))  # [omega, v] -> [p_W, theta] per unit tau
        Tv[0:3, 3:6] = np.eye(3) if self.options.motion == "world" else R
        Tv[3:6, 0:3] = np.eye(3)
        self._g_C0 = C0
        if self._gf is not None and (self._gf_sync or not self._gf_ready):
            # restart the sequential gate from this state (at every state, or with
            # ``sequential_sync='covariance'`` only when the joint marginal was refreshed)
            self._gf_sync = False
            gf = self._gf
            M = np.zeros((12, 12))  # [theta, t_body, omega, v] -> [p_W, theta, v, omega]
            M[0:3, 3:6] = R
            M[3:6, 0:3] = np.eye(3)
            M[6:9, 9:12] = np.eye(3)
            M[9:12, 6:9] = np.eye(3)
            J = np.block([[self.cov_X, self.cov_XV], [self.cov_XV.T, self.cov_V]])
            gf.P = M @ J @ M.T
            gf._q = self._g_q
            gf._x = [*self._g_p, 0.0, 0.0, 0.0, *self._g_v, *self._g_w]
            gf.t = self.t_state
            gf.ok = True
            self._gf_ready = self.t_state > -math.inf
        X_V = T @ self.cov_XV @ Tv.T
        self._g_C1 = X_V + X_V.T  # times tau: the pose-twist cross-covariance
        self._g_C2 = Tv @ self.cov_V @ Tv.T

    def _gate_seq(self, s: Sighting) -> bool:
        """Sequential gate: the SCAAT step from the latest state through the sightings accepted
        since, so each is tested against everything before it (module docstring)."""
        if not self._gf_ready:
            return self._gate(s)
        gf = self._gf
        ok = gf._step(s, gate=True)
        self.last_innovation, self.last_d2 = gf.last_innovation, gf.last_d2
        return ok

    def _gate(self, s: Sighting) -> bool:
        """True if the sighting's innovation passes the chi-square gate (module docstring)."""
        tau = s.t - self.t_state if self.t_state > -math.inf else 0.0
        w0, w1, w2 = self._g_w
        v0, v1, v2 = self._g_v
        p = self._g_p
        q = quat_exp_mul(self._g_q, tau * w0, tau * w1, tau * w2) if tau else self._g_q
        x = [p[0] + tau * v0, p[1] + tau * v1, p[2] + tau * v2]
        (pu, pv), depth, Hl = project_one(self.views_c, s.view, q, x, self._leds[s.led_id])
        u, v = s.u, s.v
        if self.model.tables:
            u, v = self.model.ideal_from_measured(np.array([s.view]), np.array([[u, v]]))[0]
        du, dv = u - pu, v - pv
        if not (depth > 0 and math.isfinite(du) and math.isfinite(dv)):
            return False
        H = np.array(Hl).reshape(2, 6)
        C = self._g_C0
        if tau:
            C = C + tau * self._g_C1 + (tau * tau) * self._g_C2 + (abs(tau) ** 3 / 3) * self._q_gate
        (s00, s01), (_, s11) = (H @ C @ H.T).tolist()
        r2 = s.sigma * s.sigma
        s00 += r2
        s11 += r2
        det = s00 * s11 - s01 * s01
        if not det > 0:
            return False
        d2 = (s11 * du * du - 2.0 * s01 * du * dv + s00 * dv * dv) / det
        self.last_innovation = (du, dv)
        self.last_d2 = d2
        return d2 <= self.options.gate_chi2

    # -- online map refinement -----------------------------------------------------------
    def _read_leds(self, leds: list[int]) -> dict:
        """Current estimate and marginal covariance of LED variables in the smoother."""
        out = {}
        for j in leds:
            try:
                out[j] = (
                    np.asarray(self.smoother.calculateEstimatePoint3(keys.L(j))),
                    np.asarray(self.smoother.marginalCovariance(keys.L(j))),
                )
            except RuntimeError:
                pass
        return out

    def _apply_leds(self, est: dict) -> None:
        """Write LED estimates into the map, log each change, drop them from the window."""
        for j, (after, cov) in est.items():
            n_seen = self.led_window.pop(j)[1]
            before = self.leds[j].copy()
            self.leds[j] = after
            self._leds[j] = after.tolist()
            self.led_cov[j] = cov
            sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
            self.led_sigma[j] = sig
            self.map_changes.append(
                MapChange(self.t_state, j, before, after, after - before, sig, n_seen)
            )

    def _commit_leds(self) -> None:
        """Read back, log and drop from the window every LED variable (end of stream, restart)."""
        if self.smoother is None:
            self.led_window.clear()
            return
        self._apply_leds(self._read_leds(list(self.led_window)))

    def _led_terms(self, batch, t_new, g: gtsam.NonlinearFactorGraph, vals, stamps) -> list[int]:
        """LED keys of the batch; new LED variables get the current map value and covariance
        as their prior (``g``, ``vals``); every sighted LED's timestamp is refreshed."""
        lk = []
        for s in batch:
            j = s.led_id
            k = keys.L(j)
            if j not in self.led_window:
                self.led_window[j] = [t_new, 0]
                vals.insert(k, self.leds[j])
                g.add(
                    gtsam.PriorFactorPoint3(
                        k, self.leds[j], gtsam.noiseModel.Gaussian.Covariance(self.led_cov[j])
                    )
                )
            w = self.led_window[j]
            w[0] = t_new
            w[1] += 1
            stamps[k] = t_new
            lk.append(k)
        return lk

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
        views = [s.view for s in batch]
        leds = self.leds[[s.led_id for s in batch]]
        uv = np.array([[s.u, s.v] for s in batch])
        if self.model.tables:
            uv = self.model.ideal_from_measured(np.array(views), uv)
        sig = np.array([s.sigma for s in batch])
        tau = np.array([s.t - t_new for s in batch])
        g = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        stamps = {keys.X(j): t_new, keys.V(j): t_new}
        if o.motion == "world":
            R = self.X.rotation()
            Xp = gtsam.Pose3(
                R.compose(gtsam.Rot3.Expmap(dt * self.V[:3])),
                self.X.translation() + dt * self.V[3:],
            )
            g.add(
                constant_velocity_factor_world(
                    keys.X(i), keys.V(i), keys.X(j), keys.V(j), dt, self.q
                )
            )
            lk = None
            leaving = {}
            if o.refine_map:
                # LEDs the smoother may marginalize in this update (last seen more than the lag
                # ago and not sighted again now): read them now, apply if they are gone after.
                cutoff = t_new - o.lag_s + 1e-6
                again = {s.led_id for s in batch}
                leaving = self._read_leds(
                    [
                        k
                        for k, (t_last, _) in self.led_window.items()
                        if t_last < cutoff and k not in again
                    ]
                )
                lk = self._led_terms(batch, t_new, g, vals, stamps)
            cov = None
            if o.interpolate and not o.refine_map and self.t_state < t_new:
                g.add(
                    projection_factor_interp(
                        self.views_c,
                        views,
                        leds,
                        uv,
                        sig,
                        keys.X(i),
                        keys.V(i),
                        keys.X(j),
                        keys.V(j),
                        np.maximum(tau + dt, 1e-9),
                        dt,
                        o.robust_k,
                    )
                )
            elif o.intra_state_noise:
                _, JX, _, _ = projection_error_world(
                    self.views_c, views, leds, uv, Xp, self.V, tau, jacobians=True
                )
                H = JX.reshape(len(batch), 2, 6).copy()
                H[:, :, 3:6] = H[:, :, 3:6] @ Xp.rotation().matrix().T  # body t -> W p
                cov = intra_state_covariance(sig, tau, H, self.q)
            if not (o.interpolate and not o.refine_map and self.t_state < t_new):
                g.add(
                    projection_factor_world(
                        self.views_c,
                        views,
                        leds,
                        uv,
                        sig,
                        keys.X(j),
                        keys.V(j),
                        tau,
                        lk,
                        o.robust_k,
                        cov,
                    )
                )
        else:
            Xp = self.X.compose(gtsam.Pose3.Expmap(dt * self.V))
            g.add(constant_velocity_factor(keys.X(i), keys.V(i), keys.X(j), keys.V(j), dt, self.q))
            g.add(
                projection_factor(
                    self.model,
                    np.array(views),
                    leds,
                    uv,
                    sig,
                    keys.X(j),
                    keys.V(j),
                    tau,
                    robust_k=o.robust_k,
                )
            )
        self._add_late(g)
        vals.insert(keys.X(j), Xp)
        vals.insert(keys.V(j), self.V)
        t_i = self.t_state
        try:
            self.smoother.update(g, vals, stamps)
            if leaving:
                held = self.smoother.timestamps()
                self._apply_leds({k: e for k, e in leaving.items() if keys.L(k) not in held})
            X = self.smoother.calculateEstimatePose3(keys.X(j))
            V = self.smoother.calculateEstimateVector(keys.V(j))
            self.states_since_cov += 1
            self.states_since_start += 1
            if (
                self.states_since_cov >= o.covariance_every
                or (self._gf is not None and o.sequential_sync == "state")
                or self.states_since_start <= o.settle_states
            ):
                self._gf_sync = True
                jm = self.smoother.getISAM2().jointMarginalCovariance([keys.X(j), keys.V(j)])
                C = jm.fullMatrix()
                self.cov_X, self.cov_V, self.cov_XV = C[:6, :6], C[6:, 6:], C[:6, 6:]
                self.states_since_cov = 0
        except RuntimeError as exc:
            self.last_error = str(exc)
            self.n_failures += 1
            self.led_window.clear()  # the smoother is gone: nothing to read back
            self._lost()
            return None
        if not (np.all(np.isfinite(X.translation())) and np.all(np.isfinite(V))):
            self._lost()
            return None
        if self._sm is not None:
            self._smoothed(j, t_new, dt)
        self.i, self.X, self.V, self.t_state = j, X, np.asarray(V), t_new
        self._gate_state()
        self.n_states += 1
        if self.held:
            self._regate(i, j, t_i, dt)
            if self.late and o.late_update and not self._late_now(j):
                return None
        if self.n_states % 64 == 0:  # the smoother's size, sampled: it must stay bounded
            self.max_window = max(self.max_window, self.window_variables())
        return self.estimate()

    def _add_late(self, g: gtsam.NonlinearFactorGraph) -> None:
        """Add the re-accepted sightings (``late``) to ``g`` as interpolated factors on the
        intervals they belong to, and clear the list."""
        for late, li, lj, t_i, ldt in self.late:
            uv = np.array([[x.u, x.v] for x in late])
            if self.model.tables:
                uv = self.model.ideal_from_measured(np.array([x.view for x in late]), uv)
            g.add(
                projection_factor_interp(
                    self.views_c,
                    [x.view for x in late],
                    self.leds[[x.led_id for x in late]],
                    uv,
                    np.array([x.sigma for x in late]),
                    keys.X(li),
                    keys.V(li),
                    keys.X(lj),
                    keys.V(lj),
                    np.maximum(np.array([x.t for x in late]) - t_i, 1e-9),
                    ldt,
                    self.options.robust_k,
                )
            )
        self.late = []

    def _late_now(self, j: int) -> bool:
        """``late_update``: add the sightings re-accepted by the second test at once (a second
        smoother update with no new variables) and re-read the latest state, so the estimate
        reported for t_j holds every accepted sighting up to t_j. False if GTSAM failed."""
        g = gtsam.NonlinearFactorGraph()
        self._add_late(g)
        try:
            self.smoother.update(g, gtsam.Values(), {})
            self.X = self.smoother.calculateEstimatePose3(keys.X(j))
            self.V = np.asarray(self.smoother.calculateEstimateVector(keys.V(j)))
        except RuntimeError as exc:
            self.last_error = str(exc)
            self.n_failures += 1
            self.led_window.clear()
            self._lost()
            return False
        self._gf_sync = self._gf_sync or self.options.sequential_sync == "state"
        self._gate_state()
        return True

    def _regate(self, i: int, j: int, t_i: float, dt: float) -> None:
        """Second and last test of the sightings gated since the previous state, against the
        new state (which now holds the sightings around them: a valid sighting rejected in the
        tail of the first test's distribution usually passes, an outlier does not). Those that
        pass join the next update as interpolated factors on the interval (i, j) they belong
        to; their times are all before the new state's, so no estimate uses a future sighting.
        A filter cannot do this: it has no past states left to attach the sighting to."""
        keep_inn, keep_d2 = self.last_innovation, self.last_d2
        ok = [s for s in self.held if t_i < s.t and self._gate(s)]
        self.last_innovation, self.last_d2 = keep_inn, keep_d2
        self.held = []
        if ok and self.options.motion == "world" and not self.options.refine_map:
            self.late.append((ok, i, j, t_i, dt))
            self.n_late += len(ok)

    def _smoothed(self, j: int, t_new: float, dt: float) -> None:
        """Read the states the next update will marginalize (older than the lag then): their
        estimate now uses every sighting up to ``lag_s`` after them (a lagged output)."""
        self._window_states.append((j, t_new))
        horizon = t_new + dt - self.options.lag_s
        while self._window_states and self._window_states[0][1] < horizon:
            k, t_k = self._window_states.popleft()
            try:
                Xk = self.smoother.calculateEstimatePose3(keys.X(k))
            except (RuntimeError, IndexError):  # already marginalized
                continue
            self._sm.append(t=t_k, R=Xk.rotation().matrix(), p=Xk.translation())

    def smoothed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lagged (smoothed) estimates (t (M,), R (M, 3, 3), p (M, 3)), ``smoothed_output``."""
        if self._sm is None:
            raise ValueError("smoothed_output is off")
        return self._sm.get("t"), self._sm.get("R"), self._sm.get("p")

    def window_variables(self) -> int:
        """Number of variables the smoother holds now (poses, twists, LEDs in the window)."""
        return 0 if self.smoother is None else len(self.smoother.timestamps())

    def finish(self) -> None:
        """End of stream: commit the LEDs still in the window (map refinement)."""
        if self.options.refine_map:
            self._commit_leds()

    def refined_map(self) -> LedMap:
        """The LED map after online refinement (the input map if it is off)."""
        return LedMap(self.leds.copy(), self.led_sigma.copy())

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
        if not (self._gate_seq(s) if self._gf is not None else self._gate(s)):
            self.n_gated += 1
            self.rejects += 1
            if o.regate and self.t_state > -math.inf:
                self.held.append(s)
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
            self.V[3:].copy() if self.options.motion == "world" else R @ self.V[3:],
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
            max(self.max_window, self.window_variables()),
            self.n_late,
            len({c.led_id for c in self.map_changes if np.any(c.delta != 0)}),
            len(self.map_changes),
        )

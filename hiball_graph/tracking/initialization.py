"""(Re-)initialization of a tracker from a burst of sightings (thesis §2.4.3, docs/tracking.md:
start-up).

The thesis's SCAAT starts by brute-force search; with a known map the product solves the pose
of a short burst of sightings (default 30 = 15 ms at 2,000/s), robustly, and with the motion:
1. a static resection of the burst (``resection.resect``: homography guess, Huber refinement;
   the homography alone if the refinement gives up) gives a pose near the burst's middle (with correction tables, the measured (u, v) become
   ideal at the LED distances of that pose);
2. a constant-velocity fit of the 12 unknowns — the pose at the burst's mean time t_ref and the
   twist [omega (body), v (W)] — to every sighting at its own time (the tracking factor's
   model, ``factors.tracking_projection.projection_error_world``), by Gauss-Newton with a weak
   prior on the twist (1-sigma ``max_speed_mps`` / ``max_rate_rad_s``: a regularization, not a
   limit: a head at 2.5 m/s blurs a static burst by 37 mm, the fit has no blur), Huber-weighted
   at first, then without the sightings whose whitened residual exceeds ``reject_k`` (refitted
   until the set is stable);
   a window refused slides on by a third (by all of it after three refusals in a row, so that a
   stream that fits no burst, e.g. on a wrong map, costs a few attempts per second);
3. consensus: the burst is used only if at most ``max_outlier_share`` of it was dropped, the
   kept sightings span ``min_leds`` LEDs and their chi-square per degree of freedom is at most
   ``max_chi2_dof`` (a wrong solution that explains part of the burst fails this); else it is
   refused with its reason and the window slides on.
The result is a state at t_ref with the fit's covariance (the information of the kept
sightings and the twist prior, scaled up by the chi-square per dof when above 1: a fast
acceleration that the constant-velocity model misses over 15 ms shows there). The cross
covariance of pose and twist is dropped: at the mean time of the sightings it nearly vanishes.
The burst's sightings are *not* replayed through the tracker: their information is in that
state already, and nothing goes in ungated.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import gtsam
import numpy as np

from hiball_graph.factors.tracking_projection import projection_error_world
from hiball_graph.head import HeadModel
from hiball_graph.kernels import ViewConstants
from hiball_graph.resection import ResectionError, initial_pose_homography, resect
from hiball_graph.tracking.common import Sighting

__all__ = ["BurstInitializer", "BurstPose", "lens_distances"]


@dataclass(frozen=True)
class BurstPose:
    """A solved burst: world_from_head (R, p) at ``t_ref`` (s), twist ``omega`` (body, rad/s) and
    ``v`` (W, m/s); ``cov_X`` (6, 6) in the Pose3 tangent [theta, t_body], ``cov_V`` (6, 6) in
    [omega, v]; the sightings (in order), their stream serials, which of them are inliers and
    each one's whitened residual chi-square ``d2`` at the fit; chi-square per dof of the
    inliers."""

    t_ref: float
    R: np.ndarray
    p: np.ndarray
    omega: np.ndarray
    v: np.ndarray
    cov_X: np.ndarray
    cov_V: np.ndarray
    sightings: tuple[Sighting, ...]
    serials: tuple[int, ...]
    inliers: np.ndarray
    d2: np.ndarray
    chi2_dof: float


def lens_distances(
    model: HeadModel, views: np.ndarray, R: np.ndarray, p: np.ndarray, leds_W: np.ndarray
) -> np.ndarray:
    """Distance (N,) m from each view's lens centre (at pose (R, p)) to its LED: the distance
    the correction tables are interpolated at."""
    lens_W = np.asarray(model.view_centres)[np.asarray(views)] @ np.asarray(R).T + p
    return np.linalg.norm(np.asarray(leds_W) - lens_W, axis=1)


class BurstInitializer:
    """Collects sightings and solves a burst once ``burst`` of them span at least ``min_leds``
    distinct LEDs (module docstring); keeps a sliding window so that a refused burst retries on
    newer sightings. ``leds`` (n, 3) is the tracker's own map array (refined in place)."""

    def __init__(
        self,
        model: HeadModel,
        leds: np.ndarray,
        burst: int = 30,
        min_leds: int = 8,
        max_speed_mps: float = 3.0,
        max_rate_rad_s: float = 6 * math.pi,
        max_gap_s: float = 0.1,
        reject_k: float = 4.0,
        max_outlier_share: float = 0.2,
        max_chi2_dof: float = 4.0,
    ) -> None:
        self.model = model
        self.views_c = ViewConstants(model)
        self.leds = leds
        self.burst = burst
        self.min_leds = min_leds
        self.prior_info = np.diag([1 / max_rate_rad_s**2] * 3 + [1 / max_speed_mps**2] * 3)
        self.max_gap_s = max_gap_s
        self.reject_k = reject_k
        self.max_outliers = math.floor(max_outlier_share * burst)
        self.max_chi2_dof = max_chi2_dof
        self.window: deque[tuple[Sighting, int]] = deque(maxlen=burst)
        self.refused_in_a_row = 0
        self.attempts = 0
        self.failures: list[str] = []
        self.last_refusal = ""

    def reset(self) -> None:
        self.window.clear()
        self.refused_in_a_row = 0

    def add(self, s: Sighting, serial: int = -1) -> BurstPose | None:
        """Add a sighting (``serial``: its order in the stream); a pose when the window solves,
        else None (``last_refusal`` says why when a full window was refused). A gap of more than
        ``max_gap_s`` empties the window first: a burst never spans an interruption."""
        self.last_refusal = ""
        if self.window and s.t - self.window[-1][0].t > self.max_gap_s:
            self.window.clear()
        self.window.append((s, serial))
        if len(self.window) < self.burst:
            return None
        w = [x for x, _ in self.window]
        leds = np.array([x.led_id for x in w])
        if len(np.unique(leds)) < self.min_leds:
            return None
        self.attempts += 1
        out, why = self._solve(w, [k for _, k in self.window], leds)
        if out is None:
            self.last_refusal = why
            self.failures.append(why)
            self.refused_in_a_row += 1
            self._slide(self.burst if self.refused_in_a_row >= 3 else max(1, self.burst // 3))
            return None
        self.refused_in_a_row = 0
        self.window.clear()
        return out

    def _solve(self, w: list[Sighting], serials: list[int], leds: np.ndarray):
        model = self.model
        views = np.array([x.view for x in w])
        uv_m = np.array([[x.u, x.v] for x in w])
        sig = np.array([x.sigma for x in w])
        pts = self.leds[leds]
        if model.tables:  # no pose yet: the tables at the middle of their distances
            d0 = float(np.median([tb.distance_m for tb in model.tables]))
            uv = model.ideal_from_measured(views, uv_m, d0)
        else:
            uv = uv_m
        res = resect(model, views, uv, sig, pts, huber_k=2.0)
        if res.converged and np.isfinite(res.rms):
            R0, t0 = np.asarray(res.R), np.asarray(res.t)
        else:  # the robust refinement gave up (blur, outliers): start from the homography
            try:
                R0, t0 = initial_pose_homography(model, views, uv, pts)
            except (ResectionError, np.linalg.LinAlgError) as exc:
                return None, f"static resection failed: {res.message}; homography: {exc}"
        if model.tables:  # the tables at the LED distances of that pose
            dist = lens_distances(model, views, R0, t0, pts)
            uv = model.ideal_from_measured(views, uv_m, dist)
        t = np.array([x.t for x in w])
        t_ref = float(t.mean())
        X = gtsam.Pose3(gtsam.Rot3(np.asarray(R0)), np.asarray(t0, dtype=float))
        V = np.zeros(6)
        keep = np.ones(len(w), dtype=bool)
        for rnd in range(5):  # Huber on all first, then plain on the consensus until stable
            X, V, r2, info, ok = self._fit(
                views, pts, uv, sig, t - t_ref, X, V, keep, rnd == 0, 10 if rnd == 0 else 4
            )
            if not ok:
                return None, "constant-velocity fit did not converge"
            new = r2 <= self.reject_k**2
            if rnd > 0 and np.array_equal(new, keep):
                break
            keep = new
            if keep.sum() < 8:
                return None, "no consensus: fewer than 8 sightings fit"
        n_out = int((~keep).sum())
        if n_out > self.max_outliers:
            return None, f"no consensus: {n_out} of {len(w)} sightings off the fit"
        if len(np.unique(leds[keep])) < self.min_leds:
            return None, f"consensus spans fewer than {self.min_leds} LEDs"
        dof = 2 * int(keep.sum()) - 12
        chi2_dof = float(r2[keep].sum() / max(dof, 1))
        if chi2_dof > self.max_chi2_dof:
            return None, f"inconsistent burst: chi-square per dof {chi2_dof:.2f}"
        try:
            cov = np.linalg.inv(info)
        except np.linalg.LinAlgError:
            return None, "burst does not determine the pose"
        cov = 0.5 * (cov + cov.T) * max(1.0, chi2_dof)
        R = X.rotation().matrix()
        return (
            BurstPose(
                t_ref,
                R,
                np.asarray(X.translation(), dtype=float),
                V[:3].copy(),
                V[3:].copy(),
                cov[:6, :6],
                cov[6:, 6:],
                tuple(w),
                tuple(serials),
                keep,
                r2,
                chi2_dof,
            ),
            "",
        )

    def _fit(self, views, pts, uv, sig, tau, X, V, keep, huber: bool, iterations: int):
        """Gauss-Newton on (X, V); returns (X, V, whitened residual chi-square per sighting
        (N,), information (12, 12) of the kept sightings and the prior, converged)."""
        info = None
        for _ in range(iterations):
            err, JX, JV, _ = projection_error_world(
                self.views_c, views, pts, uv, X, V, tau, jacobians=True
            )
            r = (err.reshape(-1, 2) / sig[:, None]).reshape(-1)
            r2 = r[0::2] ** 2 + r[1::2] ** 2
            w = keep.astype(float)
            if huber:
                rn = np.sqrt(r2)
                w = w * np.where(rn > 2.0, 2.0 / np.maximum(rn, 1e-12), 1.0)
            wr = np.repeat(w, 2)
            J = np.hstack([JX, JV]) / np.repeat(sig, 2)[:, None]
            Jw = J * wr[:, None]
            info = Jw.T @ J
            info[6:, 6:] += self.prior_info
            g = Jw.T @ r
            g[6:] += self.prior_info @ V
            try:
                d = -np.linalg.solve(info, g)
            except np.linalg.LinAlgError:
                return X, V, r2, info, False
            if not np.all(np.isfinite(d)):
                return X, V, r2, info, False
            X = X.retract(d[:6])
            V = V + d[6:]
            if np.max(np.abs(d[:6])) < 1e-7:  # 0.1 urad, 0.1 um
                break
        err, JX, JV, _ = projection_error_world(
            self.views_c, views, pts, uv, X, V, tau, jacobians=True
        )
        r = err.reshape(-1, 2) / sig[:, None]
        r2 = np.sum(r**2, axis=1)
        J = np.hstack([JX, JV]) / np.repeat(sig, 2)[:, None]
        Jk = J * np.repeat(keep.astype(float), 2)[:, None]
        info = Jk.T @ J
        info[6:, 6:] += self.prior_info
        return X, V, r2, info, bool(np.all(np.isfinite(r2)))

    def _slide(self, n: int) -> None:
        for _ in range(min(len(self.window), n)):
            self.window.popleft()

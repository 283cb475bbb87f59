"""Pose of the HiBall head from sightings of a known LED map (thesis §4.2.4, docs/system.md: validation).

A *sighting* is one LED seen through one view: its view index (0..25), its ideal sensor
coordinates (u, v) (already corrected by the tables, normalized LEPD units), the sigma of (u, v)
and the LED's position in the world (ceiling) frame W. The result is the head pose
``world_from_head`` (R, t), p_W = R p_H + t (docs/system.md: frames), in metres and radians.

Initial guess (no prior pose): a planar homography of the near-planar ceiling (thesis eq. 4.27-4.29,
DLT by SVD as in §3.1.1), adapted to the multi-view head:
1. The LEDs are expressed in their own best-fit plane frame P (centroid, in-plane axes, normal;
   a proper rotation), with Hartley normalisation (centroid at 0, RMS radius sqrt 2). So the
   ceiling does not need to sit at z = 0 in W, and the DLT is well conditioned.
2. Each sighting gives a ray in H (``head.backproject``: lens centre c_i, unit direction b_i).
   The first pass treats every ray as starting at the head origin (the lens centres are 18 mm
   from it at 1.3-3 m range) and the LEDs as lying on the plane: b_i ~ H d_i with
   d_i = (x_i, y_i, 1) normalized and H = mu [s r1, s r2, -R'^T t'] (r_k = R'^T e_k). Each
   sighting gives two rows (two unit vectors orthogonal to b_i, so the rows do not depend on
   the view's principal point, which is far off the sensor for secondary views); h is the
   smallest right singular vector of the stacked (2N, 9) system.
3. H is decomposed: the sign so that the LEDs are in front of the rays (positive depth, which
   puts the head on the lens side of the ceiling: t_z < 0 with the default frame), the scale and
   (r1, r2) from the nearest orthonormal pair by SVD (thesis eq. 3.15), r3 = r1 x r2 (eq. 4.29).
4. Correction passes (``n_corrections``, default 2): with the current pose, each ray is replaced
   by the direction from the head origin to the LED's in-plane foot point,
   c_i + rho_i b_i - z_i r3 (rho_i the range along the ray, z_i the LED's height off the plane),
   and the DLT is solved again with weights 1 / range (so the algebraic residual is an angle)
   and a Huber weight on the angular residual (scale from the median absolute deviation), which
   bounds the pull of a few wrong LED associations. This fixed point accounts exactly for the
   lens-centre offsets and the non-planarity; each pass shrinks their error by ~|c| / range
   (about 1 %), so with exact data the guess is exact and with noise it is a good linear
   estimate.

Refinement (``refine_pose``): Levenberg-Marquardt on the 6-DOF pose minimizing the sigma-weighted
reprojection error sum_i |(uv_i(T) - uv_i) / sigma_i|^2 (optionally Huber on each sighting's
normalized residual norm, by iteratively reweighted least squares), with the analytic Jacobians of
``head.project``. Perturbations follow GTSAM's Pose3 tangent xi = [omega, v], T' = T Exp(xi)
(``geometry.compose_perturbation``). Optional outlier rejection drops sightings whose normalized
residual norm exceeds ``reject_k`` (and any LED behind its lens), then refines again.

Covariance: (J^T W J)^-1 at the solution over the used sightings, W = diag(1 / sigma^2) from the
stated sigmas, in the Pose3 tangent [omega (rad), v (m)] of the returned pose: the Cramer-Rao
bound given the sigmas. With Huber, W also carries the final IRLS weights (1 below huber_k, so
clean data still gives the CRB; k / |r| above, as GTSAM's robust noise model would).
``scale_covariance=True`` multiplies it by the reduced chi-square chi2 / (2N - 6). rms and chi2
are always those of the plain normalized residuals of the used sightings.

Failures never raise from ``resect`` / ``refine_pose`` (only malformed arrays raise ValueError):
they return ``converged=False`` with a message: fewer than 4 distinct LEDs, collinear LEDs
(a homography needs an in-plane spread of >= 5 % of the extent; a refinement from a given pose
only needs 0.1 %), an initial pose with fewer than half of the sightings in front of their lenses,
no convergence, or an undetermined pose. A refinement step may never push a used LED behind its
lens. Measured (2-core machine, ~145 sightings): ``resect`` ~1.6 ms, the homography ~0.8 ms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hiball_graph import head
from hiball_graph.geometry import compose_perturbation

__all__ = [
    "ResectionError",
    "ResectionResult",
    "initial_pose_homography",
    "refine_pose",
    "resect",
]

MIN_LEDS = 4
# Second / first singular value of the centred LED positions below which the LEDs are called
# collinear: for the refinement (which only needs the pose to be determined) and for the
# homography (which needs a real 2-D spread: a single perturbed row, ~3 %, gives garbage).
_COLLINEAR_RATIO = 1e-3
_COLLINEAR_RATIO_HOMOGRAPHY = 0.05
_COND_LIMIT = 1e12  # of J^T W J (after column scaling) before calling the geometry degenerate


class ResectionError(ValueError):
    """The sightings do not determine a pose (too few, collinear, degenerate); the message says why."""


@dataclass(frozen=True)
class ResectionResult:
    """Pose from sightings.

    R (3, 3), t (3,): world_from_head (NaN when no pose could be computed).
    covariance (6, 6): in the Pose3 tangent [omega, v] (rad, m) at the returned pose; unscaled
    (J^T W J)^-1 unless the refinement was asked to scale it. rms: root mean square of the
    normalized residual components (1 when the sigmas are right). chi2: sum of their squares.
    n_used: sightings kept; inliers (N,) bool marks them. iterations: LM steps over all
    rejection rounds. converged: the pose is usable. message: why not (empty when fine).
    """

    R: np.ndarray
    t: np.ndarray
    covariance: np.ndarray
    rms: float
    chi2: float
    n_used: int
    inliers: np.ndarray
    iterations: int
    converged: bool
    message: str = ""

    def __post_init__(self) -> None:
        for name, shape in (("R", (3, 3)), ("t", (3,)), ("covariance", (6, 6))):
            arr = np.array(getattr(self, name), dtype=float)
            if arr.shape != shape:
                raise ValueError(f"ResectionResult.{name}: expected {shape}, got {arr.shape}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        inl = np.array(self.inliers, dtype=bool)
        inl.setflags(write=False)
        object.__setattr__(self, "inliers", inl)

    @property
    def sigmas(self) -> np.ndarray:
        """Standard deviations (6,) of [omega (rad), v (m)] from the covariance."""
        return np.sqrt(np.diag(self.covariance))


def _failed(n: int, message: str, iterations: int = 0) -> ResectionResult:
    nan33 = np.full((3, 3), np.nan)
    return ResectionResult(
        nan33,
        np.full(3, np.nan),
        np.full((6, 6), np.nan),
        float("nan"),
        float("nan"),
        0,
        np.zeros(n, dtype=bool),
        iterations,
        False,
        message,
    )


# -- input checks ----------------------------------------------------------------------------------
def _as_inputs(views, uv, leds_W) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    views = np.asarray(views, dtype=np.int64).reshape(-1)
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    leds_W = np.asarray(leds_W, dtype=float).reshape(-1, 3)
    n = len(views)
    if uv.shape[0] != n or leds_W.shape[0] != n:
        raise ValueError(
            f"sightings: views ({n},), uv {uv.shape} and leds_W {leds_W.shape} must have N rows"
        )
    if n and (views.min() < 0 or views.max() >= head.N_VIEWS):
        raise ValueError("sightings: view indices must lie in 0..25")
    return views, uv, leds_W


def whitener(cov: np.ndarray) -> np.ndarray:
    """(N, 2, 2) L⁻¹ of 2 x 2 covariances S = L Lᵀ (closed-form Cholesky): L⁻¹ r has
    covariance I. Raises ValueError unless every S is finite and positive definite."""
    cov = np.asarray(cov, dtype=float)
    a2 = cov[:, 0, 0]
    if not np.all(np.isfinite(cov)) or np.any(a2 <= 0):
        raise ValueError("sigma: 2 x 2 covariances must be finite and positive definite")
    a = np.sqrt(a2)
    b = 0.5 * (cov[:, 1, 0] + cov[:, 0, 1]) / a
    c2 = cov[:, 1, 1] - b**2
    if np.any(c2 <= 0):
        raise ValueError("sigma: 2 x 2 covariances must be finite and positive definite")
    c = np.sqrt(c2)
    out = np.zeros_like(cov)
    out[:, 0, 0] = 1 / a
    out[:, 1, 0] = -b / (a * c)
    out[:, 1, 1] = 1 / c
    return out


def _as_sigma(sigma, n: int) -> np.ndarray:
    """(N, 2) sigmas, or for (N, 2, 2) covariances their whiteners (``whitener``)."""
    s = np.asarray(sigma, dtype=float)
    if s.shape == (n, 2, 2):
        return whitener(s)
    if s.ndim == 0:
        s = np.full((n, 2), float(s))
    elif s.shape == (n,):
        s = np.repeat(s[:, None], 2, axis=1)
    elif s.shape != (n, 2):
        raise ValueError(
            f"sigma: expected a scalar, ({n},), ({n}, 2) or ({n}, 2, 2) covariances, got {s.shape}"
        )
    if np.any(~np.isfinite(s)) or np.any(s <= 0):
        raise ValueError("sigma: must be finite and > 0")
    return s


def _geometry_problem(leds_W: np.ndarray, collinear_ratio: float = _COLLINEAR_RATIO) -> str:
    """Empty string if the LEDs can determine a pose, else the reason."""
    if not np.all(np.isfinite(leds_W)):
        return "non-finite LED positions"
    # Distinct LEDs (to the micrometre) by a 1-D key: far cheaper than np.unique(axis=0).
    key = np.round(leds_W, 6) @ np.array([1.0, np.pi, np.e])
    n_distinct = len(np.unique(key))
    if n_distinct < MIN_LEDS:
        return (
            f"too few sightings: {n_distinct} distinct LEDs, need at least {MIN_LEDS} not collinear"
        )
    sv = np.linalg.svd(leds_W - leds_W.mean(axis=0), compute_uv=False)
    if sv[1] < collinear_ratio * sv[0]:
        return (
            f"degenerate geometry: the {n_distinct} LEDs are (nearly) collinear (spread across "
            f"{100 * sv[1] / sv[0]:.2g} % of the spread along, need {100 * collinear_ratio:.2g} %)"
        )
    return ""


# -- initial guess: planar homography -------------------------------------------------------------
def _plane_frame(leds_W: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Best-fit plane of the LEDs: (P, centroid, scale, X') with X' = P^T (X - centroid), P a
    proper rotation whose third column is the plane normal (toward +z of W when not horizontal-
    ambiguous), and scale = RMS in-plane radius / sqrt(2) (Hartley)."""
    centroid = leds_W.mean(axis=0)
    _, _, Vt = np.linalg.svd(leds_W - centroid, full_matrices=False)
    P = Vt.T.copy()
    if P[2, 2] < 0:  # normal toward +z of W when possible (cosmetic; the sign is free)
        P[:, 2] *= -1
    if np.linalg.det(P) < 0:
        P[:, 1] *= -1
    Xp = (leds_W - centroid) @ P
    scale = float(np.sqrt(np.mean(np.sum(Xp[:, :2] ** 2, axis=1)) / 2.0))
    return P, centroid, scale, Xp


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays (np.cross is slow on small arrays)."""
    return np.column_stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ]
    )


def _orthogonal_pair(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (N, 3) orthogonal to the unit rows of b and to each other."""
    a = np.zeros_like(b)
    use_x = np.abs(b[:, 0]) < 0.9
    a[use_x, 0] = 1.0
    a[~use_x, 1] = 1.0
    p = _cross(a, b)
    p /= np.sqrt(np.einsum("ni,ni->n", p, p))[:, None]
    q = _cross(b, p)
    return p, q


def _dlt_homography(b: np.ndarray, d: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float]:
    """h with b_i ~ H d_i by weighted DLT; returns H (3, 3) and sigma_8 / sigma_7 (degeneracy)."""
    p, q = _orthogonal_pair(b)
    rows_p = (p[:, :, None] * d[:, None, :]).reshape(-1, 9) * w[:, None]
    rows_q = (q[:, :, None] * d[:, None, :]).reshape(-1, 9) * w[:, None]
    A = np.concatenate([rows_p, rows_q], axis=0)
    # QR first, then the SVD of the 9 x 9 triangle: same singular vectors, much cheaper.
    _, s, Vt = np.linalg.svd(np.linalg.qr(A, mode="r"))
    gap = s[-2] / s[0] if s[0] > 0 else 0.0
    return Vt[-1].reshape(3, 3), gap


def _decompose(H: np.ndarray, b: np.ndarray, d: np.ndarray, scale: float):
    """H = mu [s r1, s r2, -R'^T t'] -> (R' (plane_from_head), t', mu). Sign from positive depth."""
    if np.sum(np.einsum("ni,ni->n", b, d @ H.T)) < 0:
        H = -H
    M = H[:, :2] / scale
    U, S, Vt = np.linalg.svd(M, full_matrices=False)
    Q = U @ Vt  # nearest orthonormal pair (thesis eq. 3.15)
    mu = float(np.mean(S))
    r1, r2 = Q[:, 0], Q[:, 1]
    r3 = np.array(
        [
            r1[1] * r2[2] - r1[2] * r2[1],
            r1[2] * r2[0] - r1[0] * r2[2],
            r1[0] * r2[1] - r1[1] * r2[0],
        ]
    )  # eq. 4.29
    Rt = np.stack([r1, r2, r3], axis=1)  # head_from_plane
    m = H[:, 2] / mu
    return Rt.T, -Rt.T @ m, mu


def _homography(model, views, uv, leds_W, n_corrections: int, robust: bool):
    """initial_pose_homography without the input checks; raises ResectionError."""
    P, centroid, scale, Xp = _plane_frame(leds_W)
    d = np.column_stack([Xp[:, :2] / scale, np.ones(len(Xp))])
    c, b = head.backproject(model, views, uv)
    w = np.ones(len(b))
    dirs = b
    R_p = t_p = None
    for k in range(n_corrections + 1):
        H, gap = _dlt_homography(dirs, d, w)
        if gap < 1e-10:
            raise ResectionError("degenerate geometry: the homography is not determined")
        R_p, t_p, _ = _decompose(H, dirs, d, scale)
        if k == n_corrections:
            break
        p_H = (Xp - t_p) @ R_p  # R'^T (X' - t')
        rng = np.maximum(np.einsum("ni,ni->n", p_H - c, b), 1e-3)
        foot = c + rng[:, None] * b - Xp[:, 2:3] * R_p[2][None, :]  # R_p[2] = r3 in H
        dist = np.sqrt(np.einsum("ni,ni->n", foot, foot))
        dirs = foot / dist[:, None]
        w = 1.0 / dist
        if robust:
            pred = Xp[:, :2] @ R_p[:2] - R_p.T @ t_p  # x r1 + y r2 - R'^T t'
            pred /= np.sqrt(np.einsum("ni,ni->n", pred, pred))[:, None]
            ang = np.linalg.norm(_cross(pred, dirs), axis=1)
            k_ang = max(3.0 * 1.4826 * float(np.median(ang)), 1e-12)
            w = w * np.minimum(1.0, k_ang / np.maximum(ang, 1e-300))
    return P @ R_p, P @ t_p + centroid


def initial_pose_homography(
    model: head.HeadModel,
    views: np.ndarray,
    uv: np.ndarray,
    leds_W: np.ndarray,
    n_corrections: int = 2,
    robust: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """world_from_head (R (3, 3), t (3,) m) from sightings without a prior pose (thesis §4.2.4).

    views (N,), ideal uv (N, 2), LED positions leds_W (N, 3) in W (m). ``n_corrections`` = 0 is
    the plain ceiling-sensor homography (rays from the head origin, LEDs on their best-fit
    plane); each further pass corrects for the lens-centre offsets and the LEDs' heights off the
    plane (see the module docstring). ``robust`` applies a Huber weight to the angular residuals
    in the correction passes. Raises ``ResectionError`` when the sightings cannot determine a pose.
    """
    views, uv, leds_W = _as_inputs(views, uv, leds_W)
    problem = _geometry_problem(leds_W, _COLLINEAR_RATIO_HOMOGRAPHY)
    if problem:
        raise ResectionError(problem)
    if not np.all(np.isfinite(uv)):
        raise ResectionError("non-finite sensor coordinates")
    return _homography(model, views, uv, leds_W, int(n_corrections), robust)


# -- non-linear refinement ------------------------------------------------------------------------
@dataclass(frozen=True)
class _Eval:
    r: np.ndarray  # (N, 2) normalized residuals
    J: np.ndarray  # (N, 2, 6) whitened pose Jacobians
    wts: np.ndarray  # (N,) IRLS weights (0 for unused sightings)
    rho: np.ndarray  # (N,) robust cost per sighting (0.5 |r|^2 without Huber; 0 if unused)
    ok: np.ndarray  # (N,) used: in the mask, in front of the lens, finite

    @property
    def cost(self) -> float:
        return float(np.sum(self.rho))


def _evaluate(model, views, uv, sig, leds_W, R, t, mask, huber_k) -> _Eval:
    pr = head.project(model, views, R, t, leds_W, jacobians=True)
    if sig.ndim == 3:  # whiteners of full 2 x 2 covariances
        r = np.einsum("nab,nb->na", sig, pr.uv - uv)
        J = np.einsum("nab,nbk->nak", sig, pr.J_pose)
    else:
        r = (pr.uv - uv) / sig
        J = pr.J_pose / sig[:, :, None]
    ok = mask & (pr.depth > 0) & np.all(np.isfinite(r), axis=1)
    r = np.where(ok[:, None], r, 0.0)
    e = np.sqrt(np.einsum("ni,ni->n", r, r))
    if huber_k is None:
        wts = ok.astype(float)
        rho = 0.5 * e**2
    else:
        wts = np.where(ok, np.minimum(1.0, huber_k / np.maximum(e, 1e-300)), 0.0)
        rho = np.where(ok, np.where(e <= huber_k, 0.5 * e**2, huber_k * e - 0.5 * huber_k**2), 0.0)
    return _Eval(r, J, wts, rho, ok)


def _normal_equations(ev: _Eval, wts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A = sum w J^T J (6, 6), g = sum w J^T r (6,) over the used sightings."""
    Jm = ev.J[ev.ok].reshape(-1, 6)
    rm = ev.r[ev.ok].reshape(-1)
    wm = np.repeat(wts[ev.ok], 2)
    JtW = Jm.T * wm
    return JtW @ Jm, JtW @ rm


def _lm(model, views, uv, sig, leds_W, R, t, mask, huber_k, max_iter, tol):
    """Levenberg-Marquardt on the pose: (R, t, last evaluation, iterations, converged, message)."""
    ev = _evaluate(model, views, uv, sig, leds_W, R, t, mask, huber_k)
    n_front, n_mask = int(ev.ok.sum()), int(mask.sum())
    if n_front < max(3, n_mask / 2):
        return (
            R,
            t,
            ev,
            0,
            False,
            f"only {n_front} of {n_mask} sightings in front of their lenses at the initial pose",
        )
    lam = 1e-6
    it = 0
    while it < max_iter:
        A, g = _normal_equations(ev, ev.wts)
        D = np.sqrt(np.maximum(np.diag(A), 1e-300))
        As, gs = A / np.outer(D, D), g / D
        try:
            gn = np.linalg.solve(As, gs)
        except np.linalg.LinAlgError:
            return R, t, ev, it, False, "degenerate geometry: the pose is not determined"
        # Converged when the full Gauss-Newton step is tiny in pose sigmas (Mahalanobis size).
        if gs @ gn < tol**2:
            return R, t, ev, it, True, ""
        it += 1
        accepted = False
        while lam < 1e10:
            delta = -np.linalg.solve(As + lam * np.eye(6), gs) / D
            R_new, t_new = compose_perturbation(R, t, delta)
            ev_new = _evaluate(model, views, uv, sig, leds_W, R_new, t_new, mask, huber_k)
            # A step may not push a used LED behind its lens (which would 'lower' the cost by
            # dropping it); costs are compared on the sightings used before the step. The cost
            # carries rounding noise of ~1e-12 relative: do not reject steps on it.
            old = ev.rho[ev.ok].sum()
            if np.all(ev_new.ok[ev.ok]) and ev_new.rho[ev.ok].sum() <= old * (1 + 1e-10) + 1e-300:
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            return R, t, ev, it, True, ""  # no descent left at machine precision: a minimum
        lam = max(lam / 10.0, 1e-9)
        R, t, ev = R_new, t_new, ev_new
    return R, t, ev, it, False, f"no convergence in {max_iter} iterations"


def _refine(model, views, uv, sig, leds_W, R, t, max_iter, huber_k, reject_k, scale_cov, tol):
    """refine_pose after the input checks."""
    n = len(views)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return _failed(n, "non-finite initial pose")
    mask = np.all(np.isfinite(uv), axis=1)
    uv = np.where(mask[:, None], uv, 0.0)
    total_it = 0
    for _round in range(6):
        R, t, ev, it, converged, message = _lm(
            model, views, uv, sig, leds_W, R, t, mask, huber_k, max_iter, tol
        )
        total_it += it
        if not converged:
            return _failed(n, message, total_it)
        keep = ev.ok.copy()
        if reject_k is not None:
            keep &= np.sqrt(np.einsum("ni,ni->n", ev.r, ev.r)) <= reject_k
        if reject_k is None or np.array_equal(keep, mask):
            mask = keep
            break
        mask = keep
        problem = _geometry_problem(leds_W[mask])
        if problem:
            return _failed(n, f"after outlier rejection: {problem}", total_it)
    else:
        return _failed(n, "outlier rejection did not settle in 5 rounds", total_it)
    if not np.array_equal(ev.ok, mask):
        ev = _evaluate(model, views, uv, sig, leds_W, R, t, mask, huber_k)
    # Information with the stated sigmas; with Huber, times the final IRLS weights (1 for
    # residuals under huber_k, so the CRB for clean data; ~0 for gross outliers), which is what
    # GTSAM's robust noise model gives too.
    A, _ = _normal_equations(ev, ev.wts)
    D = np.sqrt(np.maximum(np.diag(A), 1e-300))
    As = A / np.outer(D, D)
    if np.linalg.cond(As) > _COND_LIMIT:
        return _failed(n, "degenerate geometry: the pose is not determined", total_it)
    cov = np.linalg.inv(As) / np.outer(D, D)
    cov = 0.5 * (cov + cov.T)
    n_used = int(mask.sum())
    chi2 = float(np.sum(ev.r[mask] ** 2))
    rms = float(np.sqrt(chi2 / (2 * n_used)))
    if scale_cov:
        dof = 2 * n_used - 6
        cov = cov * (chi2 / dof if dof > 0 else np.nan)
    return ResectionResult(R, t, cov, rms, chi2, n_used, mask, total_it, True, "")


def refine_pose(
    model: head.HeadModel,
    views: np.ndarray,
    uv: np.ndarray,
    sigma: np.ndarray | float,
    leds_W: np.ndarray,
    R0: np.ndarray,
    t0: np.ndarray,
    max_iter: int = 50,
    huber_k: float | None = None,
    reject_k: float | None = None,
    scale_covariance: bool = False,
    tol: float = 1e-5,
) -> ResectionResult:
    """Refine world_from_head (R0, t0) on the sigma-weighted reprojection error (thesis §4.2.4).

    views (N,), ideal uv (N, 2), sigma scalar, (N,) or (N, 2) in normalized sensor units, or
    (N, 2, 2) full covariances of each (u, v) (e.g. the reading's plus its LED's, projected),
    leds_W (N, 3) in W (m). ``huber_k`` (in sigmas, e.g. 2) turns on Huber weighting of each
    sighting's normalized residual norm. ``reject_k`` (in sigmas, e.g. 5) drops sightings whose
    normalized residual norm exceeds it after convergence and refines again (up to 5 rounds).
    Sightings behind their lens or with non-finite uv are never used; the initial pose must have
    at least half of the sightings in front of their lenses. Stops when the step's
    Mahalanobis size is below ``tol`` (in pose sigmas). Raises ValueError only for malformed
    arrays; bad data gives ``converged=False`` and a message.
    """
    views, uv, leds_W = _as_inputs(views, uv, leds_W)
    sig = _as_sigma(sigma, len(views))
    problem = _geometry_problem(leds_W)
    if problem:
        return _failed(len(views), problem)
    R = np.asarray(R0, dtype=float).reshape(3, 3)
    t = np.asarray(t0, dtype=float).reshape(3)
    return _refine(
        model, views, uv, sig, leds_W, R, t, max_iter, huber_k, reject_k, scale_covariance, tol
    )


def resect(
    model: head.HeadModel,
    views: np.ndarray,
    uv: np.ndarray,
    sigma: np.ndarray | float,
    leds_W: np.ndarray,
    initial: tuple[np.ndarray, np.ndarray] | None = None,
    huber_k: float | None = None,
    reject_k: float | None = None,
    max_iter: int = 50,
    scale_covariance: bool = False,
    tol: float = 1e-5,
) -> ResectionResult:
    """Head pose from sightings: homography initial guess (unless ``initial`` = (R0, t0) is
    given, e.g. a tracker's prediction), then ``refine_pose``. Arguments as in ``refine_pose``.
    The guess uses one correction pass (its error, ~1e-3 of the plain homography's, is far
    inside the refinement's basin; a second pass would only cost time).
    Raises ValueError only for malformed arrays; bad data gives ``converged=False`` and a
    message."""
    views, uv, leds_W = _as_inputs(views, uv, leds_W)
    n = len(views)
    sig = _as_sigma(sigma, n)
    problem = _geometry_problem(leds_W)
    if problem:
        return _failed(n, problem)
    if initial is None:
        finite = np.all(np.isfinite(uv), axis=1)
        try:
            problem = _geometry_problem(leds_W[finite], _COLLINEAR_RATIO_HOMOGRAPHY)
            if problem:
                raise ResectionError(problem + "; give an initial pose")
            R0, t0 = _homography(model, views[finite], uv[finite], leds_W[finite], 1, True)
        except ResectionError as exc:
            return _failed(n, f"initial guess: {exc}")
    else:
        R0 = np.asarray(initial[0], dtype=float).reshape(3, 3)
        t0 = np.asarray(initial[1], dtype=float).reshape(3)
    return _refine(
        model, views, uv, sig, leds_W, R0, t0, max_iter, huber_k, reject_k, scale_covariance, tol
    )

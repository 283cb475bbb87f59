"""Expressing a calibrated map in its world frame, covariances included (docs/system.md: frames).

Two frame definitions, both functions of the map itself:

- **nominal** (the default): the rigid motion that best fits the map onto the nominal map, every
  LED with the same weight (``ceiling.nominal_fit_frame``). It is fixed by all LEDs at once, so
  its own uncertainty is that of a mean over ~2,800 LEDs. First order, with z the map's errors
  (scaled, solver axes) and the fit f = A z over a set of LEDs (``rigid_fit_operator``), the
  error of LED j after the fit is a_j = z_j - B_j f: ``aligned_covariance`` (the same function,
  over the seen LEDs only, gives the *shape* covariance of either frame).
- **thesis**: origin at LED 0, x along the first row, y along the first column
  (``ceiling.ceiling_frame``), as below.

The bar scale eta (free-bar mode) is an estimate correlated with the map: ``ScaledErrors`` is the
linear model of the scaled map's errors z_j = eta e_j + (p_j - c) δeta (c the scaling centre),
with Cov(e, δeta) from the Schur information, used by both.

The thesis frame is defined by the map itself: origin at LED 0, x along
the first row, y along the first column (``ceiling.ceiling_frame``). Its definition is uncertain too, so the covariance
of a coordinate in that frame is not just the rotated marginal. To first order, with the frame
parameters f = [δo, δφ] (origin shift, rotation Rc → Rc Exp(δφ)) a linear function f = F δp of
the LEDs that define it (LED 0, first row, first column; F by central differences of
``ceiling_frame``), and p_c = Rcᵀ (p - o):

    δp_c,j = Rcᵀ δp_j + B_j f,    B_j = [-Rcᵀ, [p_c,j]×]
    Σc_j = Rcᵀ Σ_jj Rc + Rcᵀ K_j B_jᵀ + B_j K_jᵀ Rc + B_j (F K) B_jᵀ,   K = Σ Fᵀ,

where K needs Σ times 6 vectors only (``LedInformation.solve``), never the full Σ. LED 0 comes
out with zero covariance (it is the origin by definition). LEDs without sightings are independent
of the rest, with their prior covariance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hiball_graph.calibration.covariance import LedInformation
from hiball_graph.ceiling import CeilingLayout, ceiling_frame
from hiball_graph.geometry import skew, so3_log


def frame_leds(layout: CeilingLayout) -> np.ndarray:
    """Ids of the LEDs that define the ceiling frame: the first row and the first column."""
    ids = np.arange(layout.n_leds)
    row, col = layout.row_col(ids)
    return ids[(row == 0) | (col == 0)]


def frame_jacobian(
    leds: np.ndarray, layout: CeilingLayout, h: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """(ids (k,), F (6, 3k)): derivative of [origin (m), rotation (rad)] of the ceiling frame
    with respect to the frame-defining LEDs (central differences, step h in m)."""
    R0, o0 = ceiling_frame(leds, layout)
    ids = frame_leds(layout)
    F = np.zeros((6, 3 * len(ids)))
    for a, j in enumerate(ids):
        for k in range(3):
            out = []
            for s in (1.0, -1.0):
                p = leds.copy()
                p[j, k] += s * h
                R, o = ceiling_frame(p, layout)
                out.append(np.concatenate([o - o0, so3_log(R0.T @ R)]))
            F[:, 3 * a + k] = (out[0] - out[1]) / (2 * h)
    return ids, F


def ceiling_frame_covariance(
    leds: np.ndarray,
    layout: CeilingLayout,
    cov: np.ndarray,
    info: LedInformation | None,
) -> np.ndarray:
    """(n, 3, 3) covariances of the map ``leds`` (solver frame) expressed in its ceiling frame.

    ``cov`` (n, 3, 3): marginals in the solver frame (prior covariance for unseen LEDs).
    ``info`` None: only the rotation is applied (the frame's uncertainty is ignored).
    """
    Rc, o = ceiling_frame(leds, layout)
    rotated = np.einsum("ji,njk,kl->nil", Rc, cov, Rc)
    if info is None:
        return rotated
    n = len(leds)
    ids, F = frame_jacobian(leds, layout)
    col = {int(j): a for a, j in enumerate(ids)}
    pos = {int(j): b for b, j in enumerate(info.seen)}
    rhs = np.zeros((3 * len(info.seen), 6))
    K = np.zeros((n, 3, 6))  # Sigma_{j, frame} F^T
    for j in ids:
        Fj = F[:, 3 * col[int(j)] : 3 * col[int(j)] + 3]  # (6, 3)
        if int(j) in pos:
            b = pos[int(j)]
            rhs[3 * b : 3 * b + 3] += Fj.T
        else:  # unseen: independent, prior covariance
            K[j] += cov[j] @ Fj.T
    if len(info.seen):
        K[info.seen] += info.solve(rhs).reshape(len(info.seen), 3, 6)
    FSF = sum(F[:, 3 * col[int(j)] : 3 * col[int(j)] + 3] @ K[j] for j in ids)  # (6, 6)
    p_c = (leds - o) @ Rc
    B = np.concatenate([np.broadcast_to(-Rc.T, (n, 3, 3)), skew(p_c)], axis=2)  # (n, 3, 6)
    cross = np.einsum("ji,njk,nlk->nil", Rc, K, B)  # Rc^T K_j B_j^T
    out = rotated + cross + np.swapaxes(cross, 1, 2) + np.einsum("nik,kl,njl->nij", B, FSF, B)
    return 0.5 * (out + np.swapaxes(out, 1, 2))


# --- the bar scale eta (free-pose mode): its own uncertainty, propagated --------------------
#
# With ``bar="free"`` the map is multiplied by eta = mean(known / estimated station distance),
# a function of the estimated pose translations, so p' = eta p and, to first order,
#     δp'_j = eta δp_j + p_j δeta,
#     Σ'_j = eta² Σ_j + eta (p_j d_jᵀ + d_j p_jᵀ) + Var(eta) p_j p_jᵀ,   d_j = Cov(δp_j, δeta).
# Multiplying the covariance by eta² alone treats eta as exact: it keeps the solver's own scale
# uncertainty (LED priors and the head's 36 mm lens baseline) and ignores the bar's (pose noise
# over 0.25-0.75 m distances), and misses that the two cancel in the scaled map. On small maps
# that error is several shape sigmas at the map's edges (test_consistency_second_seed).


def pose_translation_functional(
    info: LedInformation, R: np.ndarray, grad_t: np.ndarray
) -> np.ndarray:
    """g (n_p,) in the order of ``info.Sigma_pp`` of a scalar with gradient ``grad_t`` (P, 3)
    with respect to the pose translations in W: GTSAM's Pose3 tangent [omega, v] moves the
    translation by R v, so the v-block of pose i is R_iᵀ grad_t[i]."""
    g = np.zeros(info.Sigma_pp.shape[0])
    for i, off in info.pose_offsets.items():
        g[off + 3 : off + 6] = R[i].T @ grad_t[i]
    return g


def ceiling_frame_cross(leds: np.ndarray, layout: CeilingLayout, c: np.ndarray) -> np.ndarray:
    """(n, 3) Cov(p_c,j, s) in the ceiling frame, from c (n, 3) = Cov(p_j, s) in the solver
    frame (zero for unseen LEDs): d_j = Rcᵀ c_j + B_j F c_frame (notation of the module)."""
    Rc, o = ceiling_frame(leds, layout)
    ids, F = frame_jacobian(leds, layout)
    Fc = F @ c[ids].reshape(-1)  # (6,) Cov(frame parameters, s)
    p_c = (leds - o) @ Rc
    B = np.concatenate([np.broadcast_to(-Rc.T, (len(leds), 3, 3)), skew(p_c)], axis=2)
    return c @ Rc + B @ Fc


def scaled_covariance(
    cov: np.ndarray, p: np.ndarray, d: np.ndarray, var_s: float, eta: float
) -> np.ndarray:
    """(n, 3, 3) covariance of eta·p given cov (n, 3, 3) of p, d (n, 3) = Cov(p, eta) and
    Var(eta) (formula above)."""
    pd = np.einsum("ni,nj->nij", p, d)
    out = eta**2 * cov + eta * (pd + np.swapaxes(pd, 1, 2)) + var_s * np.einsum("ni,nj->nij", p, p)
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def frame_relative_covariance(
    leds: np.ndarray,
    layout: CeilingLayout,
    cov: np.ndarray,
    info: LedInformation,
    scale: tuple[float, np.ndarray, float] | None = None,
    members: np.ndarray | None = None,
) -> np.ndarray:
    """(6, 6) covariance of the ceiling frame's own definition relative to the map's shape:
    the rigid motion m = [τ (m), ω (rad)], on the ceiling axes and about LED 0, that separates
    the ceiling-frame errors from the rigid-fit (shape) errors, ε_j = Rcᵀ a_j + τ + ω × p_c,j
    (ε: ceiling frame, a: after the rigid fit over the LEDs ``members`` (bool (n,), default the
    seen ones), ``aligned_covariance``). τ is minus LED 0's shape error; ω is how well the first
    row and column fix the axes. This is what makes the ceiling.csv sigmas exceed the shape
    sigmas (|ω| times the distance from LED 0).

    With h = A e that fit (``rigid_fit_operator``) and f = [δo, δφ] = F e the frame
    (module docstring): ω = Rcᵀ h_ω - δφ, τ = Rcᵀ h_t + [p̄_c]× Rcᵀ h_ω - Rcᵀ δo (p̄ the
    centroid of the fit's LEDs). ``scale`` (eta, Cov(LED, eta) (m, 3) on ``info.seen``,
    Var(eta)): the map is then scaled by eta about LED 0, m' = eta m + μ δeta, where μ = M (p - o)
    is the rigid part of that scaling as the fit and the frame see it.
    """
    Rc, o = ceiling_frame(leds, layout)
    seen = info.seen
    m = len(seen)
    fit = np.ones(m, dtype=bool) if members is None else np.asarray(members, bool)[seen]
    centroid = leds[seen][fit].mean(axis=0)
    p = leds[seen] - centroid
    pbar_c = (centroid - o) @ Rc
    B = np.concatenate([np.broadcast_to(np.eye(3), (m, 3, 3)), -skew(p)], axis=2)
    Bf = B[fit]
    A = np.zeros((6, m, 3))
    A[:, fit] = np.linalg.solve(np.einsum("nki,nkj->ij", Bf, Bf), Bf.reshape(-1, 6).T).reshape(
        6, -1, 3
    )
    A = A.reshape(6, 3 * m)
    Mh = np.zeros((6, 6))
    Mh[:3, :3] = Rc.T
    Mh[:3, 3:] = skew(pbar_c) @ Rc.T
    Mh[3:, 3:] = Rc.T
    Mf = np.zeros((6, 6))
    Mf[:3, :3] = -Rc.T
    Mf[3:, 3:] = -np.eye(3)
    ids, F = frame_jacobian(leds, layout)
    MF = Mf @ F  # (6, 3k)
    M = Mh @ A  # (6, 3m) on the seen LEDs
    pos = {int(j): b for b, j in enumerate(seen)}
    out = np.zeros((6, 6))
    for a, j in enumerate(ids):
        blk = MF[:, 3 * a : 3 * a + 3]
        if int(j) in pos:
            b = pos[int(j)]
            M[:, 3 * b : 3 * b + 3] += blk
        else:  # unseen: independent of everything else, prior covariance
            out += blk @ cov[j] @ blk.T
    out += M @ info.solve(M.T)
    if scale is not None:
        eta, c_seen, var_eta = scale
        mu = M @ (leds[seen] - o).reshape(-1)  # rigid part of a scaling about LED 0
        for a, j in enumerate(ids):
            if int(j) not in pos:  # unseen frame LEDs scale too (their c is zero)
                mu += MF[:, 3 * a : 3 * a + 3] @ (leds[j] - o)
        cm = M @ np.asarray(c_seen).reshape(-1)  # Cov(m, eta)
        out = (
            eta**2 * out + eta * (np.outer(mu, cm) + np.outer(cm, mu)) + var_eta * np.outer(mu, mu)
        )
    return 0.5 * (out + out.T)


# --- fits over a set of LEDs (nominal frame, shape), the scale included ----------------------
@dataclass(frozen=True)
class ScaledErrors:
    """First-order model of the errors of a map scaled by eta about c, in the solver's axes:
    z_j = eta e_j + u_j δeta, u_j = p_j - c (n, 3). ``cov`` (n, 3, 3): marginals of e (the
    prior's for LEDs without a sighting, independent of the seen ones); ``info``: the joint
    covariance of the seen LEDs; ``cross`` (n, 3) = Cov(e_j, δeta) (zero for unseen LEDs) and
    ``var_eta`` = Var(δeta) (0: no scale uncertainty). ``unseen_groups`` (n,): LEDs without a
    sighting that share a group id (their strip) move *together* (correlation 1: strips are
    rigid and installed as a whole, so their installation errors are shared; the conservative
    limit), -1 elsewhere; None: independent. m, m²."""

    info: LedInformation
    cov: np.ndarray
    u: np.ndarray
    eta: float = 1.0
    cross: np.ndarray | None = None
    var_eta: float = 0.0
    unseen_groups: np.ndarray | None = None

    def apply(self, V: np.ndarray) -> np.ndarray:
        """Σ_z V for V (n, 3, k): the covariance of z times k vectors (never Σ_z itself)."""
        k = V.shape[2]
        seen = self.info.seen
        W = V
        if self.unseen_groups is not None:  # unseen LEDs of one group share their error
            g = np.asarray(self.unseen_groups)
            grouped = g >= 0
            if grouped.any():
                _, inv = np.unique(g[grouped], return_inverse=True)
                sums = np.zeros((inv.max() + 1, 3, k))
                np.add.at(sums, inv, V[grouped])
                W = V.copy()
                W[grouped] = sums[inv]
        out = np.einsum("nij,njk->nik", self.cov, W)  # unseen: prior (per group)
        if len(seen):
            out[seen] = self.info.solve(V[seen].reshape(3 * len(seen), k)).reshape(-1, 3, k)
        out *= self.eta**2
        if self.var_eta or self.cross is not None:
            uV = np.einsum("ni,nik->k", self.u, V)
            out += self.var_eta * self.u[:, :, None] * uV[None, None, :]
            if self.cross is not None:
                cV = np.einsum("ni,nik->k", self.cross, V)
                out += self.eta * (self.cross[:, :, None] * uV + self.u[:, :, None] * cV)
        return out

    def blocks(self) -> np.ndarray:
        """(n, 3, 3) Cov(z_j)."""
        out = self.eta**2 * self.cov + self.var_eta * np.einsum("ni,nj->nij", self.u, self.u)
        if self.cross is not None:
            cu = np.einsum("ni,nj->nij", self.cross, self.u)
            out = out + self.eta * (cu + np.swapaxes(cu, 1, 2))
        return out


def rigid_fit_operator(q: np.ndarray, members: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B (n, 3, 6), A (6, n, 3)) of the first-order rigid fit over the LEDs ``members`` (bool
    (n,)) of a map q (n, 3), equal weights: a change z moves the fit by f = [δt, δθ] = A z
    (translation at the members' centroid, rotation), and LED j by B_j f, B_j = [I, -[q_j - q̄]×].
    A is zero on the non-members."""
    q = np.asarray(q, dtype=float)
    members = np.asarray(members, dtype=bool)
    n = len(q)
    p = q - q[members].mean(axis=0)
    B = np.concatenate([np.broadcast_to(np.eye(3), (n, 3, 3)), -skew(p)], axis=2)
    Bm = B[members]
    BtB = np.einsum("nki,nkj->ij", Bm, Bm)
    A = np.zeros((6, n, 3))
    A[:, members] = np.linalg.solve(BtB, Bm.reshape(-1, 6).T).reshape(6, -1, 3)
    return B, A


def aligned_covariance(
    model: ScaledErrors, q: np.ndarray, members: np.ndarray, R_out: np.ndarray
) -> np.ndarray:
    """(n, 3, 3) covariance of every LED's error after the rigid fit over ``members`` of the
    scaled map q (n, 3, solver frame), rotated into the output axes (p_out = R_out p):
        Σa_j = Σz_j - B_j G_jᵀ - G_j B_jᵀ + B_j (A G) B_jᵀ,   G = Σ_z Aᵀ.
    members = every LED: the nominal frame's absolute covariance; the seen LEDs: the shape."""
    B, A = rigid_fit_operator(q, members)
    G = model.apply(np.moveaxis(A, 0, 2))  # (n, 3, 6)
    AG = np.einsum("knj,nji->ki", A, G)  # (6, 6)
    BG = np.einsum("nik,njk->nij", B, G)
    out = model.blocks() - BG - np.swapaxes(BG, 1, 2) + np.einsum("nik,kl,njl->nij", B, AG, B)
    out = np.einsum("ij,njk,lk->nil", R_out, out, R_out)
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def fit_motion_covariance(
    model: ScaledErrors,
    q: np.ndarray,
    members_a: np.ndarray,
    members_b: np.ndarray,
    at: np.ndarray,
    R_out: np.ndarray,
) -> np.ndarray:
    """(6, 6) covariance of the rigid motion [τ (m), ω (rad)] between the fits over
    ``members_a`` and over ``members_b`` of the scaled map q (solver frame): τ is the
    difference of the two fits' displacements at the point ``at`` (solver frame), ω of their
    rotations, both on the output axes R_out. With a = every LED and b = the seen ones, it is
    the nominal frame's own uncertainty relative to the map's shape (what makes ceiling.csv's
    sigmas exceed the shape sigmas)."""
    M = np.zeros((6, len(q), 3))
    for sign, members in ((1.0, members_a), (-1.0, members_b)):
        _, A = rigid_fit_operator(q, members)
        arm = np.asarray(at, dtype=float) - q[np.asarray(members, dtype=bool)].mean(axis=0)
        T = np.eye(6)
        T[:3, 3:] = -skew(arm)  # displacement at `at`: δt + δθ × arm
        M += sign * np.einsum("kl,lnj->knj", T, A)
    rot = np.zeros((6, 6))
    rot[:3, :3] = R_out
    rot[3:, 3:] = R_out
    M = np.einsum("kl,lnj->knj", rot, M)
    out = np.einsum("knj,nji->ki", M, model.apply(np.moveaxis(M, 0, 2)))
    return 0.5 * (out + out.T)

"""The head refined with the ceiling: what changed since the goniometer, and is it significant.

With ``--refine-head`` the bundle adjustment holds the head's 166 revised-model parameters as
variables (``calibration.sighting_model``), with a prior at the campaign's head (the
goniometer's ``head.json``) of stated sigmas: how much the head may have changed since
(``CalibrationOptions.head_prior_*``; the goniometer's own uncertainty, < 1 µm on the lens
centres, is negligible against them). This module reports the outcome, parameter by parameter,
in the order of ``factors.head_params.head_keys`` and in each variable's tangent (lens centre
c - c0, m; sensor rotation Log(R0^T R), rad, right perturbation; calibration (fx, fy, s, u0, v0)
minus the start, normalized sensor units):

- change: refined - start; posterior sigma: sqrt(diag P) from the marginal covariance P of the
  head block (what the refined value's error is, prior included);
- change sigma: the spread of the change if the head had NOT changed. To first order the change
  is delta = P J^T W e (the data's pull, prior mean at the start), whose covariance is
  C = P - P P0^-1 P (P0 the prior covariance; equal to P I_data P). z = delta / sqrt(diag C).
  A parameter the campaign does not inform (C_ii below ``informed_fraction`` of its prior
  variance, e.g. a rigid motion of the whole head, which the poses absorb) gets no z;
- significant: |z| above the Bonferroni threshold z* = Phi^-1(1 - alpha / (2 m)) for the m
  informed parameters (family-wise false-alarm rate alpha, default 1 %: with m = 166, z* = 3.9;
  a plain |z| > 3 would flag one of 166 unchanged parameters about every other campaign);
- global test: chi2 = delta^T C^+ delta on the prior-whitened eigen-directions of C above
  ``informed_fraction``, chi-square with that many degrees of freedom: "the head changed" when
  its p-value is below alpha.

The head's body frame (``head_frame_fix``). A rotation Q of the whole head's frame (every
lens centre c -> Q c, every sensor rotation R_s -> R_s Q^T, every pose R -> R Q^T) changes no
prediction: the ceiling cannot see it, only the prior holds it, and the solver leaves whatever
small rotation its weak side constraints (pose priors, the bar's distances, the iterations'
tolerance) give it: 5-12 µrad at thesis scale, a constant rotation error of every pose solved
with the refined head. After the joint solve the refined head's frame is therefore rotated so
that the rigid rotation part of its change, fitted in the prior's metric (lens centres c ->
c + w x c, sensors phi -> phi - w, with a free translation), is zero: the refined head's body
frame is the goniometer head's by definition (as a simulated change's rigid part is removed,
``simulate.head_change``). The poses turn with it; the map, the residuals and the costs do not
change. The covariance and the change follow the projection A = I - G_w F_w that this removal
applies to the tangent change (G_w the rotation columns of the rigid basis, F_w their rows of
the weighted least-squares fit).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import stats as sps

from hiball_graph.factors.head_params import HeadPriorSigmas, head_keys
from hiball_graph.geometry import skew, so3_exp, so3_log
from hiball_graph.head import N_LENSES, N_SENSORS, N_VIEWS, HeadModel

__all__ = [
    "HeadChange",
    "HeadFrameFix",
    "head_change",
    "head_covariance",
    "head_frame_fix",
    "parameter_names",
    "rigid_basis",
    "rotate_head_frame",
    "tangent_change",
]


def parameter_names() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(names (166,), units (166,)) of the head's parameters in ``head_keys`` order."""
    names, units = [], []
    for k in range(N_LENSES):
        names += [f"lens {k} centre {a}" for a in "xyz"]
        units += ["m"] * 3
    for s in range(N_SENSORS):
        names += [f"sensor {s} rotation {a}" for a in "xyz"]
        units += ["rad"] * 3
    for v in range(N_VIEWS):
        names += [f"view {v} {p}" for p in ("fx", "fy", "skew", "u0", "v0")]
        units += ["sensor units"] * 5
    return tuple(names), tuple(units)


def tangent_change(start: HeadModel, refined: HeadModel) -> np.ndarray:
    """(166,) refined - start in each variable's tangent (module docstring)."""
    dc = (refined.lens_centres - start.lens_centres).reshape(-1)
    dr = so3_log(np.swapaxes(start.sensor_rotations, 1, 2) @ refined.sensor_rotations)
    cal0 = np.stack([start.fx, start.fy, start.skew, start.u0, start.v0], axis=1)
    cal1 = np.stack([refined.fx, refined.fy, refined.skew, refined.u0, refined.v0], axis=1)
    return np.concatenate([dc, dr.reshape(-1), (cal1 - cal0).reshape(-1)])


def rigid_basis(lens_centres: np.ndarray) -> np.ndarray:
    """(166, 6) tangent change of a rigid motion (w, tau) of the whole head's frame: every lens
    centre c -> c + w x c + tau, every sensor rotation phi -> phi - w, K' unchanged (module
    docstring; first order)."""
    G = np.zeros((166, 6))
    for k, c in enumerate(np.asarray(lens_centres, dtype=float).reshape(N_LENSES, 3)):
        G[3 * k : 3 * k + 3, :3] = -skew(c)  # w x c = -[c]x w
        G[3 * k : 3 * k + 3, 3:] = np.eye(3)
    for s in range(N_SENSORS):
        G[3 * N_LENSES + 3 * s : 3 * N_LENSES + 3 * s + 3, :3] = -np.eye(3)
    return G


def rotate_head_frame(head: HeadModel, Q: np.ndarray) -> HeadModel:
    """``head`` in its frame rotated by Q (3, 3): lens centres Q c, camera_from_head R_s Q^T
    (every view sees the same rays of a point turned by Q with it)."""
    Q = np.asarray(Q, dtype=float)
    return replace(
        head,
        lens_centres=head.lens_centres @ Q.T,
        sensor_rotations=head.sensor_rotations @ Q.T,
    )


@dataclass(frozen=True)
class HeadFrameFix:
    """The rotation Q (3, 3) that puts a refined head's frame back on its start's (module
    docstring), the rigid rotation w (3,) rad it removes, and the projection A (166, 166) it
    applies to the tangent change. Poses solved with the unrotated head turn as R -> R Q^T."""

    Q: np.ndarray
    w: np.ndarray
    A: np.ndarray


def head_frame_fix(start: HeadModel, refined: HeadModel, prior_sigma: np.ndarray) -> HeadFrameFix:
    """The body-frame fix of ``refined`` against ``start`` under the prior sigmas (166,)."""
    G = rigid_basis(start.lens_centres)
    W = 1.0 / np.asarray(prior_sigma, dtype=float) ** 2
    F = np.linalg.solve(G.T @ (W[:, None] * G), (G * W[:, None]).T)  # (6, 166)
    delta = tangent_change(start, refined)
    w = F[:3] @ delta
    return HeadFrameFix(so3_exp(-w), w, np.eye(len(delta)) - G[:, :3] @ F[:3])


def head_covariance(info) -> np.ndarray | None:
    """(166, 166) marginal covariance of the head's parameters from a ``LedInformation`` whose
    graph held them (None when it did not)."""
    if info is None:
        return None
    rows = []
    for key in head_keys():
        if key not in info.offsets:
            return None
        off, dim = info.offsets[key]
        rows.extend(range(off, off + dim))
    idx = np.array(rows)
    return info.Sigma_pp[np.ix_(idx, idx)]


@dataclass(frozen=True)
class HeadChange:
    """The head's change and its significance (module docstring); arrays (166,)."""

    names: tuple[str, ...]
    units: tuple[str, ...]
    change: np.ndarray
    prior_sigma: np.ndarray
    posterior_sigma: np.ndarray | None
    change_sigma: np.ndarray | None
    z: np.ndarray | None
    informed: np.ndarray | None
    z_threshold: float | None
    chi2: float | None
    dof: int | None
    p_value: float | None
    alpha: float
    covariance: np.ndarray | None = None  # (166, 166) marginal covariance P, tangent units
    # the rigid rotation w (3,) rad removed from the solver's head (``head_frame_fix``)
    frame_rotation_rad: np.ndarray | None = None

    @property
    def significant(self) -> np.ndarray:
        """(166,) bool: informed and |z| above the Bonferroni threshold."""
        if self.z is None:
            return np.zeros(len(self.change), dtype=bool)
        return self.informed & (np.abs(np.nan_to_num(self.z)) > self.z_threshold)

    @property
    def changed(self) -> bool | None:
        """The global test: the head changed (None without a covariance)."""
        return None if self.p_value is None else bool(self.p_value < self.alpha)

    def to_dict(self) -> dict:
        sig = self.significant

        def opt(a, i):
            return None if a is None or not np.isfinite(a[i]) else float(a[i])

        return {
            "alpha_family": self.alpha,
            "z_threshold": self.z_threshold,
            "n_informed": None if self.informed is None else int(self.informed.sum()),
            "n_significant": int(sig.sum()),
            "n_abs_z_above_3": None
            if self.z is None
            else int(np.sum(np.abs(np.nan_to_num(self.z)) > 3.0)),
            "global_chi2": self.chi2,
            "global_dof": self.dof,
            "global_p_value": self.p_value,
            "head_changed": self.changed,
            "frame_rotation_removed_rad": None
            if self.frame_rotation_rad is None
            else [float(x) for x in self.frame_rotation_rad],
            "parameters": [
                {
                    "name": self.names[i],
                    "unit": self.units[i],
                    "change": float(self.change[i]),
                    "prior_sigma": float(self.prior_sigma[i]),
                    "posterior_sigma": opt(self.posterior_sigma, i),
                    "change_sigma_if_unchanged": opt(self.change_sigma, i),
                    "z": opt(self.z, i),
                    "significant": bool(sig[i]),
                }
                for i in range(len(self.change))
            ],
        }


def head_change(
    start: HeadModel,
    refined: HeadModel,
    cov: np.ndarray | None,
    prior: HeadPriorSigmas,
    alpha: float = 0.01,
    informed_fraction: float = 1e-3,
    projection: np.ndarray | None = None,
) -> HeadChange:
    """The change from ``start`` to ``refined`` with posterior covariance ``cov`` (166, 166)
    (None: changes only) under the prior ``prior`` (module docstring). ``projection`` A: the
    body-frame fix applied to the solution (``head_frame_fix``; ``refined`` is the fixed head):
    the covariances become A P A^T and A C A^T."""
    names, units = parameter_names()
    delta = tangent_change(start, refined)
    s0 = prior.diagonal(start)
    if cov is None:
        return HeadChange(
            names, units, delta, s0, None, None, None, None, None, None, None, None, alpha
        )
    P = 0.5 * (cov + cov.T)
    C = P - P @ np.diag(1.0 / s0**2) @ P
    if projection is not None:
        P = projection @ P @ projection.T
        C = projection @ C @ projection.T
    P = 0.5 * (P + P.T)
    C = 0.5 * (C + C.T)
    c_diag = np.maximum(np.diag(C), 0.0)
    informed = c_diag > informed_fraction * s0**2
    z = np.full(len(delta), np.nan)
    z[informed] = delta[informed] / np.sqrt(c_diag[informed])
    m = int(informed.sum())
    z_thr = float(sps.norm.isf(alpha / (2 * max(m, 1))))
    # global test in prior-whitened coordinates (eigenvalues: fraction of the prior variance
    # that the data explain in each direction)
    Cw = C / np.outer(s0, s0)
    lam, U = np.linalg.eigh(0.5 * (Cw + Cw.T))
    keep = lam > informed_fraction
    proj = U[:, keep].T @ (delta / s0)
    chi2 = float(np.sum(proj**2 / lam[keep]))
    dof = int(keep.sum())
    p_value = float(sps.chi2.sf(chi2, dof)) if dof else 1.0
    return HeadChange(
        names,
        units,
        delta,
        s0,
        np.sqrt(np.maximum(np.diag(P), 0.0)),
        np.sqrt(c_diag),
        z,
        informed,
        z_thr,
        chi2,
        dof,
        p_value,
        alpha,
        P,
    )

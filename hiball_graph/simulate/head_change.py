"""Truth: a head that changed after its goniometer calibration (docs/head_refinement.md).

The change is applied to the true head's pinhole model, in the revised model's own parameters
(``head.HeadModel``): each lens centre moves by ``lens_shift_m`` in a random direction,
c_l' = c_l + dc_l, and each sensor turns by ``sensor_rotation_rad`` about a random axis,
R_s' = R_s Exp(dphi_s) (camera_from_head, right perturbation); the per-view calibrations K' and
the lens distortion (a function of the ideal sensor point, ``simulate.head_truth``) do not change.
The directions come from ``numpy.random.default_rng(seed)``, so that a campaign and a validation
set simulated with the same change see the same head.

A rigid motion of the whole head (every lens centre c -> Exp(w) c + tau, every sensor
R_s -> R_s Exp(-w)) moves its frame, not its shape: a ceiling campaign cannot see it (the poses
absorb it) and nothing downstream depends on it but the definition of the head frame. With
``remove_rigid`` (default) that part of the drawn change is removed (weighted least squares, lens
moves in units of ``lens_shift_m`` and rotations in units of ``sensor_rotation_rad``), then both
are rescaled to the stated RMS sizes (a few rounds, so that the rigid part stays below 1e-6 of
them); without it the change is as drawn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hiball_graph.geometry import skew, so3_exp
from hiball_graph.head import N_LENSES, N_SENSORS, HeadModel

__all__ = ["HeadChange", "change_deltas", "changed_head", "rigid_part"]


@dataclass(frozen=True)
class HeadChange:
    """A change of the head after its goniometer calibration (module docstring): RMS lens
    move (m), RMS sensor rotation (rad), the seed of the directions, whether the rigid part is
    removed."""

    lens_shift_m: float = 0.0
    sensor_rotation_rad: float = 0.0
    seed: int = 0
    remove_rigid: bool = True

    def __post_init__(self) -> None:
        if not (0 <= self.lens_shift_m <= 1e-3 and 0 <= self.sensor_rotation_rad <= 0.02):
            raise ValueError(
                "HeadChange: lens_shift_m must be in [0, 1 mm] and sensor_rotation_rad in "
                "[0, 20 mrad]"
            )

    @property
    def active(self) -> bool:
        return bool(self.lens_shift_m or self.sensor_rotation_rad)

    def to_dict(self, head: HeadModel | None = None) -> dict:
        out = {
            "lens_shift_m": self.lens_shift_m,
            "sensor_rotation_rad": self.sensor_rotation_rad,
            "seed": self.seed,
            "remove_rigid": self.remove_rigid,
        }
        if head is not None:
            dc, dphi = change_deltas(self, head)
            out["lens_centre_delta_m"] = dc.tolist()
            out["sensor_rotation_delta_rad"] = dphi.tolist()
        return out


def rigid_part(
    c: np.ndarray, dc: np.ndarray, dphi: np.ndarray, sc: float, sr: float
) -> tuple[np.ndarray, np.ndarray]:
    """(w, tau): the rigid head motion closest to the change (dc (6, 3), dphi (6, 3)) of lens
    centres c (6, 3), in the metric |dc| / sc, |dphi| / sr: dc ~ w x c + tau, dphi ~ -w."""
    rows, rhs = [], []
    for k in range(N_LENSES):
        rows.append(np.hstack([-skew(c[k]), np.eye(3)]) / sc)  # w x c = -[c]x w
        rhs.append(dc[k] / sc)
    for s in range(N_SENSORS):
        rows.append(np.hstack([-np.eye(3), np.zeros((3, 3))]) / sr)
        rhs.append(dphi[s] / sr)
    x = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    return x[:3], x[3:]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def change_deltas(change: HeadChange, head: HeadModel) -> tuple[np.ndarray, np.ndarray]:
    """(dc (6, 3) m, dphi (6, 3) rad) of ``change`` applied to ``head`` (module docstring)."""
    rng = np.random.default_rng(change.seed)
    dc = change.lens_shift_m * _unit(rng.standard_normal((N_LENSES, 3)))
    dphi = change.sensor_rotation_rad * _unit(rng.standard_normal((N_SENSORS, 3)))
    if not change.remove_rigid or not change.active:
        return dc, dphi
    sc = change.lens_shift_m or 1.0
    sr = change.sensor_rotation_rad or 1.0
    for _ in range(20):
        w, tau = rigid_part(head.lens_centres, dc, dphi, sc, sr)
        dc = dc - (np.cross(w, head.lens_centres) + tau)
        dphi = dphi + w
        rms_c = float(np.sqrt(np.mean(np.sum(dc**2, axis=1))))
        rms_r = float(np.sqrt(np.mean(np.sum(dphi**2, axis=1))))
        if change.lens_shift_m:
            dc *= change.lens_shift_m / rms_c
        if change.sensor_rotation_rad:
            dphi *= change.sensor_rotation_rad / rms_r
        w, tau = rigid_part(head.lens_centres, dc, dphi, sc, sr)
        if max(np.max(np.abs(w)) * 0.0181 / sc, np.max(np.abs(tau)) / sc) < 1e-6:
            break
    return dc, dphi


def changed_head(head: HeadModel, change: HeadChange, description: str = "") -> HeadModel:
    """``head`` with ``change`` applied to its lens centres and sensor rotations."""
    dc, dphi = change_deltas(change, head)
    rotations = np.array([head.sensor_rotations[s] @ so3_exp(dphi[s]) for s in range(N_SENSORS)])
    return HeadModel(
        head.lens_centres + dc,
        rotations,
        head.alpha,
        head.beta,
        head.gamma,
        head.u0,
        head.v0,
        head.roll,
        model=head.model,
        usable_limit=head.usable_limit,
        tables=head.tables,
        description=description or head.description,
    )

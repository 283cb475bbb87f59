"""All sightings of one LED in one factor, with a non-point LED and/or the head's parameters.

The ceiling calibration's default sighting factor is GTSAM's C++ projection factor
(``factors.projection``): a point LED through a fixed head. This family replaces it when the LED
is not a point (its apparent emission point moves with the viewing direction,
``hiball_graph.emission``: a = p + k P d) and/or when the head's revised-model parameters are
variables (``factors.head_params``). Sighting n of LED j, from pose X(i) = world_from_head
(R, t), through view v = (lens l, sensor s):

    c_W = R c_l + t                     (the lens centre in W)
    a   = p_j + k P d(c_W - p_j)        (apparent point; a = p_j without a coefficient)
    q   = R^T (a - t)                   (head frame)
    uv  = K'_v pinhole(R_s (q - c_l))   (``factors.head_params.project_rows``)

and its error is (uv - measured ideal uv) / sigma per axis: the factor whitens its own errors
and has a unit noise model. Variables: ``L(j)`` (Point3, W, m), the poses ``X(i)`` of its
sightings (Pose3, tangent [omega, v], T' = T Exp(xi)), optionally one coefficient (Vector1, m)
and, with ``head`` variables, the lens centres (Point3), sensor rotations (Rot3, right
perturbation) and view calibrations (Cal3_S2) its sightings go through; otherwise the head is
the constant ``HeadModel``.

Why one factor per LED: a Python ``CustomFactor`` per sighting costs a callback each (~6 µs of
overhead, then the math); one vectorized callback per LED does the numpy work once for its ~20
sightings. It creates no fill-in: eliminating an LED couples its poses whether its sightings are
one factor or many.

Robust kernels (``robust`` 'huber' / 'cauchy', threshold in sigma) act per sighting, as
GTSAM's ``noiseModel.Robust`` on a per-sighting factor would: the whitened 2-vector e of a
sighting, of norm r, is returned as s(r) e with s = sqrt(2 rho(r)) / r, so that the factor's cost
½ Σ s² r² = Σ rho(r) is exactly GTSAM's robust loss; the Jacobian is that of s(r) e.

Jacobians (analytic; chain rule through ``emission.apparent_points`` and ``project_rows``):
d q / d omega = [q]x - R^T A R [c_l]x and d q / d v = -I + R^T A R with A = d a / d c_W;
d q / d p = R^T (d a / d p); d q / d k = R^T P d; the lens centre adds R^T A R to the direct
-Jq. Behind the lens (depth <= 0) a sighting's error is the constant 2 fx of its view per axis
(``head.behind_camera_error``, whitened) with zero Jacobian rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from hiball_graph import keys
from hiball_graph.emission import LED_AXIS_W, apparent_points
from hiball_graph.factors.head_params import project_rows
from hiball_graph.geometry import skew
from hiball_graph.head import VIEW_LENS, VIEW_SENSOR, HeadModel, behind_camera_error

__all__ = ["LedSightings", "coefficient_prior", "led_sightings_error", "led_sightings_factor"]

ROBUST = ("none", "huber", "cauchy")


@dataclass(frozen=True)
class LedSightings:
    """The m sightings of one LED: the distinct pose keys they are taken from, each sighting's
    slot in them (m,), view (m,), measured ideal uv (m, 2) and sigma (m, 2) (normalized units)."""

    pose_keys: tuple[int, ...]
    pose_slot: np.ndarray
    view: np.ndarray
    uv: np.ndarray
    sigma: np.ndarray

    def __post_init__(self) -> None:
        m = len(np.asarray(self.view))
        for name, shape, dtype in (
            ("pose_slot", (m,), np.int64),
            ("view", (m,), np.int64),
            ("uv", (m, 2), float),
            ("sigma", (m, 2), float),
        ):
            arr = np.array(getattr(self, name), dtype=dtype).reshape(shape)
            object.__setattr__(self, name, arr)
        if m == 0:
            raise ValueError("LedSightings: no sighting")
        if np.any(self.pose_slot < 0) or np.any(self.pose_slot >= len(self.pose_keys)):
            raise ValueError("LedSightings.pose_slot: out of range of pose_keys")
        if not (np.all(np.isfinite(self.sigma)) and np.all(self.sigma > 0)):
            raise ValueError("LedSightings.sigma must be finite and > 0")
        object.__setattr__(self, "pose_keys", tuple(int(k) for k in self.pose_keys))

    def __len__(self) -> int:
        return len(self.view)


def coefficient_prior(key: int, sigma_m: float, mean_m: float = 0.0) -> gtsam.PriorFactorVector:
    """A prior N(mean_m, sigma_m²) on a non-point coefficient (Vector1, m)."""
    return gtsam.PriorFactorVector(
        key, np.array([float(mean_m)]), gtsam.noiseModel.Isotropic.Sigma(1, float(sigma_m))
    )


def _robust_scale(r: np.ndarray, kind: str, k: float) -> tuple[np.ndarray, np.ndarray]:
    """(s(r), s'(r) / r) per sighting for the loss of ``kind`` (module docstring)."""
    s = np.ones_like(r)
    g = np.zeros_like(r)
    if kind == "huber":
        big = r > k
        rb = r[big]
        root = np.sqrt(2.0 * k * rb - k * k)
        s[big] = root / rb
        g[big] = (k / root / rb - root / rb**2) / rb
    elif kind == "cauchy":
        big = r > 1e-6 * k
        rb = r[big]
        L = k * k * np.log1p((rb / k) ** 2)
        root = np.sqrt(L)
        s[big] = root / rb
        g[big] = (1.0 / ((1.0 + (rb / k) ** 2) * root) - root / rb**2) / rb
    return s, g


def _slots(items: np.ndarray) -> tuple[list[int], np.ndarray]:
    uniq = sorted(set(int(x) for x in items))
    pos = {x: i for i, x in enumerate(uniq)}
    return uniq, np.array([pos[int(x)] for x in items], dtype=np.int64)


def led_sightings_error(
    uv: np.ndarray,
    p: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    c: np.ndarray,
    Rs: np.ndarray,
    cal: np.ndarray,
    k: float | None,
    axis: np.ndarray = LED_AXIS_W,
    jacobians: bool = False,
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray] | None]:
    """Unwhitened errors (m, 2), depths (m,) and per-sighting Jacobians of one LED's sightings
    with measured ideal ``uv`` (m, 2).

    p (3,) the LED (or (m, 3): each sighting's own LED); R (m, 3, 3), t (m, 3) each sighting's
    pose; c (m, 3), Rs (m, 3, 3),
    cal (m, 5) each sighting's lens centre, camera_from_head rotation and calibration; k the
    coefficient (m) or None (point LED). Jacobians (m, 2, dim): 'p' (3), 'pose' (6), 'k' (1),
    'c' (3), 'Rs' (3), 'cal' (5); rows behind the lens are zero and their error 2 fx.
    """
    m = len(uv)
    cW = np.einsum("nij,nj->ni", R, c) + t
    pm = np.broadcast_to(np.asarray(p, dtype=float).reshape(-1, 3), (m, 3))
    ap = None if k is None else apparent_points(pm, k, cW, axis, jacobians)
    a = pm if ap is None else ap.a
    Rt = np.swapaxes(R, 1, 2)
    q = np.einsum("nij,nj->ni", Rt, a - t)
    uv_pred, depth, J = project_rows(q, c, Rs, cal, jacobians)
    err = uv_pred - uv
    bad = ~(depth > 0)
    if np.any(bad):
        err[bad] = behind_camera_error(cal[bad, 0])[:, None]
    if not jacobians:
        return err, depth, None
    Jq = J["q"]
    Ja = Jq @ Rt  # d uv / d a (m, 2, 3)
    out = {
        "p": Ja if ap is None else Ja @ ap.J_p,
        "pose": np.concatenate([Jq @ skew(q), -Jq], axis=2),
        "c": J["c"].copy(),
        "Rs": J["R"],
        "cal": J["cal"],
        "k": np.zeros((m, 2, 1)),
    }
    if ap is not None:
        JA = Ja @ ap.J_c @ R  # d uv / d c_l through c_W = R c_l + t (d c_W / d v = R too)
        out["pose"][:, :, :3] -= JA @ skew(c)
        out["pose"][:, :, 3:] += JA
        out["c"] += JA
        out["k"] = np.einsum("nij,nj->ni", Ja, ap.J_k)[:, :, None]
    if np.any(bad):
        for Jb in out.values():
            Jb[bad] = 0.0
    return err, depth, out


def led_sightings_factor(
    led_key: int,
    batch: LedSightings,
    head: HeadModel,
    coefficient_key: int | None = None,
    head_variables: bool = False,
    robust: str = "none",
    robust_threshold: float = 3.0,
    axis: np.ndarray = LED_AXIS_W,
) -> gtsam.CustomFactor:
    """The factor of one LED's sightings (module docstring). ``head`` is the constant head, or
    (``head_variables``) only the template whose views map to lenses and sensors."""
    if robust not in ROBUST:
        raise ValueError(f"robust kernel {robust!r} is not one of {ROBUST}")
    m = len(batch)
    view = batch.view
    inv_sigma = 1.0 / batch.sigma
    slot_p = batch.pose_slot
    n_pose = len(batch.pose_keys)
    key_list = [int(led_key), *batch.pose_keys]
    if coefficient_key is not None:
        key_list.append(int(coefficient_key))
    if head_variables:
        lenses, slot_l = _slots(VIEW_LENS[view])
        sensors, slot_s = _slots(VIEW_SENSOR[view])
        views, slot_v = _slots(view)
        lens_keys = [keys.lens_centre(x) for x in lenses]
        sensor_keys = [keys.sensor_rotation(x) for x in sensors]
        view_keys = [keys.view_calibration(x) for x in views]
        key_list += lens_keys + sensor_keys + view_keys
    else:
        c_const = head.view_centres[view].copy()
        R_const = head.view_rotations[view].copy()
        cal_const = np.stack([head.fx, head.fy, head.skew, head.u0, head.v0], axis=1)[view]

    rows_m = np.arange(m)

    def blocks(J: np.ndarray, slot: np.ndarray, n: int) -> list[np.ndarray]:
        """Per key u of ``n``: the (2m, d) Jacobian whose rows are those of its sightings."""
        if n == 1:
            return [np.asfortranarray(J.reshape(2 * m, J.shape[2]))]
        B = np.zeros((n, m, 2, J.shape[2]))
        B[slot, rows_m] = J
        return [np.asfortranarray(B[u].reshape(2 * m, J.shape[2])) for u in range(n)]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None):
        p = values.atPoint3(led_key)
        Rp = np.empty((n_pose, 3, 3))
        tp = np.empty((n_pose, 3))
        for i, key in enumerate(batch.pose_keys):
            pose = values.atPose3(key)
            Rp[i] = pose.rotation().matrix()
            tp[i] = pose.translation()
        if head_variables:
            c = np.array([values.atPoint3(key) for key in lens_keys])[slot_l]
            Rs = np.array([values.atRot3(key).matrix() for key in sensor_keys])[slot_s]
            cal = np.array([values.atCal3_S2(key).vector() for key in view_keys])[slot_v]
        else:
            c, Rs, cal = c_const, R_const, cal_const
        k = None if coefficient_key is None else float(values.atVector(coefficient_key)[0])
        err, _, J = led_sightings_error(
            batch.uv, p, Rp[slot_p], tp[slot_p], c, Rs, cal, k, axis, jacobians=H is not None
        )
        ew = err * inv_sigma
        s = g = None
        if robust != "none":
            r = np.linalg.norm(ew, axis=1)
            s, g = _robust_scale(r, robust, robust_threshold)
        if H is not None:

            def white(Jb: np.ndarray) -> np.ndarray:
                Jw = Jb * inv_sigma[:, :, None]
                if s is None:
                    return Jw
                proj = np.einsum("ni,nid->nd", ew, Jw)
                return s[:, None, None] * Jw + (g[:, None] * proj)[:, None, :] * ew[:, :, None]

            out = [np.asfortranarray(white(J["p"]).reshape(2 * m, 3))]
            out += blocks(white(J["pose"]), slot_p, n_pose)
            if coefficient_key is not None:
                out.append(np.asfortranarray(white(J["k"]).reshape(2 * m, 1)))
            if head_variables:
                out += blocks(white(J["c"]), slot_l, len(lenses))
                out += blocks(white(J["Rs"]), slot_s, len(sensors))
                out += blocks(white(J["cal"]), slot_v, len(views))
            for i, Hi in enumerate(out):
                H[i] = Hi
        if s is not None:
            ew = ew * s[:, None]
        return ew.reshape(-1)

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2 * m), key_list, error)

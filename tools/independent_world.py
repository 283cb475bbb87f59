"""An independent generator of bar campaigns and validation sets, for the robustness benchmark.

It does not use ``hiball_graph.simulate.static``: its own ceiling model (strips displaced and
turned as rigid bodies, a sagging ceiling, LED noise), its own bar (station positions off their
nominal spacing, translation and yaw play at every placement, fixed station yaw and tilt
offsets), its own measurement noise (Gaussian, sigma growing with distance², reported sigma a
100-reading sample estimate), optional reflections (extra readings of the LED being lit, at a random
(u, v) in the view's usable square) and initial poses resected on the nominal map with the user's head
(``resection.resect``, plain least squares, reflections included, as a vendor tracker would).
It shares with the product only the head projection, the visibility search and the bar
position designs (thesis cross + diagonals, or the planner's).

The truth is expressed in the product's world frame (``ceiling.nominal_fit_frame``: the rigid
fit of the map onto the nominal map); ``World.truth_in_frame(name)`` gives it in the thesis frame
too. Units SI.

    from independent_world import WorldOptions, make_world
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from hiball_graph.calibration.problem import CampaignData
from hiball_graph.ceiling import CeilingLayout, ceiling_frame, nominal_fit_frame, nominal_map
from hiball_graph.geometry import rot_x, rot_y, rot_z, so3_exp
from hiball_graph.head import (
    HeadModel,
    model_from_geometry,
    nominal_geometry,
    nominal_head,
    ray_plane_measurement,
)
from hiball_graph.resection import resect
from hiball_graph.visibility import visible_sightings_batch


@dataclass(frozen=True)
class WorldOptions:
    """A world and its campaign (defaults: 2,800 LEDs, 22 thesis positions at 1.35 m)."""

    seed: int = 0
    n_rows: int = 35
    strips_per_row: int = 10
    design: str = "thesis"  # "thesis" (cross + diagonals) or "planned"
    n_positions: int = 22
    depth_m: float = 1.35
    depth_jitter_m: float = 0.03  # tripod height varies per bar position
    strip_shift_sigma_m: float = 0.004  # per strip, rigid shift per axis
    strip_turn_sigma_rad: float = 0.001  # per strip, small rotation per axis
    led_sigma_m: float = 0.0005  # per LED per axis
    sag_m: float = 0.003  # the ceiling's centre hangs this much lower than its edges
    bar_spacing_m: float = 0.25
    bar_length_sigma_m: float = 0.01e-3  # station positions off their nominal spacing
    bar_play_m: float = 0.03e-3  # peak-to-peak translation play per placement and axis
    bar_yaw_play_rad: float = math.radians(0.2)
    bar_station_yaw_rad: float = math.radians(0.47) / 2
    bar_tilt_rad: float = math.radians(0.03)
    sigma_uv: float = 1.5e-4  # averaged reading at 1.5 m
    reflections: float = 0.0  # fraction of sightings replaced by reflections
    head: str = "exact"  # "exact" or "wrong" (true head machined, user has the design model)
    n_validation: int = 1000
    validation_depth_m: float = 1.5

    def with_(self, **kw) -> WorldOptions:
        return replace(self, **kw)


@dataclass(frozen=True)
class World:
    options: WorldOptions
    data: CampaignData
    true_leds: np.ndarray  # (n, 3) W (nominal-fit frame)
    true_R: np.ndarray
    true_t: np.ndarray
    reflection: np.ndarray  # (N,) bool: the sighting is a reflection
    true_head: HeadModel
    val_R: np.ndarray
    val_t: np.ndarray
    val_sightings: dict  # pose_id, led_id, view, uv, sigma

    def truth_in_frame(self, frame: str):
        """(leds, R_list_transform) of the truth in ``frame`` ('installation' or 'thesis'): a
        function f(points) and the rotation, so poses can follow."""
        if frame == "nominal":
            return np.eye(3), np.zeros(3)
        Rc, o = ceiling_frame(self.true_leds, self.data.layout)
        return Rc.T, -Rc.T @ o  # p_thesis = A p_W + b


def _true_ceiling(o: WorldOptions, layout: CeilingLayout, rng) -> np.ndarray:
    nom = nominal_map(layout)
    k = layout.leds_per_strip
    strips = nom.reshape(layout.n_strips, k, 3)
    centre = strips.mean(axis=1)
    out = np.empty_like(strips)
    for s in range(layout.n_strips):
        R = so3_exp(rng.normal(scale=o.strip_turn_sigma_rad, size=3))
        out[s] = (
            (strips[s] - centre[s]) @ R.T
            + centre[s]
            + rng.normal(scale=o.strip_shift_sigma_m, size=3)
        )
    leds = out.reshape(-1, 3) + rng.normal(scale=o.led_sigma_m, size=nom.shape)
    ex, ey = layout.extent_m()
    u = 2 * leds[:, 0] / ex - 1
    v = 2 * leds[:, 1] / ey - 1
    leds[:, 2] -= o.sag_m * np.clip(1 - u**2, 0, None) * np.clip(1 - v**2, 0, None)
    R, t = nominal_fit_frame(leds, nom)
    return leds @ R.T + t, (R, t)


@lru_cache(maxsize=8)
def _planned(n_rows: int, strips: int, depth: float, n: int, spacing: float):
    from hiball_graph.simulate.bar import planned_positions

    layout = CeilingLayout(n_rows=n_rows, strips_per_row=strips)
    return tuple(planned_positions(layout, nominal_head(), -depth, n, spacing))


def _placements(o: WorldOptions, layout: CeilingLayout):
    from hiball_graph.simulate.bar import thesis_positions

    if o.design == "planned":
        return list(_planned(o.n_rows, o.strips_per_row, o.depth_m, o.n_positions, o.bar_spacing_m))
    return thesis_positions(layout.extent_m(), -o.depth_m, o.n_positions)


def _bar_poses(o: WorldOptions, placements, rng, frame_Rt):
    """True poses of every placement (world frame W = installation frame)."""
    x_nom = (np.arange(4) - 1.5) * o.bar_spacing_m
    x_true = x_nom + rng.normal(scale=o.bar_length_sigma_m, size=4)
    st_yaw = rng.uniform(-1, 1, 4) * o.bar_station_yaw_rad
    st_tilt = rng.uniform(-1, 1, (4, 2)) * o.bar_tilt_rad
    Rf, tf = frame_Rt
    Rs, ts, bp, st, ori = [], [], [], [], []
    for k, pl in enumerate(placements):
        z = pl.z + rng.uniform(-1, 1) * o.depth_jitter_m
        Rb = rot_z(pl.yaw_rad)
        for orient in (0, 90, 180, 270):
            for s in range(4):
                play = rng.uniform(-0.5, 0.5) * o.bar_yaw_play_rad
                R = Rb @ rot_z(st_yaw[s]) @ rot_x(st_tilt[s, 0]) @ rot_y(st_tilt[s, 1])
                R = R @ rot_z(math.radians(orient) + play)
                t = np.array([pl.x, pl.y, z]) + Rb @ np.array([x_true[s], 0.0, 0.0])
                t = t + rng.uniform(-0.5, 0.5, 3) * o.bar_play_m
                # the placements are in the nominal map's frame: into W
                Rs.append(Rf @ R)
                ts.append(Rf @ t + tf)
                bp.append(k)
                st.append(s)
                ori.append(orient)
    lengths = {(a, b): (b - a) * o.bar_spacing_m for a in range(4) for b in range(a + 1, 4)}
    return np.array(Rs), np.array(ts), np.array(bp), np.array(st), np.array(ori), lengths


def _measure(o, geometry, pinhole, R, t, leds, layout, rng):
    seen = visible_sightings_batch(pinhole, R, t, leds, layout)
    p_H = np.einsum("nji,nj->ni", R[seen.pose_index], leds[seen.led_ids] - t[seen.pose_index])
    uv = ray_plane_measurement(geometry, seen.views, p_H)
    d = np.linalg.norm(p_H, axis=1)
    sig = o.sigma_uv * (d / 1.5) ** 2 * rng.uniform(0.8, 1.25, len(d))
    sig2 = np.stack([sig, sig], axis=1)
    uv = uv + sig2 * rng.standard_normal(uv.shape)
    reported = sig2 * np.sqrt(rng.chisquare(99, size=sig2.shape) / 99)
    return seen, uv, reported


def make_world(o: WorldOptions) -> World:
    """The world, its campaign (``CampaignData``) and a validation set (see module)."""
    rng_ceiling, rng_head, rng_bar, rng_meas, rng_refl, rng_val, rng_vmeas = (
        np.random.default_rng(s) for s in np.random.SeedSequence(o.seed).spawn(7)
    )
    layout = CeilingLayout(n_rows=o.n_rows, strips_per_row=o.strips_per_row)
    true_leds, frame_Rt = _true_ceiling(o, layout, rng_ceiling)
    if o.head == "wrong":
        from hiball_graph.simulate.head_truth import perturbed_head

        geometry = perturbed_head(rng_head, distortion_level=0.0).geometry
    else:
        geometry = nominal_geometry()
    true_pinhole = model_from_geometry(geometry, description="true head (independent world)")
    user_head = nominal_head() if o.head == "wrong" else true_pinhole
    R, t, bp, st, ori, lengths = _bar_poses(o, _placements(o, layout), rng_bar, frame_Rt)
    seen, uv, sig = _measure(o, geometry, true_pinhole, R, t, true_leds, layout, rng_meas)
    refl = np.zeros(len(uv), dtype=bool)
    pose_i, led_i, view_i = seen.pose_index, seen.led_ids, seen.views
    if o.reflections > 0:  # extra readings of the LED being lit, at a random place
        k = rng_refl.choice(len(uv), size=round(o.reflections * len(uv)), replace=False)
        pose_i, led_i, view_i = (np.r_[a, a[k]] for a in (pose_i, led_i, view_i))
        uv = np.r_[uv, rng_refl.uniform(-0.8, 0.8, (len(k), 2))]
        sig = np.r_[sig, sig[k]]
        refl = np.r_[refl, np.ones(len(k), dtype=bool)]
    nominal = nominal_map(layout)
    P = len(t)
    R0, t0 = np.empty_like(R), np.empty_like(t)
    order = np.argsort(pose_i, kind="stable")
    bounds = np.searchsorted(pose_i[order], np.arange(P + 1))
    for i in range(P):
        idx = order[bounds[i] : bounds[i + 1]]
        res = resect(user_head, view_i[idx], uv[idx], sig[idx], nominal[led_i[idx]])
        if not res.converged:
            raise RuntimeError(f"pose {i}: initial resection failed: {res.message}")
        R0[i], t0[i] = res.R, res.t
    data = CampaignData(
        head=user_head,
        layout=layout,
        nominal_leds=nominal,
        pose_ids=np.arange(P),
        initial_R=R0,
        initial_t=t0,
        bar_position=bp,
        station=st,
        orientation_deg=ori,
        bar_lengths=lengths,
        pose_index=pose_i,
        led_id=led_i,
        view=view_i,
        uv=uv,
        sigma=sig,
        source=f"independent world {o.seed}",
    )
    from hiball_graph.simulate.bar import random_validation_poses

    vR, vt = random_validation_poses(
        rng_val, layout.extent_m(), o.n_validation, depth_m=o.validation_depth_m
    )
    Rf, tf = frame_Rt
    vR, vt = Rf @ vR, vt @ Rf.T + tf
    vs, vuv, vsig = _measure(o, geometry, true_pinhole, vR, vt, true_leds, layout, rng_vmeas)
    val = {
        "pose_id": vs.pose_index,
        "led_id": vs.led_ids,
        "view": vs.views,
        "uv": vuv,
        "sigma": vsig,
    }
    return World(o, data, true_leds, R, t, refl, true_pinhole, vR, vt, val)

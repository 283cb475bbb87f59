"""Small synthetic calibration scenes for the calibration tests (no simulator, no dataset).

Truth first (a displaced ceiling, bar placements, head poses), then noise (seeded): sightings by
brute-force projection through ``head.project`` with Gaussian noise of known sigma, and initial
pose guesses perturbed from the truth. The tests import ``make_scene``; the check at the bottom
only guards the scene itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hiball_graph import head as hd
from hiball_graph.calibration.problem import CampaignData
from hiball_graph.ceiling import (
    EMISSION_HALF_ANGLE_RAD,
    CeilingLayout,
    nominal_fit_frame,
    nominal_map,
)
from hiball_graph.geometry import compose_perturbation, rot_z


@dataclass(frozen=True)
class Scene:
    data: CampaignData
    true_leds: np.ndarray  # (n, 3) in the world frame (their own fit onto the nominal map)
    true_R: np.ndarray
    true_t: np.ndarray
    outlier_ids: np.ndarray  # sighting ids of the injected 40-sigma outliers


def make_scene(
    seed: int = 0,
    n_rows: int = 10,
    strips_per_row: int = 3,
    placements: tuple[tuple[float, float, float], ...] | None = None,
    depth_m: float = 1.2,
    spacing_m: float = 0.25,
    sigma_uv: float = 1.5e-4,
    install_error_m: float = 0.004,
    pose_error: tuple[float, float] = (0.003, 0.002),
    outliers: int = 0,
    noise: bool = True,
    strip_offset: tuple[int, tuple[float, float, float]] | None = None,
) -> Scene:
    """A campaign on a small ceiling. ``placements``: (x, y, yaw) of each bar (station 0).
    ``strip_offset`` (strip, (dx, dy, dz) m): that strip installed off its nominal place."""
    rng_truth, rng_noise, rng_pose, rng_out = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4)
    )
    layout = CeilingLayout(n_rows=n_rows, strips_per_row=strips_per_row)
    nominal = nominal_map(layout)
    # truth in the nominal frame first (where the vendor's pose guesses live), expressed in the
    # world frame (its own rigid fit onto the nominal map, as the simulator's truth) at the end
    true_leds_nominal_frame = nominal + rng_truth.normal(scale=install_error_m, size=nominal.shape)
    true_leds = true_leds_nominal_frame
    if strip_offset is not None:
        strip, offset = strip_offset
        true_leds[layout.strip_of(np.arange(layout.n_leds)) == strip] += np.asarray(offset)
    ex, ey = layout.extent_m()
    if placements is None:  # a 3 x 3 grid of bar positions, each with its own yaw
        grid = [(x, y) for x in (0.15, 0.5, 0.85) for y in (0.15, 0.5, 0.85)]
        placements = tuple((fx * ex - 0.375, fy * ey, 0.37 * i) for i, (fx, fy) in enumerate(grid))
    head = hd.nominal_head()
    R_list, t_list, bar_pos, station, ori = [], [], [], [], []
    for b, (x, y, yaw) in enumerate(placements):
        Rb = rot_z(yaw)
        for o in (0, 90, 180, 270):
            for s in range(4):
                R_list.append(Rb @ rot_z(np.radians(o)))
                t_list.append(np.array([x, y, -depth_m]) + Rb @ np.array([s * spacing_m, 0, 0]))
                bar_pos.append(b)
                station.append(s)
                ori.append(o)
    true_R, true_t = np.array(R_list), np.array(t_list)
    P, n = len(true_t), layout.n_leds
    # brute-force visibility: every LED through every view from every pose
    pi, lj, vv = np.meshgrid(np.arange(P), np.arange(n), np.arange(hd.N_VIEWS), indexing="ij")
    pi, lj, vv = pi.ravel(), lj.ravel(), vv.ravel()
    pr = hd.project(head, vv, true_R[pi], true_t[pi], true_leds[lj])
    d = true_t[pi] - true_leds[lj]
    cos_emit = -d[:, 2] / np.linalg.norm(d, axis=1)  # LED axis is -z
    ok = (pr.depth > 0) & np.all(np.abs(pr.uv) <= head.usable_limit, axis=1)
    ok &= cos_emit > np.cos(EMISSION_HALF_ANGLE_RAD)
    pi, lj, vv, uv_true = pi[ok], lj[ok], vv[ok], pr.uv[ok]
    N = len(pi)
    sigma = np.full((N, 2), sigma_uv) * rng_noise.uniform(0.8, 1.25, size=(N, 1))
    uv = uv_true + (sigma * rng_noise.standard_normal((N, 2)) if noise else 0.0)
    bad = np.zeros(0, dtype=np.int64)
    if outliers:
        bad = rng_out.choice(N, size=outliers, replace=False)
        uv[bad] += rng_out.choice([-1.0, 1.0], size=(outliers, 2)) * 40 * sigma[bad]
    xi = np.concatenate(
        [
            rng_pose.normal(scale=pose_error[1], size=(P, 3)),
            rng_pose.normal(scale=pose_error[0], size=(P, 3)),
        ],
        axis=1,
    )
    R0, t0 = compose_perturbation(true_R, true_t, xi)
    data = CampaignData(
        head=head,
        layout=layout,
        nominal_leds=nominal,
        pose_ids=np.arange(P) + 100,
        initial_R=R0,
        initial_t=t0,
        bar_position=np.array(bar_pos),
        station=np.array(station),
        orientation_deg=np.array(ori),
        bar_lengths={(a, b): (b - a) * spacing_m for a in range(4) for b in range(a + 1, 4)},
        pose_index=pi,
        led_id=lj,
        view=vv,
        uv=uv,
        sigma=sigma,
        sighting_ids=np.arange(N) + 1000,
        source="synthetic scene",
    )
    Rw, tw = nominal_fit_frame(true_leds, nominal)
    return Scene(
        data,
        true_leds @ Rw.T + tw,
        np.einsum("ij,njk->nik", Rw, true_R),
        true_t @ Rw.T + tw,
        bad + 1000,
    )


def test_scene_sees_most_leds_from_several_poses():
    scene = make_scene()
    d = scene.data
    pairs = np.unique(np.stack([d.led_id, d.pose_index], axis=1), axis=0)
    per_led = np.bincount(pairs[:, 0], minlength=d.n_leds)
    assert np.mean(per_led >= 2) > 0.8

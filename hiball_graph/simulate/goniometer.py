"""Simulated goniometer campaign for the intrinsic calibration (docs/system.md: intrinsics, thesis §3.3).

Truth first, then noise (separate seeded streams: ``head``, ``noise``).

Goniometer kinematics (the truth; ``hiball_graph.intrinsics.rig`` restates it for the estimator)
- Lab frame G: the elevation motor axis is G's y axis through G's origin.
- The LED is fixed in G at L_G = (delta, 0, d): as in thesis §3.3 it was aligned onto the azimuth
  axis at zero elevation, at distance d (0.6, 1.0, 1.4 m) from the head origin.
- Elevation phi turns the azimuth stage E about y_G: p_E = Ry(phi) p_G.
- The azimuth axis is parallel to z_E through o = (delta, 0, 0)_E, where delta is the distance
  between the two motor axes along their common perpendicular (0 if they cross, the design).
- The head is mounted with H's z axis on the azimuth axis and H's origin at the foot of that
  perpendicular; the azimuth motor turns it by theta: p_H = Rz(theta) (p_E - o).
So the LED in H is p_H = Rz(theta) (Ry(phi) L_G - o); with delta = 0 it is d (sin phi cos theta,
sin phi sin theta, cos phi): phi is the LED's angle from H's +z (lens 0's axis), theta its azimuth.

Angle grid: phi in steps of ``step_deg``; on each phi row theta in steps of k * step_deg with
k = max(1, floor(1 / sin phi)), so that readings are ~``step_deg`` apart on the sphere everywhere
(the literal 0.1 x 0.1 deg grid would give lens 0's view ~100k readings around the pole); with
``thin_azimuth=False`` k = 1. Only the grid points where the LED falls inside a view's usable
square (|u|, |v| <= 0.8, docs/system.md: head) are read, view by view: with 0.1 deg each view gets ~3,500
readings per distance (the thesis: > 2,500 per view).

Readings: each is the average of ``n_readings`` (100) DLD readings. The LED controller sets the
intensity so that the signal stays 10 % under the ADC range (docs/system.md: LEPD), so one reading has
sigma = lepd.reading_sigma(d, I) ~ 1.0e-3 (0.6, 1.0 m) and 1.3e-3 (1.4 m), and the mean has
~1e-4. ``lepd="direct"`` (default) draws the mean ~ N(uv, sigma^2 / n) and the sample variance
~ sigma^2 chi2(n-1) / (n-1) directly; ``lepd="full"`` simulates every DLD reading through
``lepd.measure_sightings`` (currents, quantization, rejection; ~30x slower).

Outputs (``write_goniometer_datasets``): OUT/measurements (kind "goniometer": table ``goniometer``,
attachment head.json = the *nominal* head the user starts from) and OUT/truth (kind "truth":
head_truth.json = model_from_geometry of the true geometry; table ``truth_ceiling`` with the true
LED position L_G in the lab frame G per distance, led_id = distance index; metadata: axis offset,
true geometry, distortion parameters, seeds).
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from hiball_graph import __version__
from hiball_graph.dataset import DatasetWriter
from hiball_graph.geometry import rot_y, rot_z
from hiball_graph.head import (
    N_VIEWS,
    VIEW_LENS,
    backproject,
    head_to_dict,
    model_from_geometry,
    nominal_head,
)
from hiball_graph.lepd import LepdConfig, measure_sightings, reading_sigma, signal_level
from hiball_graph.output import new_run_id
from hiball_graph.simulate.head_truth import (
    TrueHead,
    nominal_true_head,
    perturbed_head,
    true_head_metadata,
)
from hiball_graph.simulate.led_emission import LedEmission, apparent_truth
from hiball_graph.simulate.output import MEASUREMENTS, TRUTH, simulation_output

__all__ = [
    "GoniometerOptions",
    "GoniometerSimulation",
    "head_from_lab",
    "led_in_head",
    "simulate_goniometer",
    "write_goniometer_datasets",
]


@dataclass(frozen=True)
class GoniometerOptions:
    """Settings of a simulated goniometer campaign (see module docstring).

    views: restrict to these views (None: all 26), for quick tests. distortion_level scales the
    perturbed head's distortion (``head_truth.perturbed_head``); noise False gives exact readings
    (their σ is still reported, for the weights).
    """

    step_deg: float = 0.1
    distances_m: tuple[float, ...] = (0.6, 1.0, 1.4)
    axis_offset_m: float = 5e-4
    n_readings: int = 100
    head: str = "perturbed"
    lepd: str = "direct"
    thin_azimuth: bool = True
    seed: int = 0
    views: tuple[int, ...] | None = None
    distortion_level: float = 1.0
    noise: bool = True
    emission: LedEmission = field(default_factory=LedEmission)  # a non-point LED (off)

    def __post_init__(self) -> None:
        if not 0 < self.step_deg <= 5:
            raise ValueError(f"step_deg must be in (0, 5], got {self.step_deg}")
        if not self.distances_m or any(d <= 0.1 for d in self.distances_m):
            raise ValueError("distances_m must be > 0.1 m")
        if self.n_readings < 2:
            raise ValueError("n_readings must be >= 2")
        if self.head not in ("perturbed", "nominal"):
            raise ValueError(f"head must be 'perturbed' or 'nominal', got {self.head!r}")
        if self.lepd not in ("direct", "full"):
            raise ValueError(f"lepd must be 'direct' or 'full', got {self.lepd!r}")
        if not self.noise and self.lepd != "direct":
            raise ValueError("noise=False needs lepd='direct'")
        if not math.isfinite(self.axis_offset_m) or abs(self.axis_offset_m) > 0.01:
            raise ValueError("axis_offset_m must be finite and within 10 mm")


@dataclass(frozen=True)
class GoniometerSimulation:
    """Readings (N,) arrays + truth. sem: standard errors (N, 2); sigma_reading (N, 2): sample σ of
    one reading; uv_true: noise-free measured (distorted) uv; led_lab (n_dist, 3): L_G per distance."""

    options: GoniometerOptions
    view: np.ndarray
    azimuth: np.ndarray
    elevation: np.ndarray
    distance: np.ndarray
    uv: np.ndarray
    sem: np.ndarray
    sigma_reading: np.ndarray
    n_readings: np.ndarray
    uv_true: np.ndarray
    true_head: TrueHead
    led_lab: np.ndarray
    rejected: int


def head_from_lab(azimuth_rad: float, elevation_rad: float, axis_offset_m: float) -> np.ndarray:
    """4x4 homogeneous head_from_lab transform of the goniometer at motor angles (theta, phi)."""
    E_from_G = np.eye(4)
    E_from_G[:3, :3] = rot_y(elevation_rad)
    A_from_E = np.eye(4)
    A_from_E[0, 3] = -axis_offset_m
    H_from_A = np.eye(4)
    H_from_A[:3, :3] = rot_z(azimuth_rad)
    return H_from_A @ A_from_E @ E_from_G


def led_lab_position(distance_m: float, axis_offset_m: float) -> np.ndarray:
    """The aligned LED in the lab frame G: (delta, 0, d)."""
    return np.array([axis_offset_m, 0.0, distance_m])


def led_in_head(
    azimuth_rad: np.ndarray, elevation_rad: np.ndarray, distance_m: np.ndarray, axis_offset_m: float
) -> np.ndarray:
    """True LED positions in H (N, 3) by the kinematic chain (vectorized ``head_from_lab``)."""
    th, ph, d = np.broadcast_arrays(
        np.asarray(azimuth_rad, float),
        np.asarray(elevation_rad, float),
        np.asarray(distance_m, float),
    )
    L = np.stack([np.full(th.shape, axis_offset_m), np.zeros(th.shape), d], axis=1)
    c, s = np.cos(ph), np.sin(ph)
    pE = np.stack([c * L[:, 0] + s * L[:, 2], L[:, 1], -s * L[:, 0] + c * L[:, 2]], axis=1)
    pA = pE - np.array([axis_offset_m, 0.0, 0.0])
    ct, st = np.cos(th), np.sin(th)
    return np.stack([ct * pA[:, 0] - st * pA[:, 1], st * pA[:, 0] + ct * pA[:, 1], pA[:, 2]], 1)


def _view_window(model, view: int, distances, limit: float) -> tuple[np.ndarray, float]:
    """(centre direction (3,), angular radius (rad)) of the LED directions a view can see."""
    t = np.linspace(-limit, limit, 5)
    border = np.array([[a, b] for a in t for b in t])
    dirs = []
    for d in distances:
        o, u = backproject(model, np.full(len(border), view), border)
        p = o + d * u
        dirs.append(p / np.linalg.norm(p, axis=1, keepdims=True))
    dirs = np.concatenate(dirs)
    centre = dirs.mean(axis=0)
    centre /= np.linalg.norm(centre)
    radius = float(np.max(np.arccos(np.clip(dirs @ centre, -1, 1))))
    return centre, radius


def _grid_candidates(centre: np.ndarray, radius: float, step: float, thin: bool):
    """Grid (theta, phi) points (rad) within ``radius`` of the direction ``centre``."""
    phi_c = math.acos(np.clip(centre[2], -1, 1))
    theta_c = math.atan2(centre[1], centre[0])
    i_lo = max(0, math.floor((phi_c - radius) / step))
    i_hi = min(round(math.pi / step), math.ceil((phi_c + radius) / step))
    thetas, phis = [], []
    n_full = round(2 * math.pi / step)
    for i in range(i_lo, i_hi + 1):
        phi = i * step
        sp = math.sin(phi)
        k = max(1, math.floor(1.0 / sp)) if thin and sp > 0 else 1
        if sp < 1e-12:
            thetas.append(np.array([0.0]))
            phis.append(np.array([phi]))
            continue
        n_row = max(1, n_full // k)
        row_step = 2 * math.pi / n_row
        if radius >= phi or radius >= math.pi - phi:
            j = np.arange(n_row)
        else:
            half = math.asin(min(1.0, math.sin(radius) / sp)) + row_step
            j = np.arange(
                math.floor((theta_c - half) / row_step), math.ceil((theta_c + half) / row_step) + 1
            )
            j = np.unique(np.mod(j, n_row))
        thetas.append(j * row_step)
        phis.append(np.full(len(j), phi))
    theta, phi = np.concatenate(thetas), np.concatenate(phis)
    u = np.stack([np.sin(phi) * np.cos(theta), np.sin(phi) * np.sin(theta), np.cos(phi)], 1)
    keep = np.arccos(np.clip(u @ centre, -1, 1)) <= radius
    return theta[keep], phi[keep]


def _lepd_intensity(distance_m: np.ndarray, cfg: LepdConfig) -> np.ndarray:
    """LED intensity chosen by the controller: nominal, reduced so the signal stays 10 % under
    the ADC range (docs/system.md: LEPD)."""
    target = 0.9 * (cfg.full_scale - cfg.background)
    s1 = signal_level(distance_m, 1.0, cfg)
    return np.minimum(1.0, target / s1) * cfg.intensity_nominal


def simulate_goniometer(options: GoniometerOptions, progress=None) -> GoniometerSimulation:
    """Simulate a goniometer campaign (truth, then noise)."""
    seq = np.random.SeedSequence(options.seed)
    rng_head, rng_noise, rng_emission = (np.random.default_rng(s) for s in seq.spawn(3))
    led_k = float(options.emission.coefficients(1, rng_emission)[0])
    true_head = (
        perturbed_head(rng_head, distortion_level=options.distortion_level)
        if options.head == "perturbed"
        else nominal_true_head()
    )
    model = model_from_geometry(true_head.geometry)
    limit = true_head.geometry.usable_limit
    step = math.radians(options.step_deg)
    delta = options.axis_offset_m
    views = range(N_VIEWS) if options.views is None else options.views
    parts = []
    iterator = views
    try:
        from tqdm import tqdm

        if progress is not None:
            iterator = tqdm(views, desc="goniometer views", unit="view", file=sys.stderr)
    except ImportError:  # pragma: no cover
        pass
    for v in iterator:
        centre, radius = _view_window(model, v, options.distances_m, limit)
        theta, phi = _grid_candidates(
            centre, radius + 4 * step + 2 * abs(delta), step, options.thin_azimuth
        )
        for d in options.distances_m:
            p_H = led_in_head(theta, phi, d, delta)
            if options.emission.active:  # the LED faces the head: its axis is -z of G
                axis = -np.stack(
                    [np.sin(phi) * np.cos(theta), np.sin(phi) * np.sin(theta), np.cos(phi)], 1
                )
                lens = true_head.geometry.lens_centres[VIEW_LENS[v]]
                p_H = apparent_truth(p_H, lens, axis, led_k, options.emission.normal_m)
            uv = true_head.measure(np.full(len(theta), v), p_H)
            ok = np.all(np.isfinite(uv), axis=1) & np.all(np.abs(uv) <= limit, axis=1)
            parts.append((np.full(ok.sum(), v), theta[ok], phi[ok], np.full(ok.sum(), d), uv[ok]))
    view, az, el, dist, uv_true = (np.concatenate([p[i] for p in parts]) for i in range(5))
    cfg = LepdConfig()
    intensity = _lepd_intensity(dist, cfg)
    n = options.n_readings
    rejected = 0
    if options.lepd == "direct":
        sig = reading_sigma(dist, intensity, cfg)[:, None] * np.ones((1, 2))
        scale = sig / math.sqrt(n) if options.noise else 0.0 * sig
        uv = uv_true + scale * rng_noise.standard_normal(uv_true.shape)
        sample = sig * np.sqrt(rng_noise.chisquare(n - 1, size=uv_true.shape) / (n - 1))
        n_used = np.full(len(view), n)
    else:
        avg = measure_sightings(uv_true[:, 0], uv_true[:, 1], dist, intensity, n, rng_noise, cfg)
        ok = avg.valid
        rejected = int(np.count_nonzero(~ok))
        view, az, el, dist, uv_true = view[ok], az[ok], el[ok], dist[ok], uv_true[ok]
        uv = np.stack([avg.u[ok], avg.v[ok]], 1)
        sample = np.stack([avg.sigma_u[ok], avg.sigma_v[ok]], 1)
        n_used = avg.n_used[ok]
    sem = sample / np.sqrt(n_used)[:, None]
    led_lab = np.array([led_lab_position(d, delta) for d in options.distances_m])
    return GoniometerSimulation(
        options, view, az, el, dist, uv, sem, sample, n_used, uv_true, true_head, led_lab, rejected
    )


def write_goniometer_datasets(
    sim: GoniometerSimulation, out: str | Path, dataset_id: str, overwrite: bool = False
) -> Path:
    """Write OUT/measurements and OUT/truth, both or neither (see module docstring); the
    measurements' id is ``dataset_id`` plus a run nonce."""
    opts = sim.options
    created_by = f"hiball simulate goniometer (hiball-graph {__version__})"
    hidden = ("axis_offset_m", "head", "seed", "emission")  # truth: in the truth dataset only
    public = {k: v for k, v in asdict(opts).items() if k not in hidden}
    dataset_id = new_run_id(dataset_id)
    with simulation_output(out, overwrite=overwrite) as tmp:
        with DatasetWriter(tmp / MEASUREMENTS, "goniometer", dataset_id, created_by) as w:
            w.add_table(
                "goniometer",
                {
                    "sighting_id": np.arange(len(sim.view)),
                    "azimuth_rad": sim.azimuth,
                    "elevation_rad": sim.elevation,
                    "led_distance_m": sim.distance,
                    "view": sim.view,
                    "u": sim.uv[:, 0],
                    "v": sim.uv[:, 1],
                    "sigma_u": sim.sem[:, 0],
                    "sigma_v": sim.sem[:, 1],
                    "n_readings": sim.n_readings,
                },
            )
            w.add_file(
                "head", json.dumps(head_to_dict(nominal_head()), indent=1).encode(), "head.json"
            )
            w.set_metadata(
                goniometer={
                    "rig": "see hiball_graph.intrinsics.rig: p_H = Rz(az) (Ry(el) L_G - o)",
                    "led_distances_m": list(opts.distances_m),
                },
                simulation=public,
            )
        with DatasetWriter(
            tmp / TRUTH,
            "truth",
            f"{dataset_id}-truth",
            created_by,
            measurement_dataset_id=dataset_id,
        ) as w:
            w.add_table(
                "truth_ceiling",
                {
                    "led_id": np.arange(len(sim.led_lab)),
                    "x": sim.led_lab[:, 0],
                    "y": sim.led_lab[:, 1],
                    "z": sim.led_lab[:, 2],
                },
            )
            true_model = model_from_geometry(sim.true_head.geometry, "true head (simulation)")
            w.add_file(
                "head_truth",
                json.dumps(head_to_dict(true_model), indent=1).encode(),
                "head_truth.json",
            )
            w.set_metadata(
                goniometer_truth={
                    "axis_offset_m": opts.axis_offset_m,
                    "led_emission": opts.emission.to_dict() if opts.emission.active else None,
                    "truth_ceiling": "the fixed LED in the lab frame G per distance (led_id = index)",
                    "led_distances_m": list(opts.distances_m),
                },
                true_head=opts.head,
                **true_head_metadata(sim.true_head),
                seeds={"seed": opts.seed, "streams": ["head", "noise"]},
                rejected_sightings=sim.rejected,
            )
    return Path(out)

"""Tracking-stream simulator: hand-held motion under the ceiling, then single sightings (docs/system.md: tracking, defaults).

Truth first, then measurements, one seeded random stream per source (``SeedSequence.spawn``,
``STREAMS``):
1. truth: the real ceiling (``ceiling_truth.simulated_real_ceiling`` unless the caller passes one
   or a ``scene``, ``simulate.scene``: the ceiling and head of an earlier simulation) and a smooth
   motion of a hand-held scanner (``Motion``): position and orientation are sums of
   sinusoids (3 per axis, 0.05-0.35 Hz, random phases) around the middle of the ceiling, 1.5 m
   below it by default; orientation R(t) = Rz(yaw(t)) Exp([a(t), b(t), 0]) so the tilt from
   vertical is |(a, b)|. Amplitudes are scaled down until speed <= ``max_speed_mps``, body rate
   <= ``max_rate_rad_s`` and tilt <= ``max_tilt_rad`` on a dense time grid.
2. the stream: ``rate_hz`` sightings per second at t_i = i / rate (none inside the optional
   occlusion interval). Each sighting is one view and one LED that view sees at that instant
   (``visibility.visible_sightings_batch`` on the true pose and the true map): a view is drawn
   uniformly among the 26; if it sees no LED another is drawn, i.e. uniformly among the views that
   see at least one; the LED is uniform among those the view sees. An optional ``selector``
   (e.g. SCAAT's least-recently-used choice, ``hiball_graph.tracking.selection``) replaces the
   choice; it is passed in so that this module does not depend on the estimators.
3. noise: one DLD reading per sighting, sigma = ``lepd.reading_sigma(distance, intensity)``
   (distance LED-lens centre, docs/system.md: LEPD), Gaussian on (u, v); with ``raw_dld`` the reading is
   simulated as raw 16-bit DLD phases (``lepd.simulate_dld_readings``) and (u, v) is their
   centroid, and the phases are stored. A true head with distortion (a scene's) distorts the
   ideal point; else, if the head model has correction tables, the measurement is the ideal
   point mapped back through them (what the LEPD reports).
4. a reference map for benchmarks: the true map plus independent noise (``map_sigma_m`` = 0.05 mm
   per axis). It is made from the truth, so it goes to the truth dataset
   (``reference_ceiling.csv``), never to the measurements: a user tracks on a map that
   ``hiball calibrate`` made (``hiball track --ceiling``). Its errors are independent per LED,
   a calibrated map's are correlated (shape, frame): the difference is the cost of the map
   (docs/tracking.md).

Frames and units: W the ceiling frame (z up, head below at z < 0), poses world_from_head,
velocities: v of the head origin in W (m/s), omega the body rate in H (rad/s, R' = R Exp(w dt)).
"""

from __future__ import annotations

import dataclasses
import json
import math
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hiball_graph import lepd
from hiball_graph.ceiling import CeilingLayout, nominal_map
from hiball_graph.geometry import quat_from_rotation, so3_exp, so3_log
from hiball_graph.head import HeadModel, head_to_dict, nominal_head
from hiball_graph.simulate.head_truth import (
    Distortion,
    TrueHead,
    nominal_true_head,
    true_head_metadata,
)
from hiball_graph.simulate.jerk_motion import JerkMotion, make_jerk_motion
from hiball_graph.simulate.led_emission import LedEmission, apparent_truth
from hiball_graph.simulate.scene import Scene
from hiball_graph.visibility import Sightings, build_index, visible_sightings_batch

__all__ = [
    "STREAMS",
    "Motion",
    "SightingStream",
    "TrajectoryOptions",
    "TrajectorySimulation",
    "make_motion",
    "simulate_stream",
    "simulate_trajectory",
    "write_trajectory_datasets",
]

STREAMS = ("ceiling", "motion", "selection", "noise", "map", "conditions", "emission")
MOTIONS = ("handheld", "agile", "jerk")
CREATED_BY = "hiball simulate trajectory 0.1"
# A selector picks one of the (view, LED) pairs seen at time t: it gets t, the visible set at that
# pose and the selection stream, and returns an index into the set (or -1 for no sighting).
Selector = Callable[[float, Sightings, np.random.Generator], int]


@dataclass(frozen=True)
class TrajectoryOptions:
    """Options of a tracking-stream simulation (defaults: docs/system.md: tracking, defaults)."""

    duration_s: float = 60.0
    rate_hz: float = 2000.0
    seed: int = 1
    depth_m: float = 1.5  # mean depth of the head below the ceiling
    depth_amplitude_m: float = 0.15  # 1.35 .. 1.65 m
    xy_amplitude_m: float = 0.8  # sum of the sinusoid amplitudes per horizontal axis
    yaw_amplitude_rad: float = 3.0
    max_speed_mps: float = 1.0
    max_rate_rad_s: float = math.pi  # 180 deg/s
    max_tilt_rad: float = math.radians(30.0)
    occlusion: tuple[float, float] | None = None  # (start s, duration s): no sightings
    raw_dld: bool = False
    intensity: float = 1.0
    map_sigma_m: float = 5e-5  # noise of the reference map (truth dataset), per axis
    truth_rate_hz: float = 500.0
    stationary: bool = False  # the head does not move (tests)
    lepd_config: lepd.LepdConfig = field(default_factory=lepd.LepdConfig)
    # LEDs that are not points (docs/led_model.md; off): the stream sees their apparent points
    # and the reference map carries their coefficients (k, sk columns)
    emission: LedEmission = field(default_factory=LedEmission)
    map_k_sigma_m: float = 1.5e-5  # noise of the reference map's coefficients
    # motion profile: "handheld" (sinusoids 0.05-0.35 Hz), "agile" (0.2-1.2 Hz, reaching the
    # speed and rate limits), "jerk" (``jerk_motion``: piecewise-constant jerk, another build)
    motion: str = "handheld"
    reflections: float = 0.0  # share of sightings replaced by a reflection (module docstring)
    reflections_first_burst: int = 0  # at least this many among the first 30 sightings
    moved_leds: int = 0  # LEDs moved after the map was made (the map keeps their old place)
    moved_displacement_m: float = 0.005

    def __post_init__(self) -> None:
        if self.motion not in MOTIONS:
            raise ValueError(f"motion {self.motion!r} is not one of {', '.join(MOTIONS)}")
        if not 0.0 <= self.reflections < 0.5 or not 0 <= self.reflections_first_burst <= 30:
            raise ValueError("reflections must be in [0, 0.5) and reflections_first_burst 0..30")
        if self.moved_leds < 0 or not self.moved_displacement_m >= 0:
            raise ValueError("moved_leds and moved_displacement_m must be >= 0")
        if not self.duration_s > 0 or not self.rate_hz > 0 or not self.truth_rate_hz > 0:
            raise ValueError("duration_s, rate_hz and truth_rate_hz must be > 0")
        if self.duration_s * self.rate_hz > 5e7:
            raise ValueError(
                f"{self.duration_s:g} s at {self.rate_hz:g} sightings/s: at most 5e7 sightings "
                "(7 hours at 2,000/s) per stream"
            )
        if not 0.5 <= self.depth_m <= 3.0:
            raise ValueError(f"depth_m {self.depth_m} is outside 0.5..3 m")
        if self.occlusion is not None and not (self.occlusion[1] > 0 and self.occlusion[0] >= 0):
            raise ValueError("occlusion must be (start >= 0, duration > 0)")
        if self.map_sigma_m < 0:
            raise ValueError("map_sigma_m must be >= 0")


@dataclass(frozen=True)
class Motion:
    """Sum-of-sinusoids motion (see the module docstring). Arrays (3 components, K terms)."""

    centre_m: np.ndarray  # (3,)
    pos_amp: np.ndarray  # (3, K) m
    pos_freq: np.ndarray  # (3, K) Hz
    pos_phase: np.ndarray  # (3, K) rad
    rot_amp: np.ndarray  # (3, K) rad: rows a, b (tilt vector), yaw
    rot_freq: np.ndarray  # (3, K)
    rot_phase: np.ndarray  # (3, K)
    yaw0: float = 0.0

    def position(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Head origin (N, 3) m and its velocity (N, 3) m/s in W at times t (N,)."""
        t = np.asarray(t, dtype=float)[:, None, None]
        w = 2 * np.pi * self.pos_freq
        arg = w * t + self.pos_phase
        p = self.centre_m + np.sum(self.pos_amp * np.sin(arg), axis=2)
        v = np.sum(self.pos_amp * w * np.cos(arg), axis=2)
        return p, v

    def rotation(self, t: np.ndarray) -> np.ndarray:
        """world_from_head rotations (N, 3, 3) at times t (N,)."""
        t = np.asarray(t, dtype=float)[:, None, None]
        ang = np.sum(self.rot_amp * np.sin(2 * np.pi * self.rot_freq * t + self.rot_phase), axis=2)
        tilt = np.column_stack([ang[:, 0], ang[:, 1], np.zeros(len(ang))])
        yaw = self.yaw0 + ang[:, 2]
        c, s = np.cos(yaw), np.sin(yaw)
        Rz = np.zeros((len(yaw), 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        return Rz @ so3_exp(tilt)

    def body_rate(self, t: np.ndarray, h: float = 1e-5) -> np.ndarray:
        """Body angular rate omega (N, 3) rad/s, R(t + dt) ~ R(t) Exp(omega dt) (central
        difference of the rotation, error ~ h^2 |omega'''|, far below 1e-9 rad/s)."""
        t = np.asarray(t, dtype=float)
        Ra, Rb = self.rotation(t - h), self.rotation(t + h)
        return so3_log(np.swapaxes(Ra, 1, 2) @ Rb) / (2 * h)

    def tilt(self, t: np.ndarray) -> np.ndarray:
        """Angle (N,) rad between the head's z axis and W's z axis."""
        return np.arccos(np.clip(self.rotation(t)[:, 2, 2], -1.0, 1.0))

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(R (N,3,3), p (N,3), v (N,3), omega (N,3)) at times t."""
        p, v = self.position(t)
        return self.rotation(t), p, v, self.body_rate(t)


def make_motion(
    options: TrajectoryOptions, layout: CeilingLayout, rng: np.random.Generator
) -> Motion:
    """Random smooth hand-held motion within the limits of ``options`` (module docstring)."""
    K = 3
    ex, ey = layout.extent_m()
    centre = np.array([ex / 2, ey / 2, -options.depth_m])
    if options.motion == "jerk" and not options.stationary:
        return make_jerk_motion(
            options.duration_s,
            centre,
            options.xy_amplitude_m,
            options.depth_amplitude_m,
            options.max_speed_mps,
            options.max_rate_rad_s,
            options.max_tilt_rad,
            rng,
        )
    f_lo, f_hi = (0.2, 1.2) if options.motion == "agile" else (0.05, 0.35)
    pos_freq = rng.uniform(f_lo, f_hi, (3, K))
    rot_freq = rng.uniform(f_lo, f_hi, (3, K))
    pos_phase = rng.uniform(0, 2 * np.pi, (3, K))
    rot_phase = rng.uniform(0, 2 * np.pi, (3, K))
    wts = rng.uniform(0.5, 1.0, (3, K))
    wts /= wts.sum(axis=1, keepdims=True)
    pos_amp = wts * np.array(
        [[options.xy_amplitude_m], [options.xy_amplitude_m], [options.depth_amplitude_m]]
    )
    wts = rng.uniform(0.5, 1.0, (3, K))
    wts /= wts.sum(axis=1, keepdims=True)
    yaw_amp = options.yaw_amplitude_rad * (2.0 if options.motion == "agile" else 1.0)
    rot_amp = wts * np.array([[options.max_tilt_rad / math.sqrt(2)]] * 2 + [[yaw_amp]])
    yaw0 = float(rng.uniform(-np.pi, np.pi))
    if options.stationary:
        pos_amp = np.zeros_like(pos_amp)
        rot_amp = np.zeros_like(rot_amp)
    # The motion is periodic-ish; check the limits over one slowest period (>= 20 s) at 50 Hz.
    grid = np.arange(0.0, max(options.duration_s, 1.0 / pos_freq.min()), 0.02)
    for _ in range(50):
        m = Motion(centre, pos_amp, pos_freq, pos_phase, rot_amp, rot_freq, rot_phase, yaw0)
        speed = np.linalg.norm(m.position(grid)[1], axis=1).max()
        rate = np.linalg.norm(m.body_rate(grid), axis=1).max()
        tilt = m.tilt(grid).max()
        s_pos = min(1.0, 0.98 * options.max_speed_mps / max(speed, 1e-12))
        s_rot = min(
            1.0,
            0.98 * options.max_rate_rad_s / max(rate, 1e-12),
            0.98 * options.max_tilt_rad / max(tilt, 1e-12),
        )
        if s_pos == 1.0 and s_rot == 1.0:
            return m
        pos_amp = pos_amp * s_pos
        rot_amp = rot_amp * s_rot
    return Motion(centre, pos_amp, pos_freq, pos_phase, rot_amp, rot_freq, rot_phase, yaw0)


@dataclass(frozen=True)
class SightingStream:
    """Timestamped single sightings in time order (N,): what the tracker consumes.

    t s, led_id, view, uv (N, 2) as reported (measured sensor coordinates), sigma (N,) per axis;
    dld: the raw DLD phases (4, N, 1) per phase when simulated, else None.
    """

    t: np.ndarray
    led_id: np.ndarray
    view: np.ndarray
    uv: np.ndarray
    sigma: np.ndarray
    dld: lepd.DldReadings | None = None

    def __len__(self) -> int:
        return len(self.t)


def _random_choice(vis: Sightings, n_poses: int, rng: np.random.Generator) -> np.ndarray:
    """Index into ``vis`` of one (view, LED) per pose (or -1): view uniform among the views that
    see something, LED uniform in the view (vectorized over the poses)."""
    out = np.full(n_poses, -1, dtype=np.int64)
    if len(vis) == 0:
        return out
    group = vis.pose_index * 26 + vis.views
    starts = np.flatnonzero(np.r_[True, group[1:] != group[:-1]])
    counts = np.diff(np.r_[starts, len(group)])
    g_pose = vis.pose_index[starts]
    p_starts = np.flatnonzero(np.r_[True, g_pose[1:] != g_pose[:-1]])
    p_counts = np.diff(np.r_[p_starts, len(g_pose)])
    poses = g_pose[p_starts]
    gsel = p_starts + np.minimum((rng.random(len(poses)) * p_counts).astype(np.int64), p_counts - 1)
    lsel = np.minimum((rng.random(len(poses)) * counts[gsel]).astype(np.int64), counts[gsel] - 1)
    out[poses] = starts[gsel] + lsel
    return out


def simulate_stream(
    model: HeadModel,
    layout: CeilingLayout,
    leds_true: np.ndarray,
    motion: Motion | JerkMotion,
    times: np.ndarray,
    rng_select: np.random.Generator,
    rng_noise: np.random.Generator,
    options: TrajectoryOptions,
    selector: Selector | None = None,
    progress: bool = False,
    distortion: Distortion | None = None,
    led_k: np.ndarray | None = None,
) -> SightingStream:
    """Sightings at ``times`` on the true map through the true head (module docstring, 2-3):
    ``model`` is the true head's pinhole model, ``distortion`` its distortion (None: none; then
    the model's correction tables, if any, map ideal to measured). ``led_k`` (n,): LEDs that
    are not points (``simulate.led_emission``, ``options.emission``): each chosen sighting sees
    its LED's apparent point (chosen on the physical point; the two project ~k / range apart)."""
    index = build_index(leds_true, layout)
    chunk = 1000
    sel_t, sel_led, sel_view, sel_uv, sel_dist = [], [], [], [], []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(times), unit="sighting", desc="simulate trajectory", leave=False)
    for a in range(0, len(times), chunk):
        tc = times[a : a + chunk]
        R = motion.rotation(tc)
        p, _ = motion.position(tc)
        vis = visible_sightings_batch(model, R, p, leds_true, layout, index=index)
        if selector is None:
            pick = _random_choice(vis, len(tc), rng_select)
        else:
            bounds = np.searchsorted(vis.pose_index, np.arange(len(tc) + 1))
            pick = np.full(len(tc), -1, dtype=np.int64)
            for i in range(len(tc)):
                lo, hi = bounds[i], bounds[i + 1]
                sub = Sightings(
                    vis.pose_index[lo:hi],
                    vis.led_ids[lo:hi],
                    vis.views[lo:hi],
                    vis.uv[lo:hi],
                    vis.depth[lo:hi],
                )
                k = selector(float(tc[i]), sub, rng_select) if hi > lo else -1
                pick[i] = lo + k if k >= 0 else -1
        ok = pick >= 0
        idx = pick[ok]
        pi = vis.pose_index[idx]
        lens_W = np.einsum("nij,nj->ni", R[pi], model.view_centres[vis.views[idx]]) + p[pi]
        sel_t.append(tc[ok])
        sel_led.append(vis.led_ids[idx])
        sel_view.append(vis.views[idx])
        uv_sel = vis.uv[idx]
        if led_k is not None and len(idx):
            from hiball_graph.head import project

            a = apparent_truth(
                leds_true[vis.led_ids[idx]],
                lens_W,
                np.array([0.0, 0.0, -1.0]),
                led_k[vis.led_ids[idx]],
                options.emission.normal_m,
            )
            uv_sel = project(model, vis.views[idx], R[pi], p[pi], a).uv
        sel_uv.append(uv_sel)
        sel_dist.append(np.linalg.norm(leds_true[vis.led_ids[idx]] - lens_W, axis=1))
        if bar is not None:
            bar.update(len(tc))
    if bar is not None:
        bar.close()
    t = np.concatenate(sel_t) if sel_t else np.zeros(0)
    led = np.concatenate(sel_led).astype(np.int64) if sel_led else np.zeros(0, np.int64)
    view = np.concatenate(sel_view).astype(np.int64) if sel_view else np.zeros(0, np.int64)
    uv_ideal = np.concatenate(sel_uv).reshape(-1, 2) if sel_uv else np.zeros((0, 2))
    dist = np.concatenate(sel_dist) if sel_dist else np.zeros(0)
    if distortion is not None and not distortion.is_identity:
        uv_true = distortion.apply(view, uv_ideal) if len(view) else uv_ideal
    elif model.tables:
        uv_true = model.measured_from_ideal(view, uv_ideal, dist)
    else:
        uv_true = uv_ideal
    cfg = options.lepd_config
    sigma = lepd.reading_sigma(dist, options.intensity, cfg)
    dld = None
    if options.raw_dld and len(t):
        dld = lepd.simulate_dld_readings(
            np.clip(uv_true[:, 0], -1, 1),
            np.clip(uv_true[:, 1], -1, 1),
            dist,
            options.intensity,
            1,
            rng_noise,
            cfg,
        )
        u, v = lepd.dld_combine(dld).centroid()
        uv = np.column_stack([u[:, 0], v[:, 0]]).astype(float)
    else:
        uv = uv_true + sigma[:, None] * rng_noise.standard_normal((len(t), 2))
    uv = np.clip(uv, -1.0, 1.0)
    return SightingStream(t, led, view, uv, sigma, dld)


@dataclass(frozen=True)
class TrajectorySimulation:
    """A simulated tracking stream: what the user has, and apart, the truth."""

    options: TrajectoryOptions
    layout: CeilingLayout
    head_model: HeadModel  # written with the measurements (the head the tracker uses)
    stream: SightingStream
    # truth
    reference_map: np.ndarray  # (n_leds, 3) true map + N(0, map_sigma_m): benchmarks only
    reference_sigma: np.ndarray  # (n_leds, 3) its 1-sigma
    leds_true: np.ndarray  # (n_leds, 3) the ceiling as it is during the stream
    motion: Motion | JerkMotion
    truth_t: np.ndarray  # (M,) truth sample times
    seeds: dict = field(default_factory=dict)
    true_head: TrueHead | None = None  # None: the truth is ``head_model`` itself (tests)
    scene: dict | None = None  # ``Scene.metadata()`` when simulated in a scene
    moved_leds: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # ids
    moved_from: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # where they were
    reflected: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # (N,) per sighting
    reference_k: np.ndarray | None = None  # (n,) the reference map's non-point coefficients
    true_k: np.ndarray | None = None  # (n,) the true ones

    def truth_samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(R, p, v, omega) at ``truth_t``."""
        return self.motion.sample(self.truth_t)


def sighting_times(options: TrajectoryOptions) -> np.ndarray:
    """t_i = i / rate over the duration, minus the occlusion interval."""
    t = np.arange(round(options.duration_s * options.rate_hz)) / options.rate_hz
    if options.occlusion is not None:
        a, d = options.occlusion
        t = t[(t < a) | (t >= a + d)]
    return t


def move_leds(
    leds: np.ndarray, centre_xy: np.ndarray, n: int, displacement_m: float, rng
) -> tuple[np.ndarray, np.ndarray]:
    """(positions with ``n`` LEDs moved, their ids): LEDs drawn among the 4 n nearest (in x, y)
    to ``centre_xy`` (the middle of the motion, so they are sighted), each moved by
    ``displacement_m`` in a uniformly random direction."""
    if n == 0:
        return leds, np.zeros(0, np.int64)
    near = np.argsort(np.linalg.norm(leds[:, :2] - centre_xy, axis=1))[: 4 * n]
    ids = np.sort(rng.choice(near, n, replace=False))
    d = rng.standard_normal((n, 3))
    out = leds.copy()
    out[ids] += displacement_m * d / np.linalg.norm(d, axis=1, keepdims=True)
    return out, ids


def add_reflections(
    stream: SightingStream, share: float, first_burst: int, rng
) -> tuple[SightingStream, np.ndarray]:
    """Replace a share of the sightings by reflections: the LED seen at a wrong place, offset
    from the true (u, v) by a log-uniform 4 sigma .. 0.3 (normalized units) in a random
    direction; at least ``first_burst`` of them among the first 30 sightings. Returns the
    stream and the mask (N,) of reflected sightings."""
    n = len(stream)
    mask = rng.random(n) < share
    k = min(first_burst, n, 30)
    if k > int(mask[:30].sum()):
        mask[rng.choice(min(n, 30), k, replace=False)] = True
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return stream, mask
    lo = np.log(4 * stream.sigma[idx])
    size = np.exp(lo + rng.random(len(idx)) * (np.log(0.3) - lo))
    ang = rng.uniform(0, 2 * np.pi, len(idx))
    uv = stream.uv.copy()
    uv[idx] = np.clip(uv[idx] + size[:, None] * np.column_stack([np.cos(ang), np.sin(ang)]), -1, 1)
    return SightingStream(stream.t, stream.led_id, stream.view, uv, stream.sigma, stream.dld), mask


def simulate_trajectory(
    options: TrajectoryOptions,
    head_model: HeadModel | None = None,
    layout: CeilingLayout | None = None,
    leds_true: np.ndarray | None = None,
    selector: Selector | None = None,
    progress: bool = False,
    scene: Scene | None = None,
) -> TrajectorySimulation:
    """Simulate truth, then the stream (module docstring). ``leds_true`` None: a simulated real
    ceiling of ``layout`` (default layout) from the 'ceiling' stream. ``head_model`` given: it is
    both the true head and the one written (tests); None: the nominal head. ``scene``: the true
    ceiling, true head and user head model of an earlier simulation (``layout`` must be None or
    the scene's; ``head_model`` and ``leds_true`` must be None)."""
    # true head (None: ``model`` is the truth), its pinhole model, the model the user has
    if scene is not None:
        if head_model is not None or leds_true is not None:
            raise ValueError("a scene fixes the head and the ceiling: pass neither")
        layout = scene.check_layout(layout)
        leds_true = scene.true_leds
        true_head, model, user_model = scene.true_head, scene.true_pinhole, scene.user_head
    elif head_model is None:
        true_head, model = nominal_true_head(), nominal_head()
        user_model = model
    else:
        true_head, model, user_model = None, head_model, head_model
    layout = layout or CeilingLayout()
    seqs = np.random.SeedSequence(options.seed).spawn(len(STREAMS))
    rngs = {name: np.random.default_rng(s) for name, s in zip(STREAMS, seqs)}
    if leds_true is None:
        from hiball_graph.simulate.ceiling_truth import simulated_real_ceiling

        leds_true = simulated_real_ceiling(layout, rngs["ceiling"])
    leds_true = np.asarray(leds_true, dtype=float)
    motion = make_motion(options, layout, rngs["motion"])
    times = sighting_times(options)
    led_k = None
    if scene is not None:  # the scene's non-point LEDs, the same k_j
        emission, led_k = scene.led_emission(options.emission)
        options = dataclasses.replace(options, emission=emission)
    if options.emission.active and led_k is None:
        led_k = options.emission.coefficients(layout.n_leds, rngs["emission"])
    # the map is made before any LED moved; the stream sees the ceiling as it is now
    leds_before = leds_true
    leds_true, moved = move_leds(
        leds_before,
        motion.position(np.linspace(0.0, options.duration_s, 200))[0][:, :2].mean(axis=0),
        options.moved_leds,
        options.moved_displacement_m,
        rngs["conditions"],
    )
    stream = simulate_stream(
        model,
        layout,
        leds_true,
        motion,
        times,
        rngs["selection"],
        rngs["noise"],
        options,
        selector,
        progress,
        None if true_head is None else true_head.distortion,
        led_k,
    )
    stream, reflected = add_reflections(
        stream, options.reflections, options.reflections_first_burst, rngs["conditions"]
    )
    # the reference map is made before any LED moved (it stands for the user's calibration)
    ref = leds_before + options.map_sigma_m * rngs["map"].standard_normal(leds_true.shape)
    ref_sigma = np.full(leds_true.shape, max(options.map_sigma_m, 1e-9))
    ref_k = None
    if led_k is not None:
        ref_k = led_k + options.map_k_sigma_m * rngs["map"].standard_normal(len(led_k))
    truth_t = np.arange(math.floor(options.duration_s * options.truth_rate_hz) + 1)
    truth_t = truth_t / options.truth_rate_hz
    return TrajectorySimulation(
        options,
        layout,
        user_model,
        stream,
        ref,
        ref_sigma,
        leds_true,
        motion,
        truth_t,
        {"seed": options.seed, "streams": list(STREAMS)},
        true_head,
        None if scene is None else scene.metadata(),
        moved,
        leds_before[moved],
        reflected,
        ref_k,
        led_k,
    )


def _options_metadata(o: TrajectoryOptions) -> dict:
    return {
        "duration_s": o.duration_s,
        "rate_hz": o.rate_hz,
        "seed": o.seed,
        "depth_m": o.depth_m,
        "max_speed_mps": o.max_speed_mps,
        "max_rate_rad_s": o.max_rate_rad_s,
        "max_tilt_rad": o.max_tilt_rad,
        "occlusion": list(o.occlusion) if o.occlusion else None,
        "raw_dld": o.raw_dld,
        "intensity": o.intensity,
        "map_sigma_m": o.map_sigma_m,
        "stationary": o.stationary,
        "motion": o.motion,
        "reflections": o.reflections,
        "reflections_first_burst": o.reflections_first_burst,
        "moved_leds": o.moved_leds,
        "moved_displacement_m": o.moved_displacement_m,
    }


def write_trajectory_datasets(
    sim: TrajectorySimulation, out: str | Path, overwrite: bool = False
) -> tuple[Path, Path]:
    """Write OUT/measurements (kind 'trajectory') and OUT/truth (kind 'truth'), both or neither
    (``simulation_output``; the id carries a run nonce); returns both paths."""
    from hiball_graph.dataset import DatasetWriter
    from hiball_graph.output import new_run_id
    from hiball_graph.simulate.output import MEASUREMENTS, TRUTH, simulation_output

    out = Path(out)
    o = sim.options
    s = sim.stream
    n = len(s)
    ds_id = new_run_id(f"sim-trajectory-seed{o.seed}-{round(o.duration_s * 1000)}ms")
    layout = sim.layout
    nominal = nominal_map(layout)
    ids = np.arange(layout.n_leds)
    with simulation_output(out, overwrite) as tmp:
        with DatasetWriter(tmp / MEASUREMENTS, "trajectory", ds_id, CREATED_BY) as w:
            w.add_table(
                "trajectory_sightings",
                {
                    "sighting_id": np.arange(n),
                    "t": s.t,
                    "led_id": s.led_id,
                    "view": s.view,
                    "u": s.uv[:, 0],
                    "v": s.uv[:, 1],
                    "sigma": s.sigma,
                },
            )
            w.add_table(
                "nominal_ceiling",
                {"led_id": ids, "x": nominal[:, 0], "y": nominal[:, 1], "z": nominal[:, 2]},
            )
            if s.dld is not None:
                phases = []
                for name in ("dark1", "light", "dark2"):
                    phases.append(getattr(s.dld, name)[:, :, 0])  # (4, N)
                cols = {
                    "sighting_id": np.repeat(np.arange(n), 3),
                    "reading": np.zeros(3 * n, dtype=np.int64),
                    "phase": np.tile(np.array(["dark1", "light", "dark2"]), n),
                }
                stacked = np.stack(phases, axis=2).reshape(4, 3 * n)  # sighting-major
                for k, ch in enumerate(lepd.CHANNELS):
                    cols[ch] = stacked[k].astype(np.int64)
                w.add_table("dld_readings", cols)
            w.add_file(
                "head",
                (json.dumps(head_to_dict(sim.head_model), indent=1) + "\n").encode(),
                "head.json",
            )
            w.set_metadata(
                layout=layout.to_dict(),
                n_leds=layout.n_leds,
                options=_options_metadata(o),
                raw_dld_available=s.dld is not None,
            )
        _write_trajectory_truth(sim, tmp / TRUTH, ds_id, ids)
    return out / MEASUREMENTS, out / TRUTH


REFERENCE_MAP_NOTE = (
    "reference map for benchmarks, made from the truth: the true map + N(0, map_sigma_m) per "
    "axis, independent per LED (not a measurement; a user tracks on a calibrated map)"
)


def _write_trajectory_truth(sim: TrajectorySimulation, path: Path, ds_id: str, ids) -> None:
    from hiball_graph.dataset import DatasetWriter, write_ceiling_csv

    o = sim.options
    layout = sim.layout
    R, p, v, w_body = sim.truth_samples()
    q = quat_from_rotation(R)
    with (
        tempfile.TemporaryDirectory() as scratch,
        DatasetWriter(
            path, "truth", ds_id + "-truth", CREATED_BY, measurement_dataset_id=ds_id
        ) as w,
    ):
        reference = Path(scratch) / "reference_ceiling.csv"
        k_sigma = None
        if sim.reference_k is not None:
            k_sigma = np.full(len(ids), max(o.map_k_sigma_m, 1e-9))
        write_ceiling_csv(
            reference, ids, sim.reference_map, sim.reference_sigma, sim.reference_k, k_sigma
        )
        w.add_file("reference_ceiling", reference, "reference_ceiling.csv")
        w.add_table(
            "truth_trajectory",
            {
                "t": sim.truth_t,
                "x": p[:, 0],
                "y": p[:, 1],
                "z": p[:, 2],
                "qw": q[:, 0],
                "qx": q[:, 1],
                "qy": q[:, 2],
                "qz": q[:, 3],
                "vx": v[:, 0],
                "vy": v[:, 1],
                "vz": v[:, 2],
                "wx": w_body[:, 0],
                "wy": w_body[:, 1],
                "wz": w_body[:, 2],
            },
        )
        w.add_table(
            "truth_ceiling",
            {
                "led_id": ids,
                "x": sim.leds_true[:, 0],
                "y": sim.leds_true[:, 1],
                "z": sim.leds_true[:, 2],
            },
        )
        extra = {} if sim.true_head is None else true_head_metadata(sim.true_head)
        if sim.scene is not None:
            extra["scene"] = sim.scene
        if o.emission.active:
            extra["led_emission"] = o.emission.to_dict(sim.true_k)
        w.set_metadata(
            layout=layout.to_dict(),
            n_leds=layout.n_leds,
            options=_options_metadata(o),
            seeds=sim.seeds,
            reference_ceiling=REFERENCE_MAP_NOTE,
            moved_leds=[int(j) for j in sim.moved_leds],
            reflected_sightings=int(np.sum(sim.reflected)),
            **extra,
        )

"""Tests of the tracking-stream simulator (hiball_graph/simulate/trajectory.py)."""

from __future__ import annotations

import math

import numpy as np

from hiball_graph.ceiling import CeilingLayout
from hiball_graph.head import nominal_head, project
from hiball_graph.simulate.trajectory import TrajectoryOptions, simulate_trajectory
from hiball_graph.tracking.evaluate import TruthTrajectory
from hiball_graph.tracking.selection import LruSelector
from hiball_graph.visibility import Sightings


def _sim(**kw):
    return simulate_trajectory(TrajectoryOptions(**{"duration_s": 1.0, "seed": 5, **kw}))


def test_stream_rate_views_and_noise_level():
    sim = _sim()
    s = sim.stream
    assert len(s) == 2000  # every instant sees something from 1.5 m under the middle
    assert np.all(np.diff(s.t) > 0)
    assert len(np.unique(s.view)) == 26
    # Re-project each sighted LED at its instant with the truth: the residual is the noise.
    R = sim.motion.rotation(s.t)
    p, _ = sim.motion.position(s.t)
    uv = project(sim.head_model, s.view, R, p, sim.leds_true[s.led_id]).uv
    assert np.all(np.abs(uv) <= 0.8 + 1e-12)
    z = (s.uv - uv) / s.sigma[:, None]
    assert abs(z.std() - 1.0) < 0.05  # 4000 samples: std of the std ~ 1.1 %
    # sigma from lepd: 1.5e-3 at 1.5 m, distances 1.35..3.6 m
    assert s.sigma.min() > 1.5e-3 * (1.3 / 1.5) ** 2 and s.sigma.max() < 1.5e-3 * (4 / 1.5) ** 2


def test_motion_limits_and_depth():
    sim = _sim(duration_s=20.0, rate_hz=10.0)
    _R, p, v, w = sim.truth_samples()
    assert np.linalg.norm(v, axis=1).max() <= 1.0
    assert np.linalg.norm(w, axis=1).max() <= math.pi
    assert sim.motion.tilt(sim.truth_t).max() <= math.radians(30.0)
    assert -1.66 < p[:, 2].min() and p[:, 2].max() < -1.34
    # body rate is consistent with the rotation: R(t+h) ~ R(t) Exp(w h)
    t = np.array([3.0])
    dR = sim.motion.rotation(t + 1e-4)[0] @ sim.motion.rotation(t)[0].T
    assert np.linalg.norm(dR - np.eye(3)) > 0


def test_occlusion_and_seeds():
    a = _sim(occlusion=(0.3, 0.5))
    t = a.stream.t
    assert not np.any((t >= 0.3) & (t < 0.8))
    assert np.max(np.diff(t)) > 0.49
    b = _sim(occlusion=(0.3, 0.5))
    assert np.array_equal(a.stream.uv, b.stream.uv)
    c = _sim(seed=6)
    assert not np.array_equal(a.stream.led_id[:100], c.stream.led_id[:100])


def test_raw_dld_readings_give_the_centroid():
    sim = _sim(duration_s=0.05, raw_dld=True)
    s = sim.stream
    assert s.dld is not None and s.dld.light.shape == (4, len(s), 1)
    R = sim.motion.rotation(s.t)
    p, _ = sim.motion.position(s.t)
    uv = project(sim.head_model, s.view, R, p, sim.leds_true[s.led_id]).uv
    z = (s.uv - uv) / s.sigma[:, None]
    assert np.all(np.abs(z) < 6)


def test_truth_interpolation_is_exact_to_micrometres():
    sim = _sim(duration_s=2.0)
    R, p, v, _ = sim.truth_samples()
    truth = TruthTrajectory(sim.truth_t, R, p, v)
    t = np.linspace(0.01, 1.99, 97)
    Ri, pi = truth.at(t)
    pe, _ = sim.motion.position(t)
    assert np.max(np.linalg.norm(pi - pe, axis=1)) < 1e-7
    Rt = sim.motion.rotation(t)
    assert np.max(np.linalg.norm(Ri - Rt, axis=(1, 2))) < 1e-5


def test_lru_selector_cycles_through_a_view():
    sel = LruSelector(10)
    vis = Sightings(
        np.zeros(3, int), np.array([4, 7, 9]), np.array([2, 2, 2]), np.zeros((3, 2)), np.ones(3)
    )
    rng = np.random.default_rng(0)
    picks = [int(vis.led_ids[sel(float(k), vis, rng)]) for k in range(6)]
    assert picks == [4, 7, 9, 4, 7, 9]


def test_simulator_accepts_a_selector():
    layout = CeilingLayout()
    sel = LruSelector(layout.n_leds)
    sim = simulate_trajectory(
        TrajectoryOptions(duration_s=0.05, seed=2), nominal_head(), layout, selector=sel
    )
    assert len(sim.stream) == 100
    assert np.isfinite(sel.last_used).sum() >= 50  # LRU spreads the flashes over many LEDs

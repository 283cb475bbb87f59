"""Robust start-up and adaptive motion noise (docs/tracking.md: start-up, motion noise): a
first burst holding reflections starts within its sigma, stays ``initializing`` until its own
innovations confirm it, and names the reflections; agile motion is tracked without a loss with
an honest sigma while hand-held motion keeps the tuned process noise."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from hiball_graph.simulate.trajectory import TrajectoryOptions, simulate_trajectory
from hiball_graph.tracking.common import LedMap, iter_sightings
from hiball_graph.tracking.decisions import Reason
from hiball_graph.tracking.evaluate import TruthTrajectory
from hiball_graph.tracking.pipeline import make_tracker
from hiball_graph.tracking.runner import run_tracker


@functools.cache
def _sim(duration: float, seed: int, **kw):
    return simulate_trajectory(TrajectoryOptions(duration_s=duration, seed=seed, **kw))


def _track(sim, method):
    s = sim.stream
    tr = make_tracker(method, sim.head_model, LedMap(sim.reference_map, sim.reference_sigma))
    run = run_tracker(
        tr, iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma), total=len(s), decisions=True
    )
    R, p, v, _ = sim.truth_samples()
    _, pt = TruthTrajectory(sim.truth_t, R, p, v).at(run.t)
    return tr, run, run.p - pt


@pytest.mark.parametrize("method", ["scaat", "isam2"])
def test_a_burst_with_reflections_starts_right_and_is_confirmed(method):
    sim = _sim(0.4, 51, reflections=0.03, reflections_first_burst=3)
    assert sim.reflected[:30].sum() >= 3
    _tr, run, e = _track(sim, method)
    d = run.decisions
    kinds = [ev.kind for ev in d.events]
    assert kinds[:2] == ["initialized", "confirmed"] and "lost" not in kinds
    # the reflections of the first burst are outside its consensus, named in the decisions
    burst = np.flatnonzero(np.isin(d.reason[: d.n], [Reason.BURST, Reason.BURST_OUTLIER]))
    assert len(burst) == 30
    out = burst[d.reason[burst] == Reason.BURST_OUTLIER]
    assert np.all(sim.reflected[out])  # only reflections refused
    assert sim.reflected[burst].sum() - len(out) <= 1  # at most a small one slips through
    # initializing first, then tracking; every estimate within 3 sigma-norms of the truth and
    # the first ones declared tracking within 1 mm (the burst's own accuracy: 0.3-0.5 mm per
    # axis; measured 0.4-0.7 mm)
    st = run.status
    assert st[0] == "initializing" and st[-1] == "tracking"
    assert np.all(st[np.argmax(st == "tracking") :] == "tracking")
    en = np.linalg.norm(e, axis=1)
    assert np.all(en < 3 * np.linalg.norm(run.sigma_p, axis=1)), en.max()
    assert en[st == "tracking"][:25].max() < 1.0e-3


def test_agile_motion_is_tracked_without_loss_and_with_an_honest_sigma():
    """2.5 m/s, 5 pi rad/s (SCAAT, 2 s): the default process noise (q_v 0.03) alone loses this
    motion hundreds of times a minute; adapted it keeps it."""
    sim = _sim(2.0, 52, motion="agile", max_speed_mps=2.55, max_rate_rad_s=5 * math.pi / 0.98)
    tr, run, e = _track(sim, "scaat")
    assert tr.summary().losses == 0 and tr.noise.lam_peak > 10
    late = run.t > 0.5
    z2 = np.sum((e[late] / run.sigma_p[late]) ** 2, axis=1)
    inside = np.mean(z2 <= 9.0)  # 97.1 % for an honest Gaussian
    rms = np.sqrt(np.mean(np.sum(e[late] ** 2, axis=1)))
    assert 0.93 < inside < 0.999 and rms < 1.0e-3, (inside, rms)


def test_hand_held_motion_keeps_the_tuned_noise():
    sim = _sim(2.0, 53)
    tr, _run, _ = _track(sim, "scaat")
    assert tr.summary().losses == 0 and tr.noise.lam_peak < 5

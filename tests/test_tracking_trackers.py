"""System tests of the SCAAT and iSAM2 trackers on small synthetic streams (truth -> noise ->
track -> compare), at the shipped process noise (q_v 0.03, q_omega 0.05) for a moving head.
Thresholds: docs/tracking.md measures 0.45-0.48 mm / 0.0156-0.0164 deg RMS over 60 s streams
(seeds 1-6) and maxima of 1.2-1.3 mm / 0.045 deg; these 2.5-3 s windows measure 0.43-0.50 mm /
0.015-0.017 deg; the bounds are ~20 % above the documented RMS and the maxima, so a change that
costs accuracy fails."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from hiball_graph.geometry import so3_exp
from hiball_graph.simulate.trajectory import TrajectoryOptions, simulate_trajectory
from hiball_graph.tracking.common import LedMap, iter_sightings
from hiball_graph.tracking.evaluate import TruthTrajectory, error_stats, pose_errors
from hiball_graph.tracking.isam2 import Isam2Options, Isam2Tracker
from hiball_graph.tracking.runner import run_tracker
from hiball_graph.tracking.scaat import ScaatOptions, ScaatTracker, scaat_A, scaat_Q


@functools.cache
def _sim(duration: float, seed: int, stationary: bool = False, occlusion=None):
    return simulate_trajectory(
        TrajectoryOptions(
            duration_s=duration, seed=seed, stationary=stationary, occlusion=occlusion
        )
    )


def _track(sim, tracker):
    s = sim.stream
    run = run_tracker(tracker, iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma))
    R, p, v, _ = sim.truth_samples()
    ep, er = pose_errors(TruthTrajectory(sim.truth_t, R, p, v), run.t, run.R, run.p)
    return run, ep, er


def _make(method, sim, initial_pose=None, **kw):
    leds = LedMap(sim.reference_map, sim.reference_sigma)
    if method == "scaat":
        return ScaatTracker(sim.head_model, leds, ScaatOptions(**kw), initial_pose)
    return Isam2Tracker(sim.head_model, leds, Isam2Options(**kw), initial_pose)


STILL = {"q_v": 1e-2, "q_omega": 1e-2}
MOVING: dict = {}  # the shipped defaults
RMS_POS_MM, RMS_ROT_DEG = 0.55, 0.019  # documented 0.45-0.48 mm, 0.0156-0.0164 deg, + ~20 %
MAX_POS_MM, MAX_ROT_DEG = 1.6, 0.055  # documented maxima 1.2-1.3 mm, 0.045 deg, + ~20 %


def test_scaat_A_Q():
    A = scaat_A(0.01)
    x = np.arange(12.0)
    y = A @ x
    assert np.allclose(y[0:3], x[0:3] + 0.01 * x[3:6]) and np.allclose(
        y[6:9], x[6:9] + 0.01 * x[9:12]
    )
    Q = scaat_Q(0.01, 2.0, 3.0)
    assert np.isclose(Q[0, 0], 2.0 * 0.01**3 / 3) and np.isclose(Q[9, 9], 3.0 * 0.01)
    assert np.all(np.linalg.eigvalsh(Q) > 0)


@pytest.mark.parametrize("method", ["scaat", "isam2"])
def test_stationary_head_converges_to_truth(method):
    sim = _sim(2.0, 12, stationary=True)
    run, ep, er = _track(sim, _make(method, sim, **STILL))
    late = run.t > 1.0
    st = error_stats(ep[late], er[late])
    # ~2,000 sightings averaged: a few tenths of a mm (rotation and translation are strongly
    # correlated for narrow views), and the reported sigma has the size of the error.
    assert st.rms_pos_mm < 0.4 and st.rms_rot_deg < 0.015, st
    sig = np.sqrt(np.mean(np.sum(run.sigma_p[late] ** 2, axis=1))) * 1e3
    assert 0.4 < st.rms_pos_mm / sig < 2.5, (st, sig)
    assert np.mean(ep[late]) < np.mean(ep[run.t < 0.1])  # it converges


@pytest.mark.parametrize("method", ["scaat", "isam2"])
def test_moving_head_tracked_within_noise(method):
    sim = _sim(3.0, 13)
    run, ep, er = _track(sim, _make(method, sim, **MOVING))
    late = run.t > 0.5
    st = error_stats(ep[late], er[late])
    assert st.rms_pos_mm < RMS_POS_MM and st.rms_rot_deg < RMS_ROT_DEG, st
    assert st.max_pos_mm < MAX_POS_MM and st.max_rot_deg < MAX_ROT_DEG, st
    # the reported sigma is the right size: RMS error within 0.8-1.25x the mean reported sigma
    # (measured 0.96 for both: ~1,250 estimates, a few dozen correlation times)
    sig = np.sqrt(np.mean(np.sum(run.sigma_p[late] ** 2, axis=1))) * 1e3
    assert 0.8 < st.rms_pos_mm / sig < 1.25, (st, sig)


@pytest.mark.parametrize("method", ["scaat", "isam2"])
def test_occlusion_is_recovered(method):
    sim = _sim(2.5, 14, occlusion=(1.0, 0.5))
    tracker = _make(method, sim, **MOVING)
    run, ep, er = _track(sim, tracker)
    assert tracker.summary().initializations == 2
    after = run.t > 1.5 + 0.5
    assert after.sum() > 50
    st = error_stats(ep[after], er[after])
    assert st.rms_pos_mm < RMS_POS_MM and st.rms_rot_deg < RMS_ROT_DEG, st


@pytest.mark.parametrize("method", ["scaat", "isam2"])
def test_wrong_initial_guess_is_detected_and_reinitialized(method):
    sim = _sim(1.5, 15)
    R, p, _, _ = sim.truth_samples()
    wrong = (R[0] @ so3_exp(np.array([0.0, 0.0, 0.05])), p[0] + np.array([0.05, -0.03, 0.0]))
    tracker = _make(method, sim, initial_pose=wrong, **MOVING)
    run, ep, er = _track(sim, tracker)
    summ = tracker.summary()
    assert summ.initializations == 2 and summ.gated >= 40
    late = run.t > 0.7
    st = error_stats(ep[late], er[late])
    assert st.rms_pos_mm < 1.2 * RMS_POS_MM and st.rms_rot_deg < 1.2 * RMS_ROT_DEG, st


def test_isam2_at_least_as_accurate_as_scaat_on_the_same_stream():
    sim = _sim(3.0, 13)
    res = {}
    for method in ("scaat", "isam2"):
        run, ep, er = _track(sim, _make(method, sim, **MOVING))
        res[method] = error_stats(ep[run.t > 0.5], er[run.t > 0.5])
    # same model and noise: the two are the same estimator up to ~±0.15 % in RMS seed to seed
    # (docs/tracking.md: which tail sightings each gate drops); 0.5 % slack for this short
    # window and the different sampling of the estimates (measured: iSAM2 0.1 % below)
    assert res["isam2"].rms_pos_mm <= 1.005 * res["scaat"].rms_pos_mm
    assert res["isam2"].rms_rot_deg <= 1.005 * res["scaat"].rms_rot_deg


def test_scaat_autocalibration_moves_seen_leds_toward_truth():
    sim = _sim(2.0, 16, stationary=True)
    leds = LedMap(
        sim.leds_true + np.random.default_rng(0).normal(0, 1e-3, sim.leds_true.shape),
        np.full(sim.leds_true.shape, 1e-3),
    )
    tr = ScaatTracker(sim.head_model, leds, ScaatOptions(autocalibrate=True, **STILL))
    s = sim.stream
    run_tracker(tr, iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma))
    ref = tr.refined_map()
    seen = np.unique(s.led_id)
    assert tr.summary().leds_calibrated == len(seen)
    assert np.all(ref.sigma[seen, 0] < 1e-3)  # every seen LED's uncertainty shrank

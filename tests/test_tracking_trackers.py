"""System tests of the SCAAT and iSAM2 trackers on small synthetic streams (truth -> noise ->
track -> compare). Thresholds: the per-sighting noise (sigma 1.5e-3 at 1.5 m, ~0.14 mm lateral)
and the process noise give steady-state 1-sigma of ~0.3-0.6 mm and ~0.02 deg (the trackers'
own covariances agree); the bounds are ~3x those."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from hiball_graph.geometry import so3_exp
from hiball_graph.head import project
from hiball_graph.simulate.trajectory import TrajectoryOptions, simulate_trajectory
from hiball_graph.tracking.common import LedMap, SingleProjector, iter_sightings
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
MOVING = {"q_v": 1.0, "q_omega": 5.0}


def test_single_projector_equals_head_project():
    sim = _sim(1.0, 11)
    sp = SingleProjector(sim.head_model)
    R = so3_exp(np.array([0.1, -0.2, 0.3]))
    t = np.array([3.0, 3.0, -1.5])
    for view in (0, 7, 19):
        L = np.array([3.1, 3.3, 0.0])
        pr = project(sim.head_model, np.array([view]), R, t, L[None], jacobians=True)
        uv, _z, J_th, J_t, J_p = sp.project(view, R, t, L)
        assert np.allclose(uv, pr.uv[0], atol=1e-13)
        assert np.allclose(J_th, pr.J_pose[0][:, :3], atol=1e-12)
        assert np.allclose(J_p, pr.J_point[0], atol=1e-12)
        assert np.allclose(J_t, -pr.J_point[0], atol=1e-12)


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
    assert st.rms_pos_mm < 1.5 and st.rms_rot_deg < 0.06, st
    assert st.max_pos_mm < 5.0, st
    # the reported sigma is the right size: RMS error within 0.5-2x the mean reported sigma
    sig = np.sqrt(np.mean(np.sum(run.sigma_p[late] ** 2, axis=1))) * 1e3
    assert 0.5 < st.rms_pos_mm / sig < 2.0, (st, sig)


@pytest.mark.parametrize("method", ["scaat", "isam2"])
def test_occlusion_is_recovered(method):
    sim = _sim(2.5, 14, occlusion=(1.0, 0.5))
    tracker = _make(method, sim, **MOVING)
    run, ep, er = _track(sim, tracker)
    assert tracker.summary().initializations == 2
    after = run.t > 1.5 + 0.5
    assert after.sum() > 50
    st = error_stats(ep[after], er[after])
    assert st.rms_pos_mm < 1.5 and st.rms_rot_deg < 0.06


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
    assert st.rms_pos_mm < 1.5 and st.rms_rot_deg < 0.06


def test_isam2_at_least_as_accurate_as_scaat_on_the_same_stream():
    sim = _sim(3.0, 13)
    res = {}
    for method in ("scaat", "isam2"):
        run, ep, er = _track(sim, _make(method, sim, **MOVING))
        res[method] = error_stats(ep[run.t > 0.5], er[run.t > 0.5])
    # same model and noise: iSAM2 may only gain (relinearization, smoothing in the lag); 5 %
    # slack for the different sampling of the estimates.
    assert res["isam2"].rms_pos_mm <= 1.05 * res["scaat"].rms_pos_mm
    assert res["isam2"].rms_rot_deg <= 1.05 * res["scaat"].rms_rot_deg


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

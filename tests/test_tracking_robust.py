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


def _track_opts(sim, **opts):
    s = sim.stream
    tr = make_tracker(
        "isam2", sim.head_model, LedMap(sim.reference_map, sim.reference_sigma), **opts
    )
    run = run_tracker(tr, iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma), total=len(s))
    R, p, v, _ = sim.truth_samples()
    _, pt = TruthTrajectory(sim.truth_t, R, p, v).at(run.t)
    return tr, run, run.p - pt


def test_constant_acceleration_model_beats_constant_velocity_on_agile_motion():
    """iSAM2 ``motion_model="ca"`` (white jerk) against the default constant velocity on the
    same 2 s agile stream: no loss, an honest sigma, and a smaller error (measured on this
    stream 0.6 vs 0.8 mm; the constant-velocity model lags the acceleration)."""
    sim = _sim(2.0, 52, motion="agile", max_speed_mps=2.55, max_rate_rad_s=5 * math.pi / 0.98)
    rms = {}
    for model in ("cv", "ca"):
        tr, run, e = _track_opts(sim, motion_model=model)
        late = run.t > 0.5
        rms[model] = np.sqrt(np.mean(np.sum(e[late] ** 2, axis=1)))
        if model == "ca":
            # ~13 states of (X, V, A), 4 ms apart, over the 0.05 s lag: A(i) in the window
            assert tr.summary().losses == 0 and 36 <= tr.window_variables() <= 42
            z2 = np.sum((e[late] / run.sigma_p[late]) ** 2, axis=1)
            assert 0.93 < np.mean(z2 <= 9.0) < 0.999, np.mean(z2 <= 9.0)
    assert rms["ca"] < 0.85 * rms["cv"], rms


def _agile(duration: float, seed: int):
    return _sim(
        duration, seed, motion="agile", max_speed_mps=2.55, max_rate_rad_s=5 * math.pi / 0.98
    )


def test_constant_acceleration_runs_on_cholesky_without_failure():
    """iSAM2 "ca" holds A(i) in 4 ms states (8 sightings) and factors them by Cholesky; every
    start is determinate (at 2 ms states Cholesky failed after every start, measured)."""
    from hiball_graph.tracking.isam2 import Isam2Tracker

    sim = _sim(0.5, 3, reflections=0.03, reflections_first_burst=2)
    tr, _run, _ = _track_opts(sim, motion_model="ca")
    assert isinstance(tr, Isam2Tracker) and tr.ca and tr.sightings_per_state == 8
    params = tr.smoother.getISAM2().params()
    assert "CHOLESKY" in str(params.getFactorization()).upper()
    summ = tr.summary()
    assert summ.gtsam_failures == 0 and summ.initializations == 1 and summ.losses == 0
    assert summ.states >= (len(sim.stream) - 60) // 8 - 10  # one state per 8 accepted


def test_constant_acceleration_sigma_is_honest_on_agile_motion():
    """Tuning seed 2 (3 s agile, iSAM2 "ca"): 95-99.5 % of the errors inside the 3-sigma
    ellipsoid, the issue's band (measured 97.1 %; with the 0.25 s half-life of the shared
    adaptation 95.4 % here and 92.8 % over 30 s), no loss, RMS under 0.7 mm (measured 0.59)."""
    sim = _agile(3.0, 2)
    tr, run, e = _track_opts(sim, motion_model="ca")
    late = run.t > 0.5
    z2 = np.sum((e[late] / run.sigma_p[late]) ** 2, axis=1)
    rms = np.sqrt(np.mean(np.sum(e[late] ** 2, axis=1)))
    assert tr.summary().losses == 0
    assert 0.95 <= np.mean(z2 <= 9.0) <= 0.995 and rms < 0.7e-3, (np.mean(z2 <= 9.0), rms)


def test_constant_acceleration_scales_translation_noise_by_the_root_of_lam():
    """Under "ca" the tracker scales its rotation densities by lam and its translation ones
    by sqrt(lam) (``lam_power_v`` 0.5), in the motion factor and in the gate alike; under
    "cv" both by lam."""
    from hiball_graph.tracking.isam2 import Isam2Options, Isam2Tracker

    sim = _sim(0.4, 51)
    leds = LedMap(sim.reference_map, sim.reference_sigma)
    ca = Isam2Tracker(sim.head_model, leds, Isam2Options(motion_model="ca"))
    cv = Isam2Tracker(sim.head_model, leds, Isam2Options(motion_model="cv"))
    for tr in (ca, cv):
        tr.noise.lam = 16.0
    np.testing.assert_allclose(ca._q_scaled(), [5.0 * 16] * 3 + [10.0 * 4] * 3)
    np.testing.assert_allclose(cv._q_scaled(), [0.05 * 16] * 3 + [0.03 * 16] * 3)
    np.testing.assert_allclose(np.diag(ca._q_gate()), [10.0 * 4] * 3 + [5.0 * 16] * 3)
    with pytest.raises(ValueError, match="lam_power_v"):
        Isam2Options(lam_power_v=1.5)


def test_root_lam_translation_noise_beats_the_shared_factor_on_agile_motion():
    """Tuning seed 2 (3 s agile): the "ca" defaults (q_jerk_omega 5, translation by sqrt(lam))
    against the previous ones (q_jerk_omega 30, both by lam): a smaller error, no loss, sigma
    still honest (measured 0.590 vs 0.622 mm, 97.0 vs 96.8 % inside 3 sigma)."""
    sim = _agile(3.0, 2)
    rms, inside = {}, {}
    for name, opts in (("now", {}), ("before", {"q_jerk_omega": 30.0, "lam_power_v": 1.0})):
        tr, run, e = _track_opts(sim, motion_model="ca", **opts)
        late = run.t > 0.5
        assert tr.summary().losses == 0
        rms[name] = np.sqrt(np.mean(np.sum(e[late] ** 2, axis=1)))
        inside[name] = np.mean(np.sum((e[late] / run.sigma_p[late]) ** 2, axis=1) <= 9.0)
    assert rms["now"] < 0.98 * rms["before"], rms
    assert 0.95 <= inside["now"] <= 0.995, inside


def test_constant_acceleration_adaptation_is_not_ratcheted_by_reflections():
    """3 % reflections (d2 1e4) among honest innovations (chi-square 2 dof) at 2,000/s for 3 s:
    the "ca" adaptation (1 s half-life, d2 capped at 30) keeps lam under 10 (measured 5.6);
    with the cap of the shared adaptation (100) the slow decay lets the outliers push lam to
    its maximum (measured 3000; the start-up streams showed lam ~2000 and an accepted
    reflection 3 sigma off)."""
    from dataclasses import replace

    from hiball_graph.tracking.adaptive import MotionNoise
    from hiball_graph.tracking.isam2 import default_adaptive

    rng = np.random.default_rng(7)
    n = 6000
    d2 = rng.chisquare(2, n)
    d2[rng.random(n) < 0.03] = 1e4
    peaks = {}
    for cap in (30.0, 100.0):
        noise = MotionNoise(replace(default_adaptive("ca"), cap_d2=cap))
        for k in range(n):
            noise.update(float(d2[k]), k / 2000.0)
        peaks[cap] = noise.lam_peak
    assert peaks[30.0] < 10 and peaks[100.0] > 100 * peaks[30.0], peaks


def test_a_start_is_declared_tracking_only_after_its_sigma_settled():
    """``confirm_after_s`` (0.1 s): the start-up check alone confirms after 32 tested sightings
    (16 ms), when the sigma is still ~1.5 times its settled value; the declared estimate is
    within 1 mm (tuning seeds 1-6: max 0.77 mm, 1.34 mm without the wait)."""
    sim = _sim(0.5, 2, reflections=0.03, reflections_first_burst=2)
    for wait in (0.0, 0.1):
        tr, run, e = _track_opts(sim, motion_model="ca", confirm_after_s=wait)
        st = run.status
        k = int(np.argmax(st == "tracking"))
        ev = [x for x in tr.events if x.kind in ("initialized", "confirmed")]
        assert [x.kind for x in ev] == ["initialized", "confirmed"]
        assert ev[1].t - ev[0].t >= wait - 0.02  # the start's state is at the burst's mean time
        if wait:
            assert np.linalg.norm(e[k]) < 1.0e-3, np.linalg.norm(e[k])
            assert np.linalg.norm(run.sigma_p[k]) < 0.8 * np.linalg.norm(run.sigma_p[0])


def test_constant_acceleration_adaptation_decays_fast_only_when_innovations_are_small():
    """From lam 1000, 0.5 s: innovations at half their expected size (d2 = chi-square / 2)
    bring lam down with the fast 0.2 s half-life (1000 / 2^2.5 = 177; measured 179), honest
    ones mostly with the slow 1 s one (707 if only slow; measured 486: the statistic's spread,
    0.16, puts it under its mean - 0.1 about a quarter of the time)."""
    from hiball_graph.tracking.adaptive import MotionNoise
    from hiball_graph.tracking.isam2 import default_adaptive

    rng = np.random.default_rng(8)
    d2 = rng.chisquare(2, 1000)
    out = {}
    for scale in (0.5, 1.0):
        noise = MotionNoise(default_adaptive("ca"))
        noise.lam = 1000.0
        for k in range(1000):  # 0.5 s at 2,000/s
            noise.update(float(d2[k] * scale), k / 2000.0)
        out[scale] = noise.lam
    assert out[0.5] < 200 and 400 < out[1.0] < 800, out


def test_a_lone_rejection_does_not_feed_the_adaptation():
    """With skip_isolated_rejections, one rejected sighting between accepted ones (a
    reflection) leaves lam alone; a run of rejections (a lag) raises it as before."""
    from hiball_graph.tracking.adaptive import AdaptiveOptions, MotionNoise

    o = AdaptiveOptions(cap_d2=30.0, skip_isolated_rejections=True)
    lone, plain = MotionNoise(o), MotionNoise(AdaptiveOptions(cap_d2=30.0))
    for k in range(400):  # one reflection (d2 = 500) every 10 sightings, the rest nominal
        d2, rej = (500.0, True) if k % 10 == 0 else (1.39, False)
        lone.update(d2, 1e-3 * k, rej)
        plain.update(d2, 1e-3 * k, rej)
    assert lone.lam_peak == 1.0 and plain.lam_peak > 1.0
    run = MotionNoise(o)
    for k in range(60):  # a lag: every sighting rejected
        run.update(500.0, 1e-3 * k, True)
    assert run.lam > 10.0

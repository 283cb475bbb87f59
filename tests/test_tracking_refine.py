"""LED health and re-estimation (docs/tracking.md: LED health): a moved LED is flagged by the
sequential test with its evidence, the others are not; with the map refinement on, only the
flagged or suspect LEDs become variables, are re-estimated and are put back into the map with
the change logged; off, the map is left alone."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from hiball_graph.simulate.trajectory import TrajectoryOptions, simulate_trajectory
from hiball_graph.tracking.common import LedMap, iter_sightings
from hiball_graph.tracking.isam2 import Isam2Options, Isam2Tracker
from hiball_graph.tracking.runner import run_tracker
from hiball_graph.tracking.scaat import ScaatOptions, ScaatTracker


@functools.cache
def _moved(duration: float, seed: int, n: int):
    return simulate_trajectory(
        TrajectoryOptions(duration_s=duration, seed=seed, moved_leds=n, moved_displacement_m=5e-3)
    )


def _run(tracker, sim):
    s = sim.stream
    return run_tracker(
        tracker, iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma), total=len(s), decisions=True
    )


def test_moved_leds_are_flagged_with_their_evidence_and_no_other():
    """5 LEDs moved 5 mm after the map was made, 4 s of hand-held motion (SCAAT: fast)."""
    sim = _moved(4.0, 35, 5)
    tr = ScaatTracker(sim.head_model, LedMap(sim.reference_map, sim.reference_sigma))
    run = _run(tr, sim)
    flagged = tr.health.first_flag_times()
    n_seen = np.bincount(sim.stream.led_id, minlength=len(sim.leds_true))
    moved = {int(j) for j in sim.moved_leds if n_seen[j] >= 5}  # 2 of the 5 on this seed
    assert len(moved) >= 2 and set(flagged) == moved  # all of them, and no other LED
    for j in moved:  # within a few sightings of the first one
        first = sim.stream.t[np.argmax(sim.stream.led_id == j)]
        assert flagged[j] - first < 1.0
    ev = [e for e in run.decisions.events if e.kind == "led_flagged"]
    assert {e.led_id for e in ev} == moved
    for e in ev:  # the evidence: the test over its threshold, most of its record rejected
        assert e.data["T"] > e.data["flag_chi2"] and e.data["record_rejected"] >= 3
        assert "consistent displacement" in e.cause
    # after the flag, its sightings are recorded as "LED flagged" and not used
    from hiball_graph.tracking.decisions import Reason

    r = run.decisions.reason[: run.decisions.n]
    led = run.decisions.led_id[: run.decisions.n]
    assert np.all(np.isin(led[r == Reason.LED_FLAGGED], list(moved)))
    c = tr.health.counts()
    j = min(moved)
    assert c["rejected"][j] >= 3 and c["tested"][j] >= c["rejected"][j]


def test_refine_reestimates_only_suspect_leds_and_logs_the_change():
    """One LED displaced 2 mm with a 2 mm map sigma (suspect: a variable from the start); the
    others (sigma 0.05 mm) stay fixed points: untouched, and the window stays small."""
    sim = simulate_trajectory(TrajectoryOptions(duration_s=3.0, seed=31))
    s = sim.stream
    ids, counts = np.unique(s.led_id, return_counts=True)
    j = int(ids[np.argmax(counts)])  # the most sighted LED (48 sightings)
    pos, sig = sim.reference_map.copy(), sim.reference_sigma.copy()
    pos[j] += np.array([0.002, 0.0, 0.0])
    sig[j] = 0.002
    for method in ("isam2", "scaat"):
        if method == "isam2":
            tr = Isam2Tracker(sim.head_model, LedMap(pos, sig), Isam2Options(refine_map=True))
        else:
            tr = ScaatTracker(sim.head_model, LedMap(pos, sig), ScaatOptions(autocalibrate=True))
        run = _run(tr, sim)
        summ = tr.summary()
        assert summ.usable and summ.initializations == 1
        e0 = np.linalg.norm(pos[j] - sim.leds_true[j])
        e1 = np.linalg.norm(tr.leds[j] - sim.leds_true[j])
        # 2.0 -> ~1.1-1.4 mm: the across-ray components are observed, the depth only by the
        # parallax of a 3 s motion; a bound well clear of no change
        assert e1 < 0.8 * e0, (method, e0, e1)
        mine = [c for c in tr.map_changes if c.led_id == j]
        assert len(mine) == 1 and mine[0].n_sightings > 10, method
        assert np.allclose(mine[0].before, pos[j]) and np.allclose(mine[0].after, tr.leds[j])
        assert np.all(mine[0].sigma < 0.002)  # its uncertainty shrank
        others = np.setdiff1d(np.arange(len(pos)), [j])
        assert np.array_equal(tr.leds[others], pos[others])  # fixed points
        ref = tr.refined_map()
        assert np.allclose(ref.positions[j], tr.leds[j]) and ref.sigma[j, 0] < 0.002
        if method == "isam2":  # a few LED variables at most, whatever the stream
            assert summ.max_window_variables <= 2 * (0.05 * 2000 / 4 + 2) + 3
            # its change counts every sighting of it the smoother used (here at the stream's
            # end: its depth, seen over 3 s, is not yet within the rule)
            from hiball_graph.tracking.decisions import Reason

            dec = run.decisions
            n = dec.n
            used = (dec.led_id[:n] == j) & (dec.reason[:n] == Reason.ACCEPTED)
            t_used = s.t[:n][used]
            c = mine[0]
            assert c.n_sightings == np.sum(t_used <= c.t + 1e-9) > 10


def test_refine_map_is_off_by_default_and_leaves_the_map_alone():
    sim = simulate_trajectory(TrajectoryOptions(duration_s=1.0, seed=32))
    s = sim.stream
    leds = LedMap(sim.reference_map, sim.reference_sigma)
    tr = Isam2Tracker(sim.head_model, leds, Isam2Options())
    run_tracker(tr, iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma), total=len(s))
    assert tr.map_changes == [] and np.array_equal(tr.leds, sim.reference_map)
    # fixed map: the window holds only poses and twists, at most lag * states/s * 2 + slack
    assert 0 < tr.summary().max_window_variables <= 2 * (0.05 * 2000 / 4 + 2)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["isam2", "scaat"])
def test_moved_leds_are_reestimated_to_their_new_place(method):
    """20 LEDs moved 5 mm, 60 s: each flagged, re-estimated, within 0.5 mm of its new place, no
    other LED moved. Measured on this seed: SCAAT 0.34 mm max (0.56 mm with its earlier
    refinement, each LED updated alone: ``joint_leds=0``). The refined sigma is honest: the
    mean over the 20 LEDs of sum_k (e_k / sigma_k)^2 is 3 +- 0.55 for an honest Gaussian
    (measured 3.6; 6.9 with ``joint_leds=0``, whose sigma is too small); the bound 5 leaves
    room for the heavier tail of the real errors."""
    sim = _moved(60.0, 34, 20)
    leds = LedMap(sim.reference_map, sim.reference_sigma)
    if method == "isam2":
        tr = Isam2Tracker(sim.head_model, leds, Isam2Options(refine_map=True))
    else:
        tr = ScaatTracker(sim.head_model, leds, ScaatOptions(autocalibrate=True))
    run = _run(tr, sim)
    moved = sim.moved_leds
    assert set(tr.health.first_flag_times()) == set(moved.tolist())
    ref = tr.refined_map()
    err = np.linalg.norm(ref.positions[moved] - sim.leds_true[moved], axis=1)
    assert err.max() < 0.5e-3, err
    if method == "scaat":
        z2 = np.sum(((ref.positions[moved] - sim.leds_true[moved]) / ref.sigma[moved]) ** 2, 1)
        assert z2.mean() < 5.0, z2
    others = np.setdiff1d(np.arange(len(sim.leds_true)), moved)
    assert np.array_equal(tr.leds[others], sim.reference_map[others])
    if method == "isam2":  # each LED put back only once its pass was over (2 s unseen)
        from hiball_graph.tracking.decisions import Reason

        dec = run.decisions
        n = dec.n
        t = sim.stream.t[:n]
        flags = tr.health.first_flag_times()
        first = {}
        for c in tr.map_changes:
            first.setdefault(c.led_id, c)
        back = [c for c in first.values() if c.kind == "reestimated"]
        assert len(back) >= 15
        for c in back:
            mine = (dec.led_id[:n] == c.led_id) & (dec.reason[:n] == Reason.ACCEPTED)
            used = t[mine & (t > flags[c.led_id]) & (t <= c.t)]  # under re-estimation
            assert c.t - used.max() >= tr.options.pass_gap_s - 0.01
            assert c.n_sightings == len(used)


def _dense_step(tr, s, joint):
    """One SCAAT step on the full joint state [pose (12, internal order), joint LEDs (3 each)],
    written densely: P <- A P A^T + lam Q (A the identity on the LEDs), K = P H^T S^-1 with H
    non-zero on the pose and, for a joint LED, -d h / d p_W on its columns."""
    from hiball_graph.kernels import project_one, quat_exp_mul

    n = 12 + 3 * len(joint)
    dt = s.t - tr.t
    A = np.eye(n)
    A[0:6, 6:12] += dt * np.eye(6)
    qd = np.array([tr.options.q_v] * 3 + [tr.options.q_omega] * 3)
    Q = np.zeros((n, n))
    i6 = np.arange(6)
    Q[i6, i6] = dt**3 / 3 * qd
    Q[i6, i6 + 6] = Q[i6 + 6, i6] = dt**2 / 2 * qd
    Q[i6 + 6, i6 + 6] = dt * qd
    P = A @ tr.P @ A.T + tr.noise.lam * Q
    x = np.array(tr._x) @ A[0:12, 0:12].T
    q = quat_exp_mul(tr._q, *x[3:6])
    x[3:6] = 0.0
    d = np.concatenate([tr.leds[j] for j in joint]) if joint else np.zeros(0)
    led = tr.leds[s.led_id] if s.led_id not in joint else d[3 * joint.index(s.led_id) :][:3]
    uv, _depth, Hl = project_one(tr.views, s.view, q, x.tolist(), led.tolist())
    H = np.zeros((2, n))
    H[:, 0:6] = np.array(Hl).reshape(2, 6)
    if s.led_id in joint:
        c = 12 + 3 * joint.index(s.led_id)
        H[:, c : c + 3] = -H[:, 0:3]
    S = H @ P @ H.T + np.eye(2) * s.sigma**2
    K = P @ H.T @ np.linalg.inv(S)
    dz = np.array([s.u, s.v]) - np.array(uv)
    xa = np.concatenate([x, d]) + K @ dz
    return xa, P - K @ S @ K.T, quat_exp_mul(q, *xa[3:6])


def test_scaat_joint_leds_update_as_one_kalman_filter_with_the_pose():
    """With the refinement on, SCAAT holds the LEDs under re-estimation in its state with their
    correlation with the pose: each step (a sighting of such an LED or of a fixed one) equals a
    dense Kalman step on the joint state, and a fixed LED's sighting moves the joint LEDs
    through that correlation."""
    sim = simulate_trajectory(TrajectoryOptions(duration_s=1.0, seed=31))
    s = sim.stream
    ids, counts = np.unique(s.led_id, return_counts=True)
    suspects = [int(j) for j in ids[np.argsort(counts)[-3:]]]  # the 3 most sighted LEDs
    pos, sig = sim.reference_map.copy(), sim.reference_sigma.copy()
    pos[suspects] += 0.001
    sig[suspects] = 0.002
    tr = ScaatTracker(sim.head_model, LedMap(pos, sig), ScaatOptions(autocalibrate=True))
    checked = {"joint": 0, "fixed": 0}
    from hiball_graph.tracking.decisions import Reason

    for sg in iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma):
        joint = list(tr._joint)
        ready = tr.ok and tr.t > -np.inf and sg.t > tr.t and joint
        kind = "joint" if sg.led_id in joint else "fixed"
        if ready and checked[kind] < 20 and tr.noise.lam == 1.0:
            xa, P, q = _dense_step(tr, sg, joint)
            before = tr.leds[joint].copy()
            tr.process(sg)
            if tr.last_reason == Reason.ACCEPTED and list(tr._joint) == joint:
                checked[kind] += 1
                np.testing.assert_allclose(tr.P, P, rtol=1e-6, atol=1e-15)
                x = np.array(tr._x)
                np.testing.assert_allclose(
                    x[[0, 1, 2, 6, 7, 8, 9, 10, 11]], xa[[0, 1, 2, 6, 7, 8, 9, 10, 11]], atol=1e-9
                )
                np.testing.assert_allclose(tr._q, q, atol=1e-9)
                np.testing.assert_allclose(tr.leds[joint].reshape(-1), xa[12:], atol=1e-12)
                if kind == "fixed":  # the correlation moved the joint LEDs
                    assert np.abs(tr.leds[joint] - before).max() > 0
            continue
        tr.process(sg)
    assert checked == {"joint": 20, "fixed": 20}, checked


def test_isam2_refinement_puts_an_led_back_only_once_its_pass_is_over():
    """The 0.15 mm rule of the iSAM2 refinement is checked at the end of an LED's pass of
    sightings (not sighted for ``pass_gap_s``), as SCAAT checks it when its joint LED leaves
    the state: an LED whose sigma crossed the threshold as it left the window, sighted again
    within the pass, keeps being re-estimated; its change counts every sighting of the pass."""
    from hiball_graph.tracking.refinement import MapRefinement

    pos = np.zeros((3, 3))
    pos[:, 2] = 1.0
    sig = np.full((3, 3), 5e-5)
    ref = MapRefinement(pos, pos.tolist(), sig, pass_gap_s=0.5)
    ref.activate(1, 0.0)
    assert ref.cov[1, 0, 0] == pytest.approx(0.01**2)  # its prior released
    small = np.eye(3) * 1e-4**2  # 0.1 mm: under the 0.15 mm rule
    after = np.array([0.0, 0.005, 1.0])
    ref.window[1] = [1.00, 12]  # 12 sightings in the window, the last at 1.00 s
    ref.apply({1: (after, small)}, 1.06)  # it left the window (0.05 s lag)
    assert np.allclose(pos[1], after) and ref.active[1][2] == 12
    assert ref.due(1.06) == [] and ref.due(1.49) == []  # the pass may go on: not yet
    ref.window[1] = [1.30, 3]  # sighted again at 1.30 s: the same pass
    assert ref.due(1.9) == []  # in the window: never put back from there
    after2 = after + 1e-5
    ref.apply({1: (after2, small * 0.8)}, 1.36)
    assert ref.due(1.79) == []  # 0.49 s after its last sighting
    (c,) = ref.due(1.81)
    assert c.led_id == 1 and c.n_sightings == 15 and c.kind == "reestimated"
    assert np.allclose(c.after, after2) and np.allclose(c.before, [0.0, 0.0, 1.0])
    assert 1 not in ref.active and ref.leds_refined == 1
    # at the end of the stream the pass is over: the rule is checked at once, and an LED
    # that does not meet it is reported unfinished
    ref.activate(2, 2.0)
    ref.window[2] = [2.5, 11]
    ref.apply({2: (pos[2] + 1e-3, small)}, 2.56)
    ref.activate(0, 2.0)
    ref.window[0] = [2.5, 20]
    ref.apply({0: (pos[0] + 1e-3, np.eye(3) * 3e-4**2)}, 2.56)  # 0.3 mm: over the rule
    assert ref.due(2.6) == []
    (c2,) = ref.due(2.6, final=True)
    assert c2.led_id == 2 and c2.n_sightings == 11
    (u,) = ref.unfinished(2.6)
    assert u.led_id == 0 and u.kind == "unfinished" and u.sigma.max() == pytest.approx(3e-4)
    # with pass_gap_s 0 the rule is checked as soon as the LED is out of the window
    ref0 = MapRefinement(pos.copy(), pos.tolist(), sig.copy(), pass_gap_s=0.0)
    ref0.activate(1, 0.0)
    ref0.window[1] = [1.00, 12]
    ref0.apply({1: (after, small)}, 1.06)
    assert len(ref0.due(1.06)) == 1

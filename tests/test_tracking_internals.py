"""Unit tests of the trackers' fast paths: SCAAT's scalar projection and quaternion update, the
runner's preallocated records, the chunked sighting iterator."""

from __future__ import annotations

import numpy as np

from hiball_graph.geometry import quat_from_rotation, rotation_from_quat, so3_exp
from hiball_graph.head import nominal_head, project
from hiball_graph.tracking.common import (
    Sighting,
    ViewConstants,
    iter_sightings,
    project_one,
    quat_exp_mul,
)
from hiball_graph.tracking.runner import run_tracker

MODEL = nominal_head()


def test_scaat_scalar_projection_equals_headproject_one():
    rng = np.random.default_rng(3)
    vc = ViewConstants(MODEL)
    for view in (0, 3, 7, 19, 25):
        R = so3_exp(rng.normal(0, 0.3, 3))
        t = np.array([3.0, 3.0, -1.5]) + rng.normal(0, 0.1, 3)
        # an LED on the view's axis, 1.5 m away, slightly off-centre
        ax = R @ MODEL.view_rotations[view].T @ np.array([0.01, -0.02, 1.0])
        L = R @ MODEL.view_centres[view] + t + 1.5 * ax / np.linalg.norm(ax)
        q = tuple(quat_from_rotation(R).tolist())
        uv, depth, H = project_one(vc, view, q, [*t.tolist()] + [0.0] * 9, L.tolist())
        pr = project(MODEL, np.array([view]), R, t, L[None], jacobians=True)
        assert depth > 0 and np.allclose(uv, pr.uv[0], rtol=0, atol=1e-12)
        H = np.array(H).reshape(2, 6)
        assert np.allclose(H[:, 0:3], -pr.J_point[0], rtol=0, atol=1e-10)  # d/d p (W)
        assert np.allclose(H[:, 3:6], pr.J_pose[0][:, :3], rtol=0, atol=1e-10)  # d/d dtheta


def test_scaat_scalar_projection_behind_the_lens_is_flagged():
    vc = ViewConstants(MODEL)
    uv, depth, H = project_one(vc, 0, (1.0, 0.0, 0.0, 0.0), [0.0] * 12, [0.0, 0.0, -1.0])
    assert depth <= 0 and np.all(np.isnan(uv)) and not any(H)


def test_quaternion_increment_matches_rotation_exp():
    rng = np.random.default_rng(4)
    R = so3_exp(rng.normal(0, 1.0, 3))
    q = tuple(quat_from_rotation(R).tolist())
    for th in (np.array([1e-9, -2e-9, 0.0]), np.array([1e-3, 2e-3, -5e-4]), np.array([0.3, -1, 2])):
        q2 = quat_exp_mul(q, *th.tolist())
        assert abs(np.linalg.norm(q2) - 1) < 1e-15
        assert np.allclose(rotation_from_quat(np.array(q2)), R @ so3_exp(th), atol=1e-14)


def test_iter_sightings_chunks_give_the_same_rows():
    n = 10
    rows = list(
        iter_sightings(
            np.arange(n) * 0.1,
            np.arange(n),
            np.arange(n) % 26,
            np.ones((n, 2)) * 0.5,
            np.full(n, 1e-3),
            chunk=3,
        )
    )
    assert len(rows) == n and rows[7] == Sighting(0.7000000000000001, 7, 7, 0.5, 0.5, 1e-3)


class _Echo:
    """Tracker stub: an estimate every other sighting."""

    last_innovation = (0.0, 0.0)
    last_d2 = 0.0

    def process(self, s):
        from hiball_graph.tracking.common import PoseEstimate

        if s.led_id % 2:
            return None
        z = np.zeros(3)
        return PoseEstimate(s.t, np.eye(3), z + s.t, z, z, z, z, "tracking")


def test_runner_records_grow_past_an_underestimated_total():
    n = 9000
    it = iter_sightings(
        np.arange(n) * 1e-3, np.arange(n), np.zeros(n, int), np.zeros((n, 2)), np.full(n, 1e-3)
    )
    run = run_tracker(_Echo(), it, total=100, memory_every=1000)
    assert len(run.latency_s) == n and len(run.t) == n // 2
    assert np.array_equal(run.p[:, 0], run.t) and np.all(run.status == "tracking")
    assert np.all(np.isfinite(run.latency_s)) and run.memory_at[-1] == n


def test_isam2_second_gate_test_keeps_outliers_out():
    """Gross outliers (0.05 = ~30 sigma on u) are gated and stay out at their second test,
    while valid tail sightings gated at their first test may come back."""
    from hiball_graph.simulate.trajectory import TrajectoryOptions, simulate_trajectory
    from hiball_graph.tracking.common import LedMap
    from hiball_graph.tracking.isam2 import Isam2Tracker

    sim = simulate_trajectory(TrajectoryOptions(duration_s=1.5, seed=41))
    s = sim.stream
    uv = s.uv.copy()
    rng = np.random.default_rng(5)
    bad = rng.choice(np.arange(200, len(s)), 30, replace=False)  # after initialization
    uv[bad, 0] += 0.05
    tr = Isam2Tracker(sim.head_model, LedMap(sim.reference_map, sim.reference_sigma))
    back = []
    orig = tr._regate

    def spy(*a):
        n = len(tr.late)
        orig(*a)
        for late in tr.late[n:]:
            back.extend(x.t for x in late[0])

    tr._regate = spy
    run_tracker(tr, iter_sightings(s.t, s.led_id, s.view, uv, s.sigma), total=len(s))
    summ = tr.summary()
    assert summ.gated >= len(bad) and summ.initializations == 1
    assert not set(back) & set(s.t[bad].tolist())  # no outlier came back
    assert summ.regated == len(back)


def test_isam2_late_update_uses_only_past_sightings_and_sequential_sync_on_refresh():
    """``late_update``: the sightings re-accepted at their second test join the smoother at
    once, before the state's estimate is reported, and all of them are older than that state
    (no future data). ``sequential_sync='covariance'``: the sequential gate restarts from the
    graph only when the joint marginal is refreshed (every state while settling, then every
    ``covariance_every``), and runs on its own in between."""
    from hiball_graph.simulate.trajectory import TrajectoryOptions, simulate_trajectory
    from hiball_graph.tracking.common import LedMap
    from hiball_graph.tracking.isam2 import Isam2Options, Isam2Tracker

    sim = simulate_trajectory(TrajectoryOptions(duration_s=1.5, seed=41))
    s = sim.stream
    uv = s.uv.copy()
    rng = np.random.default_rng(7)
    tail = rng.choice(np.arange(200, len(s)), 40, replace=False)
    uv[tail, 0] += 4.2 * s.sigma[tail]  # valid-looking tail sightings: some gated, some back
    opts = Isam2Options(
        sequential_gate=True, sequential_sync="covariance", late_update=True, settle_states=16
    )
    tr = Isam2Tracker(sim.head_model, LedMap(sim.reference_map, sim.reference_sigma), opts)
    used, restarts = [], []
    orig_late, orig_gs = tr._late_now, tr._gate_state

    def late_spy(j):
        used.append((tr.t_state, [x.t for late in tr.late for x in late[0]]))
        ok = orig_late(j)
        assert not tr.late
        return ok

    def gs_spy():
        restarts.append(tr._gf_sync)
        orig_gs()

    tr._late_now, tr._gate_state = late_spy, gs_spy
    run_tracker(tr, iter_sightings(s.t, s.led_id, s.view, uv, s.sigma), total=len(s))
    summ = tr.summary()
    assert summ.initializations == 1 and summ.regated > 0
    assert sum(len(ts) for _, ts in used) == summ.regated
    assert all(max(ts) <= t_state for t_state, ts in used)
    n_states = summ.states
    n_restart = sum(restarts)
    # settle_states at every state, then one in covariance_every (plus the start)
    assert 16 <= n_restart <= 16 + (n_states - 16) / 8 + 3 < n_states

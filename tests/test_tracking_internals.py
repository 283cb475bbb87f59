"""Unit tests of the trackers' fast paths: the scalar quaternion update, the runner's
preallocated records, the chunked sighting iterator, the iSAM2 second gate test (the scalar
projection is held to ``head.project`` in test_projection_paths.py)."""

from __future__ import annotations

import numpy as np

from hiball_graph.geometry import quat_from_rotation, rotation_from_quat, so3_exp
from hiball_graph.head import nominal_head
from hiball_graph.kernels import quat_exp_mul
from hiball_graph.tracking.common import Sighting, iter_sightings
from hiball_graph.tracking.runner import run_tracker

MODEL = nominal_head()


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
            back.extend(x[0].t for x in late[0])

    tr._regate = spy
    run_tracker(tr, iter_sightings(s.t, s.led_id, s.view, uv, s.sigma), total=len(s))
    summ = tr.summary()
    assert summ.gated >= len(bad) and summ.initializations == 1
    assert not set(back) & set(s.t[bad].tolist())  # no outlier came back
    assert summ.regated == len(back)

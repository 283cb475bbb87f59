"""Correction tables applied with the LED's distance in both trackers and their start-up: a head
whose tables depend strongly on distance (opposite offsets at 1 m and 3 m; at the ~1.5-2 m of a
hand-held stream the interpolated offset is about half of the first table's). Tracking with the
distance matches the accuracy without tables; ignoring the distance (the first table) is
several times worse (the mutation the test must catch)."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from hiball_graph.head import N_VIEWS, CorrectionTable, nominal_head
from hiball_graph.simulate.trajectory import TrajectoryOptions, simulate_trajectory
from hiball_graph.tracking.common import LedMap, iter_sightings
from hiball_graph.tracking.evaluate import TruthTrajectory, error_stats, pose_errors
from hiball_graph.tracking.pipeline import make_tracker
from hiball_graph.tracking.runner import run_tracker


def _tables(amplitude: float = 0.02, n: int = 9):
    g = np.linspace(-1, 1, n)
    U, V = np.meshgrid(g, g)  # [iv, iu]
    base_u = amplitude * np.sin(np.pi * U / 2) * np.cos(np.pi * V / 4)
    base_v = amplitude * np.cos(np.pi * U / 4) * np.sin(np.pi * V / 2)
    out = []
    for view in range(N_VIEWS):
        out.append(CorrectionTable(view, 1.0, base_u, base_v))
        out.append(CorrectionTable(view, 3.0, -base_u, -base_v))
    return tuple(out)


@functools.cache
def _sim():
    head = nominal_head().with_tables(_tables())
    return simulate_trajectory(TrajectoryOptions(duration_s=1.5, seed=44), head_model=head)


class _FirstTable:
    """The head with its tables applied without the distance (the first table): the mutation
    (with the trackers' scalar path patched the same way)."""

    def __init__(self, model) -> None:
        self._m = model

    def __getattr__(self, name):
        return getattr(self._m, name)

    def ideal_from_measured(self, views, uv, distance_m=None):
        return self._m.ideal_from_measured(views, uv, None)


def _rms(sim, model, method):
    s = sim.stream
    tr = make_tracker(method, model, LedMap(sim.reference_map, sim.reference_sigma))
    run = run_tracker(tr, iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma), total=len(s))
    R, p, v, _ = sim.truth_samples()
    ep, er = pose_errors(TruthTrajectory(sim.truth_t, R, p, v), run.t, run.R, run.p)
    late = run.t > 0.5
    return error_stats(ep[late], er[late]), tr.summary()


def test_scalar_tables_equal_the_head_model():
    from hiball_graph.kernels import TableConstants, ideal_one

    model = nominal_head().with_tables(_tables())
    tc = TableConstants(model)
    rng = np.random.default_rng(0)
    views = rng.integers(0, N_VIEWS, 200)
    uv = rng.uniform(-1.1, 1.1, (200, 2))
    dist = rng.uniform(0.5, 3.5, 200)  # inside and outside the calibrated 1-3 m
    ref = model.ideal_from_measured(views, uv, dist)
    got = np.array([ideal_one(tc, int(v), *p, d) for v, p, d in zip(views, uv, dist)])
    np.testing.assert_allclose(got, ref, atol=1e-15)


@pytest.mark.parametrize("method", ["scaat", "isam2"])
def test_tables_are_applied_at_the_led_distance(method, monkeypatch):
    sim = _sim()
    # the interpolated offset differs from the first table's by ~2-4 sigma of a sighting
    s = sim.stream
    d1 = sim.head_model.ideal_from_measured(s.view[:200], s.uv[:200], None) - s.uv[:200]
    assert np.median(np.abs(d1)) > 2 * np.median(s.sigma)
    st, summ = _rms(sim, sim.head_model, method)
    # as accurate as the stream without tables (tests/test_tracking_trackers.py bounds)
    assert summ.usable and summ.losses == 0
    assert st.rms_pos_mm < 0.55 and st.rms_rot_deg < 0.019, st
    if method == "isam2":
        return  # the same scalar path as SCAAT's (the mutation is checked there)
    from hiball_graph import kernels
    from hiball_graph.tracking import isam2, scaat

    first = lambda tc, view, u, v, d: kernels.ideal_one(tc, view, u, v, 0.0)  # noqa: E731
    monkeypatch.setattr(scaat, "ideal_one", first)
    monkeypatch.setattr(isam2, "ideal_one", first)
    bad, _ = _rms(sim, _FirstTable(sim.head_model), method)
    assert not (bad.rms_pos_mm < 2 * st.rms_pos_mm), (st, bad)  # the first table: much worse

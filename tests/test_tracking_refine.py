"""iSAM2 online map refinement (``Isam2Options(refine_map=True)``): LED variables with priors
from the map's sigma; every change is logged. A deliberately displaced LED (2 mm, flagged with a
2 mm sigma in the map) is pulled toward its true position during a 3 s hand-held stream."""

from __future__ import annotations

import numpy as np

from hiball_graph.simulate.trajectory import TrajectoryOptions, simulate_trajectory
from hiball_graph.tracking.common import LedMap, iter_sightings
from hiball_graph.tracking.isam2 import Isam2Options, Isam2Tracker
from hiball_graph.tracking.runner import run_tracker


def test_refine_map_pulls_a_displaced_led_toward_the_truth_and_logs_every_change():
    sim = simulate_trajectory(TrajectoryOptions(duration_s=3.0, seed=31))
    s = sim.stream
    ids, counts = np.unique(s.led_id, return_counts=True)
    j = int(ids[np.argmax(counts)])  # the most sighted LED
    pos, sig = sim.reference_map.copy(), sim.reference_sigma.copy()
    pos[j] += np.array([0.002, 0.0, 0.0])
    sig[j] = 0.002
    tr = Isam2Tracker(
        sim.head_model, LedMap(pos, sig), Isam2Options(q_v=0.03, q_omega=0.05, refine_map=True)
    )
    run_tracker(tr, iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma), total=len(s))
    summ = tr.summary()
    assert summ.usable and summ.gtsam_failures == 0 and summ.initializations == 1
    e0 = np.linalg.norm(pos[j] - sim.leds_true[j])
    e1 = np.linalg.norm(tr.leds[j] - sim.leds_true[j])
    # 2.0 -> 0.11 mm (the gate allows for the LED's 2 mm prior, so its sightings are used): the
    # across-ray components are observed, the depth by the parallax of a 3 s motion; a bound
    # well clear of no change
    assert e1 < 0.8 * e0, (e0, e1)
    mine = [c for c in tr.map_changes if c.led_id == j]
    assert len(mine) >= 2 and all(c.n_sightings > 0 for c in mine)
    assert np.allclose(sum(c.delta for c in mine), tr.leds[j] - pos[j], atol=1e-12)
    assert np.all(mine[-1].sigma < 0.002)  # its uncertainty shrank
    assert [c.t for c in tr.map_changes] == sorted(c.t for c in tr.map_changes)
    # the well-surveyed LEDs (sigma 0.05 mm) stay where they were, to a few micrometres
    other = np.array([c.delta for c in tr.map_changes if c.led_id != j])
    assert np.sqrt(np.mean(np.sum(other**2, axis=1))) < 2e-5
    # the smoother stays bounded although LEDs enter and leave it
    assert summ.max_window_variables < 200
    ref = tr.refined_map()
    assert np.allclose(ref.positions[j], tr.leds[j]) and ref.sigma[j, 0] < 0.002


def test_refine_map_is_off_by_default_and_leaves_the_map_alone():
    sim = simulate_trajectory(TrajectoryOptions(duration_s=1.0, seed=32))
    s = sim.stream
    leds = LedMap(sim.reference_map, sim.reference_sigma)
    tr = Isam2Tracker(sim.head_model, leds, Isam2Options(q_v=0.03, q_omega=0.05))
    run_tracker(tr, iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma), total=len(s))
    assert tr.map_changes == [] and np.array_equal(tr.leds, sim.reference_map)
    # fixed map: the window holds only poses and twists, at most lag * states/s * 2 + slack
    assert 0 < tr.summary().max_window_variables <= 2 * (0.05 * 2000 / 4 + 2)

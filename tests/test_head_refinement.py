"""The head refined with the ceiling (docs/head_refinement.md): the simulated change (sizes,
no rigid part, reproducible), the head's variables to and from GTSAM values, the change
statistics on a hand-made covariance, and on a small campaign through a head whose lens centres
moved 50 µm and sensors turned 0.5 mrad: the refinement recovers the change within its sigma,
brings the residuals back to the noise and says the head changed; an unchanged head: no
significant change (slow)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from sim_campaigns import SMALL, campaign_data

from hiball_graph.calibration.head_refinement import head_change, tangent_change
from hiball_graph.calibration.solve import CalibrationOptions, calibrate
from hiball_graph.factors.head_params import HeadPriorSigmas, head_from_values, insert_head_values
from hiball_graph.head import nominal_head
from hiball_graph.simulate.head_change import HeadChange, change_deltas, changed_head, rigid_part
from hiball_graph.simulate.static import StaticOptions, simulate_static

CHANGE = HeadChange(50e-6, 0.5e-3, seed=5)


def test_simulated_change_has_the_stated_size_and_no_rigid_part():
    head = nominal_head()
    dc, dphi = change_deltas(CHANGE, head)
    assert abs(np.sqrt(np.mean(np.sum(dc**2, 1))) - 50e-6) < 1e-9
    assert abs(np.sqrt(np.mean(np.sum(dphi**2, 1))) - 0.5e-3) < 1e-9
    w, tau = rigid_part(head.lens_centres, dc, dphi, 50e-6, 0.5e-3)
    assert np.max(np.abs(w)) < 1e-8 and np.max(np.abs(tau)) < 1e-10
    dc2, _ = change_deltas(CHANGE, head)
    assert np.array_equal(dc, dc2)  # same seed, same change (campaign and validation)
    raw, _ = change_deltas(HeadChange(50e-6, 0.5e-3, seed=5, remove_rigid=False), head)
    assert np.allclose(np.linalg.norm(raw, axis=1), 50e-6)
    delta = tangent_change(head, changed_head(head, CHANGE))
    np.testing.assert_allclose(delta[:18], dc.reshape(-1), atol=1e-15)
    np.testing.assert_allclose(delta[18:36], dphi.reshape(-1), atol=1e-12)
    assert np.max(np.abs(delta[36:])) == 0.0


def test_head_values_round_trip():
    head = changed_head(nominal_head(), CHANGE)
    back = head_from_values(insert_head_values(gtsam.Values(), head), head, "round trip")
    for name in ("lens_centres", "sensor_rotations", "fx", "fy", "skew", "u0", "v0"):
        np.testing.assert_allclose(getattr(back, name), getattr(head, name), atol=1e-12)


def test_change_statistics_on_a_hand_made_covariance():
    """Prior P0 diagonal; the data inform the first 5 parameters only (information I): P =
    (P0^-1 + I)^-1, the change's spread if unchanged is C = P I P; z = delta / sqrt(C)."""
    head = nominal_head()
    prior = HeadPriorSigmas()
    s0 = prior.diagonal(head)
    info = np.zeros(166)
    info[:5] = 100.0 / s0[:5] ** 2
    P = np.diag(1.0 / (1.0 / s0**2 + info))
    refined = changed_head(head, HeadChange(1e-6, 0.0, seed=1, remove_rigid=False))
    delta = tangent_change(head, refined)
    hc = head_change(head, refined, P, prior, alpha=0.01)
    assert hc.informed[:5].all() and not hc.informed[5:].any()
    C = P[0, 0] ** 2 * info[0]
    assert abs(hc.z[0] - delta[0] / np.sqrt(C)) < 1e-9 * abs(hc.z[0])
    assert hc.dof == 5 and np.isnan(hc.z[5:]).all()
    assert hc.z_threshold == pytest.approx(3.09, abs=0.01)  # Bonferroni, 5 tests, 1 %


def _refine(change: HeadChange, seed: int):
    sim = simulate_static(
        StaticOptions(layout=SMALL, n_bar_positions=14, seed=seed, head_change=change)
    )
    gonio = nominal_head()  # the head before the change (what the goniometer measured)
    result = calibrate(campaign_data(sim, gonio), CalibrationOptions(refine_head=True))
    return sim, gonio, result


def test_a_changed_head_is_recovered_within_its_sigma():
    sim, gonio, r = _refine(CHANGE, 31)
    hc = r.head_change
    truth = tangent_change(gonio, sim.true_pinhole)
    err = (hc.change - truth) / hc.posterior_sigma
    assert np.max(np.abs(err)) < 4.0  # 166 parameters: a 3-sigma excess is expected now and then
    assert np.mean(np.abs(err) < 3) > 0.98
    assert r.summary.usable and abs(r.summary.whitened_rms - 1.0) < 0.15
    assert hc.changed and hc.p_value < 1e-6
    # the held head would not fit: the residuals are many sigma
    held = calibrate(campaign_data(sim, gonio))
    assert held.summary.whitened_rms > 3


@pytest.mark.slow
def test_an_unchanged_head_changes_nothing_significantly():
    _, _, r = _refine(HeadChange(), 32)
    hc = r.head_change
    assert not hc.changed and not hc.significant.any()


def test_a_changed_head_carries_over_to_a_scene(tmp_path):
    """A validation set simulated in the scene of a campaign whose head changed sees the changed
    head (the scene reads the change back from the truth); a second change is refused."""
    from hiball_graph.simulate.scene import load_scene
    from hiball_graph.simulate.static import write_static_datasets

    camp = simulate_static(
        StaticOptions(layout=SMALL, seed=3, n_bar_positions=14, head_change=CHANGE)
    )
    write_static_datasets(camp, tmp_path / "camp", "scene-change-test")
    scene = load_scene(tmp_path / "camp")
    assert scene.head_change == CHANGE
    np.testing.assert_allclose(scene.true_pinhole.lens_centres, camp.true_pinhole.lens_centres)
    np.testing.assert_allclose(
        scene.true_pinhole.sensor_rotations, camp.true_pinhole.sensor_rotations, atol=1e-15
    )
    val = simulate_static(
        StaticOptions(kind="validation", layout=SMALL, seed=4, n_random_poses=5, scene=scene)
    )
    np.testing.assert_allclose(val.true_pinhole.lens_centres, camp.true_pinhole.lens_centres)
    with pytest.raises(ValueError, match="changed already"):
        StaticOptions(kind="validation", layout=SMALL, scene=scene, head_change=CHANGE)

"""The head refined with the ceiling (docs/head_refinement.md): the simulated change (sizes,
no rigid part, reproducible), the head's variables to and from GTSAM values, the change
statistics on a hand-made covariance, and on a small campaign through a head whose lens centres
moved 50 µm and sensors turned 0.5 mrad: the refinement recovers the change within its sigma,
brings the residuals back to the noise and says the head changed; an unchanged head: no
significant change (slow)."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from sim_campaigns import SMALL, campaign_data

from hiball_graph.calibration.head_refinement import (
    head_change,
    head_frame_fix,
    rigid_basis,
    rotate_head_frame,
    tangent_change,
)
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


def test_the_head_frame_fix_is_invisible_and_removes_the_rigid_rotation():
    """Rotating the head's frame (and the poses with it) changes no projection; the fix of a
    head changed by a non-rigid part plus a rigid rotation w0 finds w0 and leaves a change
    without rigid rotation (in the prior's metric), its non-rigid part as it was."""
    from hiball_graph.geometry import so3_exp
    from hiball_graph.head import project

    rng = np.random.default_rng(4)
    head = nominal_head()
    Q = so3_exp(np.array([2e-3, -1e-3, 3e-3]))
    R = np.array([so3_exp(rng.normal(0, 0.3, 3)) for _ in range(50)])
    t = rng.normal(0, 0.5, (50, 3))
    views = rng.integers(0, 26, 50)
    p = t + np.einsum("nij,nj->ni", R, head.view_centres[views])
    p += np.einsum("nij,nj->ni", R, np.swapaxes(head.view_rotations[views], 1, 2)[:, :, 2]) * 1.5
    a = project(head, views, R, t, p)
    b = project(rotate_head_frame(head, Q), views, R @ Q.T, t, p)
    np.testing.assert_allclose(b.uv, a.uv, atol=1e-12)
    prior = HeadPriorSigmas()
    s0 = prior.diagonal(head)
    G = rigid_basis(head.lens_centres)
    W = np.diag(1 / s0**2)
    d = rng.normal(0, 1, 166) * s0 * 0.1
    d[36:] = 0.0
    d -= G @ np.linalg.solve(G.T @ W @ G, G.T @ W @ d)  # no rigid part
    w0 = np.array([1e-5, -2e-5, 0.5e-5])
    dd = d + G[:, :3] @ w0
    changed = replace(
        head,
        lens_centres=head.lens_centres + dd[:18].reshape(6, 3),
        sensor_rotations=np.array(
            [head.sensor_rotations[i] @ so3_exp(dd[18 + 3 * i : 21 + 3 * i]) for i in range(6)]
        ),
    )
    fix = head_frame_fix(head, changed, s0)
    np.testing.assert_allclose(fix.w, w0, atol=1e-3 * np.linalg.norm(w0))
    after = tangent_change(head, rotate_head_frame(changed, fix.Q))
    fit = np.linalg.solve(G.T @ W @ G, G.T @ W @ after)
    assert np.linalg.norm(fit[:3]) < 1e-3 * np.linalg.norm(w0)
    np.testing.assert_allclose(after[:36], d[:36], atol=1e-3 * np.max(np.abs(d)))
    np.testing.assert_allclose(fix.A @ dd, d, atol=1e-12)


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
    # the refined head's frame is the goniometer head's: no rigid rotation in its change
    # (the solver's own was removed and reported), the poses turned with it
    s0 = HeadPriorSigmas().diagonal(gonio)
    G = rigid_basis(gonio.lens_centres)
    W = np.diag(1 / s0**2)
    fit = np.linalg.solve(G.T @ W @ G, G.T @ W @ hc.change)
    assert np.linalg.norm(fit[:3]) < 1e-8 and hc.frame_rotation_rad.shape == (3,)
    assert np.linalg.norm(hc.frame_rotation_rad) > 1e-8  # there was one to remove
    # the held head would not fit: the residuals are many sigma
    held = calibrate(campaign_data(sim, gonio))
    assert held.summary.whitened_rms > 3


def test_the_first_joint_pass_is_widened_only_when_the_head_does_not_fit():
    """At the true poses and LEDs the residuals through the true head are the noise: the
    configured kernel stays; through the head before the change they are many sigma wide: a
    Huber kernel widened by that spread."""
    from hiball_graph.calibration import sighting_model as SM
    from hiball_graph.calibration.solve import KERNEL_RESCALE_SPREAD, SolveState, _head_first_kernel

    sim = simulate_static(
        StaticOptions(layout=SMALL, n_bar_positions=14, seed=31, head_change=CHANGE)
    )
    for head, expect in ((sim.true_pinhole, "cauchy"), (nominal_head(), "huber")):
        data = campaign_data(sim, head)
        model = SM.SightingModel(refine_head=True)
        n = data.n_sightings
        state = SolveState(
            sim.true_R.copy(), sim.true_t.copy(), sim.true_leds.copy(), {}, np.ones(n, bool),
            np.zeros(n, bool), np.full(n, "", dtype=object), {},
            mstate=SM.initial_state(data, model),
        )  # fmt: skip
        assert _head_first_kernel(data, state, "cauchy", None) == expect
        if expect == "huber":
            assert state.kernel_scale > 3 * KERNEL_RESCALE_SPREAD
        else:
            assert state.kernel_scale == 1.0


def test_the_widened_first_pass_reaches_the_solution_of_the_robust_one():
    """A changed head refined with the short warm start and the widened Huber first pass ends
    where the 30-iteration warm start and the Cauchy first pass (the previous path) end: the
    same sightings, the same head and map to a small fraction of their sigmas."""
    sim = simulate_static(
        StaticOptions(layout=SMALL, n_bar_positions=14, seed=31, head_change=CHANGE)
    )
    data = campaign_data(sim, nominal_head())
    messages = []
    fast = calibrate(data, CalibrationOptions(refine_head=True), lambda s, i, c: messages.append(s))
    slow = calibrate(
        data,
        CalibrationOptions(
            refine_head=True, head_warm_start_max_iterations=30, head_widen_first_pass=False
        ),
    )
    assert any("Huber kernel" in m for m in messages)
    assert np.array_equal(fast.used, slow.used)
    hs, hf = slow.head_change, fast.head_change
    assert np.max(np.abs(hf.change - hs.change) / hs.posterior_sigma) < 0.01
    sig = np.sqrt(np.einsum("nii->n", slow.led_cov_shape[slow.led_seen]) / 3)
    assert np.max(np.abs(fast.leds - slow.leds)[slow.led_seen] / sig[:, None]) < 0.01
    assert fast.summary.final_error == pytest.approx(slow.summary.final_error, rel=1e-7)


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

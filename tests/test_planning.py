"""Tests of the campaign planner (hiball_graph.planning) and ``hiball plan``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hiball_graph import lepd
from hiball_graph.ceiling import CeilingLayout, nominal_map
from hiball_graph.cli import main
from hiball_graph.head import nominal_head, project
from hiball_graph.planning import (
    PlanOptions,
    build_candidates,
    covariance_from_information,
    design_cost,
    nominal_bar_poses,
    plan_campaign,
    predict_design,
    read_plan_csv,
    sighting_information,
    write_plan_csv,
)
from hiball_graph.simulate.bar import BarPlacement, bar_head_poses, make_bar
from hiball_graph.visibility import brute_force_sightings

SMALL = CeilingLayout(n_rows=16, strips_per_row=5)  # 40 x 16 LEDs, 2.97 x 3.05 m


@pytest.fixture(scope="module")
def model():
    return nominal_head()


def test_nominal_bar_poses_match_the_simulator_with_a_perfect_bar():
    from hiball_graph.simulate.bar import BarImperfections

    bar = make_bar(np.random.default_rng(3), 0.25, BarImperfections.perfect())
    placement = BarPlacement(1.2, 2.1, 0.7, -1.35)
    R_sim, t_sim, _, _ = bar_head_poses(bar, placement, np.random.default_rng(4))
    R, t = nominal_bar_poses(np.array([[1.2, 2.1, 0.7, -1.35]]), 0.25)
    np.testing.assert_allclose(R[0], R_sim, atol=1e-12)
    np.testing.assert_allclose(t[0], t_sim, atol=1e-12)


@pytest.mark.parametrize("pose_uncertainty", [False, True])
def test_predicted_sigma_matches_brute_force_information(model, pose_uncertainty):
    """An LED seen from two well-separated poses: the planner's covariance equals the inverse of
    the information matrix built by brute force (every LED projected, dense per-sighting sums)."""
    layout = SMALL
    leds = nominal_map(layout)
    opts = PlanOptions(pose_uncertainty=pose_uncertainty)
    # the two most distant mountings of one bar placement that share an LED
    R16, t16 = nominal_bar_poses(np.array([[1.5, 1.5, 0.3, -1.35]]), opts.bar_spacing_m)
    pose16, led16, _ = sighting_information(model, layout, R16[0], t16[0], options=opts)
    best = (0.0, None)
    for a in range(16):
        for b in range(a + 1, 16):
            shared = np.intersect1d(led16[pose16 == a], led16[pose16 == b])
            d = np.linalg.norm(t16[0, a] - t16[0, b])
            if len(shared) and d > best[0]:
                best = (d, (a, b))
    assert best[0] >= 0.5, "no LED seen from two mountings >= 0.5 m apart"
    R, t = R16[0, list(best[1])], t16[0, list(best[1])]
    pose, led, info = sighting_information(model, layout, R, t, options=opts)
    both = sorted(set(led[pose == 0]) & set(led[pose == 1]))
    j = both[len(both) // 2]

    # brute force: every (pose, view, LED), dense information on LED j
    bf = brute_force_sightings(model, R, t, leds)
    info_j = np.eye(3) / opts.prior_sigma_m**2
    for i in range(2):
        sel = bf.pose_index == i
        views, ids = bf.views[sel], bf.led_ids[sel]
        pr = project(model, views, R[i], t[i], leds[ids], jacobians=True)
        lens = R[i] @ model.view_centres[views].T + t[i][:, None]
        dist = np.linalg.norm(leds[ids] - lens.T, axis=1)
        sig2 = (lepd.reading_sigma(dist, 1.0) / math.sqrt(100)) ** 2
        pose_info = sum(
            pr.J_pose[k].T @ pr.J_pose[k] / sig2[k] for k in range(len(ids))
        ) + 1e-6 * np.eye(6)
        C = np.linalg.inv(pose_info)
        for k in np.flatnonzero(ids == j):
            S = sig2[k] * np.eye(2)
            if pose_uncertainty:
                S = S + pr.J_pose[k] @ C @ pr.J_pose[k].T
            info_j += pr.J_point[k].T @ np.linalg.solve(S, pr.J_point[k])
    expected = np.linalg.inv(info_j)
    got = np.linalg.inv(np.eye(3) / opts.prior_sigma_m**2 + info[led == j].sum(axis=0))
    np.testing.assert_allclose(got, expected, rtol=1e-9)
    # and the whole design path agrees (two single-pose "placements" are not bars: use the
    # information directly through the closed-form inverse)
    np.testing.assert_allclose(
        covariance_from_information(info_j[None])[0], expected, rtol=1e-9, atol=0
    )
    # seen from >= 0.5 m apart, the LED is determined far better than its prior
    assert np.sqrt(np.diag(expected)).max() < 0.2e-3


def test_pose_uncertainty_only_inflates_the_predicted_sigma(model):
    p = np.array([[1.5, 1.5, 0.0, -1.35]])
    fixed = predict_design(model, SMALL, p, PlanOptions(pose_uncertainty=False))
    free = predict_design(model, SMALL, p, PlanOptions(pose_uncertainty=True))
    sf = np.sqrt(np.einsum("nii->ni", fixed))
    sp = np.sqrt(np.einsum("nii->ni", free))
    assert np.all(sp >= sf * (1 - 1e-9))
    assert np.any(sp > sf * 1.05)


def test_candidates_aggregate_the_same_information_as_predict(model):
    layout = SMALL
    opts = PlanOptions()
    p = np.array([[1.0, 1.2, 0.0, -1.35], [1.25, 1.2, 0.0, -1.35], [2.0, 2.0, math.pi / 4, -1.35]])
    c = build_candidates(model, layout, p, opts)
    # the second placement shares 3 stations with the first: deduplicated, same information
    R, t = nominal_bar_poses(p[1:2], opts.bar_spacing_m)
    _, led, info = sighting_information(model, layout, R[0], t[0], options=opts)
    ref = np.zeros((layout.n_leds, 3, 3))
    np.add.at(ref, led, info)
    got = np.zeros_like(ref)
    m = c.candidate == 1
    got[c.led[m]] = c.info[m]
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-6 * np.abs(ref).max())


@pytest.fixture(scope="module")
def small_plan(model):
    opts = PlanOptions(n_positions=10, grid_step_m=0.25, margin_m=0.1, exchange_passes=1)
    return plan_campaign(model, SMALL, opts), opts


def test_greedy_never_makes_the_cost_worse(small_plan, model):
    plan, opts = small_plan
    assert len(plan.placements) == 10
    assert len(plan.cost_history) == 11 + plan.n_swaps
    diffs = np.diff(plan.cost_history)
    assert np.all(diffs <= 1e-9), plan.cost_history
    assert plan.cost_history[-1] < 0.5 * plan.cost_history[0]
    # the cost the planner tracks is the cost of the predicted design, recomputed from scratch
    cov = predict_design(model, SMALL, plan.placements, opts)
    assert design_cost(cov, SMALL, opts) == pytest.approx(plan.cost_history[-1], rel=1e-6)
    np.testing.assert_allclose(cov, plan.led_cov, rtol=1e-6, atol=1e-18)


def test_planned_design_covers_the_frame_leds(small_plan):
    """LED 0 (the frame's origin) and row 0 / column 0 (its axes, docs/system.md: frames) are below the
    threshold on a 16 x 5-strip ceiling."""
    plan, opts = small_plan
    sigma = plan.led_sigma_max
    row, col = SMALL.row_col(np.arange(SMALL.n_leds))
    assert sigma[0] < opts.sigma_threshold_m
    frame = (row == 0) | (col == 0)
    assert np.all(sigma[frame] < opts.sigma_threshold_m), sigma[frame].max()
    assert plan.n_above <= 0.06 * SMALL.n_leds  # 28 of 640 with 10 positions
    # every chosen placement keeps its stations inside the grid
    ex, ey = SMALL.extent_m()
    _, t = nominal_bar_poses(plan.placements, opts.bar_spacing_m)
    assert np.all((t[..., 0] >= 0) & (t[..., 0] <= ex) & (t[..., 1] >= 0) & (t[..., 1] <= ey))


def test_plan_is_deterministic(small_plan, model):
    plan, opts = small_plan
    again = plan_campaign(model, SMALL, opts)
    np.testing.assert_array_equal(again.placements, plan.placements)


def test_plan_csv_round_trip_and_errors(tmp_path):
    p = np.array([[1.0, 2.0, 0.5, -1.35], [3.0, 1.0, -0.25, -1.4]])
    path = tmp_path / "plan.csv"
    write_plan_csv(path, p)
    np.testing.assert_allclose(read_plan_csv(path), p, atol=1e-9)
    bad = tmp_path / "bad.csv"
    bad.write_text("bar_position,x,y,yaw_rad,z\n0,1.0,nan,0,-1.35\n")
    with pytest.raises(ValueError, match=r"bad.csv:2: field y"):
        read_plan_csv(bad)
    bad.write_text("bar_position,x,y,z\n0,1,2,-1\n")
    with pytest.raises(ValueError, match="missing column"):
        read_plan_csv(bad)


def test_cli_writes_a_valid_plan_and_the_simulator_reads_it(tmp_path, capsys):
    plan_dir = tmp_path / "plan"
    rc = main(["plan", "-o", str(plan_dir), "--positions", "4", *("--rows", "16", "--strips", "5")])
    assert rc == 0
    captured = capsys.readouterr()
    assert "LEDs above 0.050 mm" in captured.out
    assert "position 4 of 4" in captured.err  # progress on stderr
    out = plan_dir / "plan.csv"
    plan = read_plan_csv(out)
    assert plan.shape == (4, 4)
    assert np.all(plan[:, 3] == pytest.approx(-1.35))
    png = plan_dir / "plan.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    camp = tmp_path / "camp"
    args = ["simulate", "campaign", "-o", str(camp), "--plan", str(out), "--readings", "20"]
    rc = main([*args, "--rows", "16", "--strips", "5"])
    assert rc == 0
    from hiball_graph.dataset import load_dataset

    poses = load_dataset(camp / "measurements").table("poses")
    assert len(poses["pose_id"]) == 4 * 16
    assert set(poses["bar_position"].tolist()) == {0, 1, 2, 3}


def test_simulate_planned_design_option(model):
    from hiball_graph.simulate.static import StaticOptions, _true_poses

    opts = StaticOptions(layout=SMALL, design="planned", n_bar_positions=3)
    bar = make_bar(np.random.default_rng(0))
    _, t, bp, _, _ = _true_poses(opts, bar, {"placement": np.random.default_rng(0)}, model)
    assert len(t) == 3 * 16 and set(bp.tolist()) == {0, 1, 2}
    with pytest.raises(ValueError, match="design"):
        StaticOptions(design="bogus")

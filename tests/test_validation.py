"""Validation library and ``hiball validate``: pose errors, poses on a map, the bar metric of a
solved dataset (docs/system.md: validation; the bar metric itself: test_bar.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hiball_graph import cli
from hiball_graph import validation as val
from hiball_graph.ceiling import CeilingLayout
from hiball_graph.dataset import load_dataset, write_ceiling_csv
from hiball_graph.geometry import rot_x, rot_z, so3_exp
from hiball_graph.simulate.bar import BarPlacement
from hiball_graph.simulate.static import StaticOptions, simulate_static, write_static_datasets


def test_pose_errors_hand_case():
    R_true = np.stack([np.eye(3), rot_z(1.0)])
    t_true = np.array([[0.0, 0.0, -1.5], [1.0, 2.0, -1.4]])
    R_est = np.stack([rot_z(0.01), R_true[1] @ rot_x(-0.02)])
    t_est = t_true + np.array([[3e-3, 4e-3, 0.0], [0.0, 0.0, -1e-3]])
    e = val.pose_errors(R_est, t_est, R_true, t_true, pose_ids=np.array([7, 9]))
    np.testing.assert_allclose(e.position_norm_m, [5e-3, 1e-3], atol=1e-15)
    np.testing.assert_allclose(e.rotation_rad, [[0, 0, 0.01], [-0.02, 0, 0]], atol=1e-12)
    assert e.position["max"] == pytest.approx(5e-3)
    assert e.position["rms"] == pytest.approx(math.sqrt((25e-6 + 1e-6) / 2))
    assert e.orientation["max"] == pytest.approx(0.02)
    assert e.orientation["rms"] == pytest.approx(math.sqrt((1e-4 + 4e-4) / 2))
    np.testing.assert_allclose(e.position_rms_axes_m, np.sqrt([9e-6 / 2, 16e-6 / 2, 1e-6 / 2]))
    with pytest.raises(ValueError, match="non-finite"):
        val.pose_errors(R_est, np.full((2, 3), np.nan), R_true, t_true)


def test_align_poses_removes_a_frame_change():
    rng = np.random.default_rng(1)
    R_true = so3_exp(rng.normal(0, 0.3, (20, 3)))
    t_true = rng.uniform(-2, 2, (20, 3))
    A, b = so3_exp(np.array([0.001, -0.002, 0.003])), np.array([1e-3, -2e-3, 5e-4])
    # estimates in a frame W' = A^T (W - b): what a map expressed in another gauge gives
    R_est = A.T @ R_true
    t_est = (t_true - b) @ A
    al = val.align_poses(t_est, t_true)
    Ra, ta = val.apply_alignment(R_est, t_est, al)
    e = val.pose_errors(Ra, ta, R_true, t_true)
    assert e.position["max"] < 1e-12 and e.orientation["max"] < 1e-12


# -- poses on a map, on simulated data ---------------------------------------------------------
LAYOUT = CeilingLayout(n_rows=16, strips_per_row=5)  # 3.0 x 3.0 m: 22-32 LEDs per random pose


@pytest.fixture(scope="module")
def random_set():
    return simulate_static(
        StaticOptions(layout=LAYOUT, kind="validation", n_random_poses=12, seed=0)
    )


def _sightings(sim) -> val.Sightings:
    return val.Sightings(sim.sighting_pose, sim.sighting_led, sim.sighting_view, sim.uv, sim.sem)


def test_solve_poses_on_the_true_map_is_noise_limited(random_set):
    sim = random_set
    ids = np.arange(LAYOUT.n_leds)
    sp = val.solve_poses(sim.head_model, _sightings(sim), ids, sim.true_leds)
    assert sp.converged.all() and sp.failed == []
    e = val.pose_errors(sp.R, sp.t, sim.true_R, sim.true_t)
    # Errors against each pose's own covariance (pose tangent [omega, v], v in H): within 5 sigma.
    v_H = np.einsum("nji,nj->ni", sim.true_R, e.position_m)
    z = np.abs(np.concatenate([e.rotation_rad, v_H], axis=1)) / sp.sigmas
    assert np.max(z) < 5.0
    # With sigma <= 0.04 mm per axis (averaged sightings, docs/system.md: LEPD), sub-0.1 mm everywhere.
    assert e.position["max"] < 1e-4
    assert e.orientation["max"] < math.radians(0.01)
    assert 0.8 < np.median(sp.rms) < 1.2  # the stated sigmas are right on the true map


def test_solve_poses_on_the_nominal_map_gives_mm_errors(random_set):
    sim = random_set
    sp = val.solve_poses(
        sim.head_model, _sightings(sim), np.arange(LAYOUT.n_leds), sim.nominal_leds
    )
    e = val.pose_errors(sp.R, sp.t, sim.true_R, sim.true_t)
    assert e.position["rms"] > 1e-3  # the installed LEDs are up to ~11 mm off nominal
    assert np.median(sp.rms) > 10.0


def test_map_sigma_downweights_a_badly_surveyed_led(random_set):
    """A map whose worst LEDs are 3 mm off but honestly say so (sigma 3 mm) must give poses
    about as good as the true map; without the sigma those LEDs pull the poses by ~0.1 mm+."""
    sim = random_set
    ids = np.arange(LAYOUT.n_leds)
    rng = np.random.default_rng(4)
    seen = np.unique(sim.sighting_led)
    bad = rng.choice(seen, size=max(3, len(seen) // 30), replace=False)
    leds = sim.true_leds.copy()
    leds[bad] += rng.choice([-1.0, 1.0], size=(len(bad), 3)) * 3e-3
    sigma = np.full((LAYOUT.n_leds, 3), 2e-5)  # the well-surveyed LEDs: 0.02 mm
    sigma[bad] = 3e-3
    plain = val.solve_poses(sim.head_model, _sightings(sim), ids, leds)
    weighted = val.solve_poses(sim.head_model, _sightings(sim), ids, leds, map_sigma=sigma)
    e_plain = val.pose_errors(plain.R, plain.t, sim.true_R, sim.true_t)
    e_weighted = val.pose_errors(weighted.R, weighted.t, sim.true_R, sim.true_t)
    assert e_weighted.position["max"] < 0.5 * e_plain.position["max"]
    # the remaining error is the measurement noise plus 0.02 mm LEDs: sub-0.1 mm
    assert e_weighted.position["max"] < 1e-4
    with pytest.raises(ValueError, match="map sigma"):
        val.solve_poses(sim.head_model, _sightings(sim), ids, leds, map_sigma=sigma[:5])


def test_solve_poses_reports_failures_and_unmapped_leds(random_set):
    sim = random_set
    s = _sightings(sim)
    extra = val.Sightings(
        np.concatenate([s.pose_id, [99, 99]]),
        np.concatenate([s.led_id, [0, 1]]),
        np.concatenate([s.view, [0, 0]]),
        np.concatenate([s.uv, [[0.1, 0.1], [0.2, 0.1]]]),
        np.concatenate([s.sigma, [[1e-4, 1e-4], [1e-4, 1e-4]]]),
    )
    keep = np.arange(LAYOUT.n_leds) != sim.sighting_led[0]  # one LED missing from the map
    ids = np.arange(LAYOUT.n_leds)[keep]
    sp = val.solve_poses(sim.head_model, extra, ids, sim.true_leds[keep])
    assert sp.n_unmapped == np.count_nonzero(sim.sighting_led == sim.sighting_led[0])
    assert sp.pose_ids[-1] == 99 and not sp.converged[-1]
    assert sp.failed[0][0] == 99 and "too few" in sp.failed[0][1]
    assert sp.converged[:-1].all()


# -- hiball validate end to end ---------------------------------------------------------------
def _write_maps(out):
    truth = load_dataset(out / "truth")
    meas = load_dataset(out / "measurements")
    tc, nc = truth.table("truth_ceiling"), meas.table("nominal_ceiling")
    for name, c in (("true.csv", tc), ("nominal.csv", nc)):
        write_ceiling_csv(out / name, c["led_id"], np.column_stack([c["x"], c["y"], c["z"]]))


def _validate_json(capsys, *argv) -> dict:
    assert cli.main(["validate", *map(str, argv), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_validate_command_on_a_random_set(random_set, tmp_path, capsys):
    out = write_static_datasets(random_set, tmp_path / "val", "test-val")
    _write_maps(out)
    r = _validate_json(
        capsys, out / "measurements", "--ceiling", out / "true.csv", "-o", tmp_path / "rep"
    )
    assert r["n_solved"] == 12 and r["failed"] == []
    assert r["truth"] == str(out / "truth")
    assert r["pose_errors"]["position_error_m"]["max"] < 1e-4
    assert "bar_metric" not in r
    assert (tmp_path / "rep" / "validation.json").exists()
    assert (tmp_path / "rep" / "pose_errors.png").stat().st_size > 1000
    r = _validate_json(capsys, out, "--ceiling", out / "nominal.csv")
    assert r["pose_errors"]["position_error_m"]["rms"] > 1e-3
    assert cli.main(["validate", str(out), "--ceiling", str(out / "true.csv")]) == 0
    text = capsys.readouterr().out
    assert "position: max" in text and "meets" in text


def test_validate_command_bar_metric_with_a_perfect_bar(tmp_path, capsys):
    ex, ey = LAYOUT.extent_m()
    sim = simulate_static(
        StaticOptions(
            layout=LAYOUT,
            kind="campaign",
            placements=(BarPlacement(ex / 2, ey / 2, 0.3, -1.5),),
            bar_imperfect=False,
            seed=4,
        )
    )
    out = write_static_datasets(sim, tmp_path / "bar", "test-bar")
    _write_maps(out)
    r = _validate_json(capsys, out, "--ceiling", out / "true.csv", "-o", tmp_path / "rep")
    bm = r["bar_metric"]
    assert bm["n_pairs"] == 24 and bm["n_incomplete"] == 0
    # pose sigma ~0.03 mm per axis: a distance error of ~0.05 mm (1 sigma), max of 24 << 0.2 mm
    assert bm["translation_error_m"]["max"] < 2e-4
    assert max(bm["orientation_axes_max_rad"]) < math.radians(0.01)
    assert (tmp_path / "rep" / "bar_errors.png").stat().st_size > 1000
    r = _validate_json(capsys, out, "--ceiling", out / "nominal.csv")
    assert r["bar_metric"]["translation_error_m"]["max"] > 5e-4


def test_bar_metric_of_dataset_true_vs_nominal_map(tmp_path):
    ex, ey = LAYOUT.extent_m()
    sim = simulate_static(
        StaticOptions(
            layout=LAYOUT,
            kind="campaign",
            placements=(BarPlacement(ex / 2, ey / 2, 0.3, -1.5),),
            bar_imperfect=False,
            seed=5,
        )
    )
    out = write_static_datasets(sim, tmp_path / "bar", "test-bar-ds")
    ds = load_dataset(out / "measurements")
    ids = np.arange(LAYOUT.n_leds)
    metric, solved = val.bar_metric_of_dataset(sim.head_model, ds, ids, sim.true_leds)
    assert solved.converged.all() and metric.n_pairs == 24
    err = np.abs(metric.estimated_m - metric.known_m)
    assert err.max() < 2e-4  # pose sigma ~0.03 mm per axis (see the command test above)
    metric_nom, _ = val.bar_metric_of_dataset(sim.head_model, ds, ids, sim.nominal_leds)
    assert np.abs(metric_nom.estimated_m - metric_nom.known_m).max() > 5e-4


def test_validate_command_rejects_a_foreign_truth(random_set, tmp_path, capsys):
    a = write_static_datasets(random_set, tmp_path / "a", "set-a")
    b = write_static_datasets(random_set, tmp_path / "b", "set-b")
    _write_maps(a)
    argv = ["validate", str(a), "--ceiling", str(a / "true.csv"), "--truth", str(b / "truth")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "metadata.measurement_dataset_id" in err and "set-a" in err


@pytest.mark.slow
def test_full_size_validation_set_true_vs_nominal_map():
    """Thesis §4.3.1: 1000 random poses on the default 2,800-LED ceiling."""
    sim = simulate_static(StaticOptions(kind="validation", seed=0))
    ids = np.arange(len(sim.true_leds))
    s = _sightings(sim)
    true = val.solve_poses(sim.head_model, s, ids, sim.true_leds)
    nominal = val.solve_poses(sim.head_model, s, ids, sim.nominal_leds)
    assert true.converged.all() and nominal.converged.all()
    e_true = val.pose_errors(true.R, true.t, sim.true_R, sim.true_t)
    e_nom = val.pose_errors(nominal.R, nominal.t, sim.true_R, sim.true_t)
    # noise-limited with the true map: well inside the requirement of thesis table 1.1
    assert e_true.position["max"] < 0.2 * val.REQUIREMENT_POSITION_M
    assert e_true.orientation["max"] < 0.1 * val.REQUIREMENT_ORIENTATION_RAD
    # the nominal map is off by up to ~11 mm: mm-level pose errors
    assert e_nom.position["rms"] > 2e-3
    assert e_nom.orientation["max"] > val.REQUIREMENT_ORIENTATION_RAD


def test_full_led_covariance_and_the_pose_count_choice(random_set):
    """Full 3 x 3 LED covariances: diagonal ones give the per-axis sigma answer exactly; with
    the campaign pose counts, LEDs seen from fewer than K poses are left out (counted), and the
    poses still solve."""
    sim = random_set
    ids = np.arange(LAYOUT.n_leds)
    leds = sim.true_leds
    sigma = np.full((LAYOUT.n_leds, 3), 3e-5)
    sigma[::7] = 2e-3
    cov = np.einsum("ni,ij->nij", sigma**2, np.eye(3))
    a = val.solve_poses(sim.head_model, _sightings(sim), ids, leds, map_sigma=sigma)
    b = val.solve_poses(sim.head_model, _sightings(sim), ids, leds, map_cov=cov)
    np.testing.assert_allclose(b.t, a.t, atol=1e-12)
    counts = np.full(LAYOUT.n_leds, 10)
    counts[::7] = 1
    c = val.solve_poses(
        sim.head_model, _sightings(sim), ids, leds, map_cov=cov, led_n_poses=counts, min_led_poses=3
    )
    few = np.isin(sim.sighting_led, ids[::7])
    assert c.n_left_out == np.count_nonzero(few) and c.n_left_out > 0
    assert c.converged.all() and c.n_sightings.sum() == len(sim.sighting_led) - c.n_left_out
    e = val.pose_errors(c.R, c.t, sim.true_R, sim.true_t)
    assert e.position["max"] < 1e-4
    with pytest.raises(ValueError, match="covariance"):
        val.solve_poses(sim.head_model, _sightings(sim), ids, leds, map_cov=cov[:5])

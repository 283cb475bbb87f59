"""Intrinsic calibration: DLT (eq. 3.9-3.15), rig kinematics, correction tables, and the revised
model recovering a perturbed head from goniometer readings (docs/system.md: intrinsics)."""

from __future__ import annotations

import numpy as np
import pytest

from hiball_graph import head as hd
from hiball_graph.geometry import so3_exp
from hiball_graph.intrinsics import rig
from hiball_graph.intrinsics.calibrate import (
    GoniometerData,
    IntrinsicsOptions,
    calibrate_intrinsics,
)
from hiball_graph.intrinsics.dlt import dlt, nearest_rotation
from hiball_graph.intrinsics.tables import fit_table
from hiball_graph.simulate import goniometer as gsim
from hiball_graph.simulate.head_truth import perturbed_head


def _data(sim: gsim.GoniometerSimulation) -> GoniometerData:
    return GoniometerData(sim.view, sim.azimuth, sim.elevation, sim.distance, sim.uv, sim.sem)


@pytest.mark.parametrize("view", [0, 4, 8, 19])
def test_dlt_recovers_noise_free_view_exactly(view):
    """A perturbed (skewed, non-square) view seen at 3 distances: K', R and the lens centre back
    to ~1e-9 (relative conditioning ~1e6 after normalization, double precision)."""
    true = hd.model_from_geometry(perturbed_head(np.random.default_rng(5)).geometry)
    rng = np.random.default_rng(view)
    uv = rng.uniform(-0.8, 0.8, size=(300, 2))
    o, d = hd.backproject(true, np.full(300, view), uv)
    p = o + rng.choice([0.6, 1.0, 1.4], size=300)[:, None] * d
    cam = dlt(p, uv)
    np.testing.assert_allclose(cam.calibration, true.calibration(view), rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(cam.R, true.view_rotations[view], atol=1e-8)
    np.testing.assert_allclose(cam.centre, true.view_centres[view], atol=1e-9)
    assert cam.rms < 1e-9


def test_dlt_with_noise_is_close_and_needs_six_points():
    true = hd.nominal_head()
    rng = np.random.default_rng(2)
    uv = rng.uniform(-0.8, 0.8, size=(3000, 2))
    o, d = hd.backproject(true, np.zeros(3000, int), uv)
    p = o + rng.choice([0.6, 1.0, 1.4], size=3000)[:, None] * d
    cam = dlt(p, uv + rng.normal(scale=1e-4, size=uv.shape))
    # With 1e-4 noise the fit residual is the noise itself (the DLT is nearly ML here).
    assert 0.8e-4 < cam.rms < 1.2e-4
    assert abs(cam.fx - true.fx[0]) < 0.05 * true.fx[0]
    with pytest.raises(ValueError):
        dlt(p[:5], uv[:5])


def test_nearest_rotation_is_proper_and_idempotent():
    R = so3_exp(np.array([0.3, -0.2, 0.5]))
    noisy = R + 1e-3 * np.random.default_rng(0).standard_normal((3, 3))
    Rn = nearest_rotation(noisy)
    np.testing.assert_allclose(Rn @ Rn.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(Rn) > 0 and np.max(np.abs(Rn - R)) < 3e-3
    np.testing.assert_allclose(nearest_rotation(R), R, atol=1e-12)


def test_rig_model_equals_simulator_kinematic_chain():
    rng = np.random.default_rng(1)
    th, ph = rng.uniform(-np.pi, np.pi, 50), rng.uniform(0, 2.0, 50)
    d = rng.choice([0.6, 1.0, 1.4], 50)
    for delta in (0.0, 7e-4):
        a = rig.led_in_head(th, ph, d, delta)
        b = gsim.led_in_head(th, ph, d, delta)
        np.testing.assert_allclose(a, b, atol=1e-15)
        for i in range(3):
            H = gsim.head_from_lab(th[i], ph[i], delta)
            L = gsim.led_lab_position(d[i], delta)
            np.testing.assert_allclose((H @ np.r_[L, 1.0])[:3], a[i], atol=1e-15)
    # Zero elevation: the LED is on the azimuth axis whatever the offset (the alignment).
    np.testing.assert_allclose(
        rig.led_in_head([0.4], [0.0], [1.0], 1e-3), [[0, 0, 1.0]], atol=1e-15
    )


def test_table_fit_recovers_a_bilinear_field_and_round_trips(tmp_path):
    rng = np.random.default_rng(3)
    n = 25
    g = np.linspace(-1, 1, n)
    # Affine fields lie in the null space of the curvature penalty: recovered exactly.
    du_true = 1e-3 * g[:, None] - 4e-4 * g[None, :] + 1e-4  # [iv, iu]
    dv_true = 2e-4 + 5e-4 * g[None, :] * np.ones((n, 1))
    truth = hd.CorrectionTable(3, 1.0, du_true, dv_true)
    uv = rng.uniform(-1, 1, size=(20000, 2))
    fitted = fit_table(3, 1.0, uv, truth.offset(uv))
    np.testing.assert_allclose(fitted.du, du_true, atol=1e-9)
    np.testing.assert_allclose(fitted.dv, dv_true, atol=1e-9)
    ideal = fitted.to_ideal(uv[:100])
    np.testing.assert_allclose(fitted.to_measured(ideal), uv[:100], atol=1e-13)
    head = hd.nominal_head().with_tables((fitted,))
    hd.save_head(head, tmp_path / "h.json")
    back = hd.load_head(tmp_path / "h.json")
    np.testing.assert_array_equal(back.tables[0].du, fitted.du)
    np.testing.assert_allclose(
        back.ideal_from_measured(np.full(100, 3), uv[:100], 1.0), ideal, atol=1e-15
    )


def test_revised_model_recovers_perturbed_geometry_noise_free():
    """Noise-free, distortion-free readings of a perturbed head with an axis offset: the revised
    model + axis offset recovers the true pinhole parameters."""
    opts = gsim.GoniometerOptions(step_deg=0.5, distortion_level=0.0, noise=False, seed=4)
    sim = gsim.simulate_goniometer(opts)
    data = _data(sim)
    res = calibrate_intrinsics(
        data,
        hd.nominal_head(),
        IntrinsicsOptions(
            model="revised+axis",
            tables=False,
            distortion_iterations=0,
            prior_focal_rel=100.0,  # very weak priors: exact data must give exact parameters
            prior_lens_sigma_m=1.0,
            prior_rotation_sigma_rad=10.0,
            prior_skew_sigma=100.0,
            prior_principal_sigma=100.0,
        ),
    )
    true = hd.model_from_geometry(sim.true_head.geometry)
    np.testing.assert_allclose(res.head.lens_centres, true.lens_centres, atol=1e-8)
    np.testing.assert_allclose(res.head.sensor_rotations, true.sensor_rotations, atol=1e-7)
    for name in ("fx", "fy", "skew", "u0", "v0"):
        np.testing.assert_allclose(getattr(res.head, name), getattr(true, name), atol=1e-6)
    assert abs(res.axis_offset_m - opts.axis_offset_m) < 1e-8
    assert res.stats_no_tables.rms < 1e-7 and res.usable  # 1e-3 of the noise floor


def test_calibration_on_noisy_distorted_campaign_meets_targets():
    """Coarse (0.5 deg) campaign, perturbed head with distortion, 0.5 mm axis offset.

    - the pinhole residual is several times the noise floor (distortion), the UNC model far worse;
    - with tables the in-sample RMS is at the floor (<= 1.0x, tables fit ~25^2 nodes per view and
      distance on ~500 readings, so they also absorb some noise; the 2-fold figure is < 1.5x);
    - lens centres and the axis offset within 20 µm of the truth (measured ~1 µm).
    """
    sim = gsim.simulate_goniometer(gsim.GoniometerOptions(step_deg=0.5, seed=1))
    data = _data(sim)
    start = hd.nominal_head()
    res = calibrate_intrinsics(data, start, IntrinsicsOptions(model="revised+axis"))
    unc = calibrate_intrinsics(data, start, IntrinsicsOptions(model="unc", tables=False))
    floor = res.noise_floor
    assert 2.0 * floor < res.stats_no_tables.rms < 8.0 * floor
    assert unc.stats_no_tables.rms > 3.0 * res.stats_no_tables.rms
    assert res.stats_tables.rms < 1.0 * floor
    assert res.stats_tables_holdout.rms < 1.5 * floor
    err = np.linalg.norm(res.head.lens_centres - sim.true_head.geometry.lens_centres, axis=1)
    assert np.max(err) < 20e-6
    assert abs(res.axis_offset_m - 5e-4) < 20e-6
    assert len(res.head.tables) == 26 * 3


@pytest.mark.slow
def test_full_campaign_tables_within_ten_percent_of_floor():
    """The 0.1 deg campaign of docs/system.md: intrinsics (~360k readings, ~15 s): revised + axis with tables within
    10 % of the noise floor on held-out readings (2-fold), lens centres and offset within 20 µm."""
    sim = gsim.simulate_goniometer(gsim.GoniometerOptions(step_deg=0.1, seed=0))
    res = calibrate_intrinsics(_data(sim), hd.nominal_head(), IntrinsicsOptions("revised+axis"))
    assert res.stats_tables_holdout.rms < 1.1 * res.noise_floor
    assert res.stats_tables.rms < 1.1 * res.noise_floor
    err = np.linalg.norm(res.head.lens_centres - sim.true_head.geometry.lens_centres, axis=1)
    assert np.max(err) < 20e-6 and abs(res.axis_offset_m - 5e-4) < 20e-6


def test_tables_fitted_to_a_known_distortion_invert_it():
    """``tables_from_function`` on a perturbed head's true distortion (up to ~1e-2): the tables
    map measured back to ideal within 3e-5 on the usable square (bilinear 25x25 interpolation
    error of a smooth field), RMS < 1e-5, far under the ~1.5e-4 noise of a ceiling sighting."""
    from hiball_graph.intrinsics.tables import tables_from_function

    distortion = perturbed_head(np.random.default_rng(4)).distortion
    views = (0, 6, 13, 25)
    tables = tables_from_function(distortion.apply, views=views)
    assert [t.view for t in tables] == list(views)
    head = hd.nominal_head().with_tables(tables)
    rng = np.random.default_rng(1)
    ideal = rng.uniform(-0.8, 0.8, (4000, 2))
    v = np.array(views)[np.arange(4000) % 4]
    measured = distortion.apply(v, ideal)
    assert np.abs(measured - ideal).max() > 1e-3  # there is something to correct
    err = head.ideal_from_measured(v, measured) - ideal
    assert np.abs(err).max() < 3e-5
    assert np.sqrt(np.mean(err**2)) < 1e-5

"""Tests for hiball_graph.lepd: currents, DLD, quantization, rejection, noise model, averaging.

Statistical tolerances: the sample σ of n Gaussian values has relative standard error
≈ 1/sqrt(2n); each tolerance below is stated as a multiple of that (≥ 4 SE), with fixed seeds.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hiball_graph import lepd
from hiball_graph.lepd import (
    DldReadings,
    LepdConfig,
    average_readings,
    centroid_from_currents,
    centroid_sigma,
    current_noise_sigma,
    currents_from_centroid,
    dld_combine,
    measure_sightings,
    reading_sigma,
    reading_valid,
    signal_level,
    simulate_dld_readings,
)

FS = 65535


def _rel_se_sigma(n: int) -> float:
    """Relative standard error of a sample σ from n Gaussian values."""
    return 1.0 / np.sqrt(2.0 * n)


def _reading_residuals(u, v, distance, intensity, n_readings, seed, config=None):
    """Per-reading centroid residuals (u − u_true, v − v_true) and the valid mask."""
    cfg = config or LepdConfig()
    raw = simulate_dld_readings(
        u, v, distance, intensity, n_readings, np.random.default_rng(seed), cfg
    )
    cur = dld_combine(raw)
    ur, vr = cur.centroid()
    ok = reading_valid(raw, cfg, cur)
    return ur - np.asarray(u)[:, None], vr - np.asarray(v)[:, None], ok


# ------------------------------------------------------------------ currents <-> centroid


def test_centroid_of_known_currents():
    u, v = centroid_from_currents(1.0, 3.0, 2.0, 2.0)
    assert u == 0.5
    assert v == 0.0


def test_centroid_currents_round_trip():
    rng = np.random.default_rng(1)
    u = rng.uniform(-1, 1, 1000)
    v = rng.uniform(-1, 1, 1000)
    s = rng.uniform(100, 60000, 1000)
    xm, xp, ym, yp = currents_from_centroid(u, v, s)
    # Exact up to float64 rounding of a few operations on values ≤ 1 (eps = 2.2e-16).
    np.testing.assert_allclose(xp + xm, s, rtol=1e-15)
    np.testing.assert_allclose(yp + ym, s, rtol=1e-15)
    u2, v2 = centroid_from_currents(xm, xp, ym, yp)
    np.testing.assert_allclose(u2, u, rtol=0, atol=1e-15)
    np.testing.assert_allclose(v2, v, rtol=0, atol=1e-15)
    assert np.all(xm >= 0) and np.all(xp >= 0)


# ------------------------------------------------------------------ DLD, noise free


@pytest.mark.parametrize(
    ("bias", "ambient", "drift"), [(2000.0, 300.0, 0.0), (5000.0, 1234.0, 40.0), (0.0, 0.0, 0.0)]
)
def test_dld_removes_bias_and_ambient_exactly(bias, ambient, drift):
    rng = np.random.default_rng(2)
    u = rng.uniform(-0.8, 0.8, 50)
    v = rng.uniform(-0.8, 0.8, 50)
    cfg = LepdConfig(dark_bias=bias, ambient=ambient, ambient_drift=drift, noise=False)
    raw = simulate_dld_readings(u, v, 1.7, 1.0, 3, rng, cfg)
    bg = bias + ambient
    # The dark phases carry the background (and its linear drift) only.
    assert np.all(raw.dark1 == bg - drift / 2)
    assert np.all(raw.dark2 == bg + drift / 2)
    cur = dld_combine(raw)
    ideal = currents_from_centroid(u, v, signal_level(1.7, 1.0, cfg))
    for m, c in zip((cur.x_minus, cur.x_plus, cur.y_minus, cur.y_plus), ideal):
        # Only the rounding of the light phase remains: the integer background cancels exactly.
        assert np.all(m == np.rint(m))
        assert np.all(np.abs(m - c[:, None]) <= 0.5)
    # Bit-identical to the background-free sensor.
    ref = dld_combine(
        simulate_dld_readings(
            u, v, 1.7, 1.0, 3, rng, LepdConfig(dark_bias=0, ambient=0, noise=False)
        )
    )
    for name in lepd.CHANNELS:
        np.testing.assert_array_equal(getattr(cur, name), getattr(ref, name))


def test_dld_combine_formula():
    shape = (4, 1, 2)
    d1 = np.full(shape, 100, np.uint16)
    li = np.full(shape, 1000, np.uint16)
    d2 = np.full(shape, 103, np.uint16)
    cur = dld_combine(DldReadings(dark1=d1, light=li, dark2=d2))
    assert cur.x_plus.dtype == np.float32
    np.testing.assert_array_equal(cur.x_plus, np.full((1, 2), 1000 - 101.5, np.float32))


# ------------------------------------------------------------------ noise model


def test_reading_sigma_scaling():
    s = reading_sigma(np.array([1.5, 3.0, 3.0, 0.75]), np.array([1.0, 1.0, 2.0, 0.5]))
    np.testing.assert_allclose(s, [1.5e-3, 6e-3, 3e-3, 0.75e-3], rtol=1e-14)
    np.testing.assert_allclose(signal_level(3.0, 1.0), 10000.0, rtol=1e-14)
    # Corrected-current noise that yields σ_u = √2 σ_c / S at u = 0 with S = 40000.
    np.testing.assert_allclose(current_noise_sigma(0.0), 1.5e-3 * 40000 / np.sqrt(2), rtol=1e-14)


def test_single_reading_sigma_at_nominal_and_3m():
    rng = np.random.default_rng(3)
    n_s, n_r = 2000, 100
    u = rng.uniform(-0.8, 0.8, n_s)
    v = rng.uniform(-0.8, 0.8, n_s)
    n = n_s * n_r
    tol = 6 * _rel_se_sigma(n)  # 6 SE ≈ 0.95 % for 2e5 readings
    sig = {}
    for dist in (1.5, 3.0):
        du, dv, ok = _reading_residuals(u, v, dist, 1.0, n_r, seed=4)
        assert ok.all()
        expected = 1.5e-3 * (dist / 1.5) ** 2
        for d in (du, dv):
            assert abs(d.mean()) < 6 * expected / np.sqrt(n)  # unbiased centroid
            assert np.std(d, ddof=1) == pytest.approx(expected, rel=tol)
        sig[dist] = np.std(du, ddof=1)
    # distance² law: ratio of two independent σ estimates, relative SE √2 × 0.16 %.
    assert sig[3.0] / sig[1.5] == pytest.approx(4.0, rel=6 * np.sqrt(2) * _rel_se_sigma(n))
    # Intensity ×2 halves σ.
    du, _, _ = _reading_residuals(u, v, 3.0, 2.0, n_r, seed=5)
    assert np.std(du, ddof=1) == pytest.approx(3e-3, rel=tol)


def test_corrected_current_noise_budget():
    # σ of the corrected current (all phases + rounding) must equal current_noise_sigma.
    raw = simulate_dld_readings(
        np.zeros(1000), np.zeros(1000), 1.5, 1.0, 100, np.random.default_rng(6)
    )
    x = dld_combine(raw).x_plus
    assert np.std(x, ddof=1) == pytest.approx(
        current_noise_sigma(0.0), rel=6 * _rel_se_sigma(x.size)
    )
    assert x.mean() == pytest.approx(20000.0, abs=6 * 42.5 / np.sqrt(x.size))


def test_position_dependence_of_sigma():
    n_s, n_r = 1000, 100
    n = n_s * n_r
    tol = 6 * _rel_se_sigma(n)  # ≈ 1.3 %, well below the 28 % effect tested
    uniform = LepdConfig()
    physical = LepdConfig(uniform_sigma=False)
    for u0 in (0.0, 0.8):
        u = np.full(n_s, u0)
        du_uni, _, _ = _reading_residuals(u, u, 1.5, 1.0, n_r, seed=7, config=uniform)
        du_phy, _, _ = _reading_residuals(u, u, 1.5, 1.0, n_r, seed=8, config=physical)
        assert np.std(du_uni, ddof=1) == pytest.approx(1.5e-3, rel=tol)
        expected = 1.5e-3 * np.sqrt(1 + u0**2)
        assert np.std(du_phy, ddof=1) == pytest.approx(expected, rel=tol)
        assert centroid_sigma(u0, 1.5, 1.0, physical) == pytest.approx(expected, rel=1e-14)
        assert centroid_sigma(u0, 1.5, 1.0, uniform) == pytest.approx(1.5e-3, rel=1e-14)


# ------------------------------------------------------------------ averaging


def test_average_of_100_readings():
    rng = np.random.default_rng(9)
    n_s = 4000
    u = rng.uniform(-0.8, 0.8, n_s)
    v = rng.uniform(-0.8, 0.8, n_s)
    res = measure_sightings(u, v, 1.5, 1.0, 100, rng, chunk_sightings=1500)  # ragged last chunk
    assert len(res) == n_s
    assert res.valid.all()
    assert np.all(res.n_used == 100)
    np.testing.assert_allclose(res.sem_u, res.sigma_u / 10, rtol=1e-12)
    np.testing.assert_allclose(res.sem_v, res.sigma_v / 10, rtol=1e-12)
    # Means land on their own sighting (order preserved across chunks): |z| < 6.
    assert np.max(np.abs(res.u - u)) < 6 * 1.5e-4
    assert np.max(np.abs(res.v - v)) < 6 * 1.5e-4
    for err, s, sem in ((res.u - u, res.sigma_u, res.sem_u), (res.v - v, res.sigma_v, res.sem_v)):
        # σ of the mean = σ/10; 4000 sightings → relative SE 1.1 %, tolerance 5 %.
        assert np.std(err, ddof=1) == pytest.approx(1.5e-4, rel=0.05)
        assert np.sqrt(np.mean(sem**2)) == pytest.approx(np.std(err, ddof=1), rel=0.05)
        # Reported sample σ: each has relative sd 1/√198 = 7 %, mean of 4000 → 0.11 %; plus the
        # c4 bias of a sample σ (−0.25 % at n = 100). Tolerance 1 %.
        assert np.mean(s) == pytest.approx(1.5e-3, rel=0.01)


def test_average_readings_by_hand():
    u = np.array([[0.1, 0.2, 0.3, 9.0], [0.5, 0.5, 0.7, 0.9], [0.0, 1.0, 2.0, 3.0]])
    v = -u
    valid = np.array([[True, True, True, False], [True, True, True, True], [True] + [False] * 3])
    res = average_readings(u, v, valid, min_valid=2)
    np.testing.assert_allclose(res.u[:2], [0.2, 0.65], rtol=1e-14)
    np.testing.assert_allclose(res.v[:2], [-0.2, -0.65], rtol=1e-14)
    np.testing.assert_allclose(res.sigma_u[:2], [np.std(u[0, :3], ddof=1), np.std(u[1], ddof=1)])
    np.testing.assert_allclose(res.sem_u[1], np.std(u[1], ddof=1) / 2)
    np.testing.assert_array_equal(res.n_used, [3, 4, 1])
    np.testing.assert_array_equal(res.valid, [True, True, False])
    assert np.isnan(res.u[2]) and np.isnan(res.sigma_v[2]) and np.isnan(res.sem_u[2])
    res3 = average_readings(u, v, valid, min_valid=4)
    np.testing.assert_array_equal(res3.valid, [False, True, False])
    with pytest.raises(ValueError):
        average_readings(u, v, valid, min_valid=1)


# ------------------------------------------------------------------ rejection


def _flat_readings(light_value: int, bg: int = 2300) -> DldReadings:
    shape = (4, 2, 3)
    dark = np.full(shape, bg, np.uint16)
    return DldReadings(dark1=dark, light=np.full(shape, light_value, np.uint16), dark2=dark.copy())


def test_reading_valid_saturation_by_hand():
    raw = _flat_readings(20000)
    raw.light[1, 0, 1] = FS  # x+ saturated in reading (0, 1)
    raw.dark2[2, 1, 2] = FS  # a clipped dark phase corrupts the correction too
    raw.light[3, 1, 0] = FS - 1  # just below full scale: fine
    ok = reading_valid(raw)
    expected = np.ones((2, 3), bool)
    expected[0, 1] = expected[1, 2] = False
    np.testing.assert_array_equal(ok, expected)


def test_reading_valid_too_dark_by_hand():
    cfg = LepdConfig()
    raw = _flat_readings(2300 + 500)  # x+ + x− = 1000 = min_signal: accepted
    assert reading_valid(raw, cfg).all()
    raw.light[0, 0, 0] = 2300 + 499  # x sum 999
    raw.light[3, 1, 2] = 2300 + 499  # y sum 999
    ok = reading_valid(raw, cfg)
    assert not ok[0, 0] and not ok[1, 2]
    assert ok.sum() == 4


def test_saturated_and_dark_sightings_rejected():
    rng = np.random.default_rng(10)
    # u = 0.8: light x+ = bias + ambient + 0.9 S. At 0.9 m S = 111 111 → always saturated;
    # at 1.1318 m the mean sits at full scale → about half saturated; at 12 m S = 625 < 1000
    # (the sum has σ ≈ 60 counts, so 1000 is 6 σ away).
    u = np.array([0.8, 0.8, 0.8, 0.0])
    d = np.array([0.9, 1.5 * np.sqrt(40000 * 0.9 / (FS - 2300)), 12.0, 1.5])
    res = measure_sightings(u, np.zeros(4), d, 1.0, 100, rng)
    np.testing.assert_array_equal(res.valid, [False, True, False, True])
    assert res.n_used[0] == 0 and res.n_used[2] == 0 and res.n_used[3] == 100
    assert 20 < res.n_used[1] < 80
    assert np.isnan(res.u[0]) and np.isnan(res.u[2])

    raw = simulate_dld_readings(u, np.zeros(4), d, 1.0, 100, np.random.default_rng(11))
    cur = dld_combine(raw)
    ok = reading_valid(raw, corrected=cur)
    np.testing.assert_array_equal(ok[1], raw.light[1, 1] < FS)  # x+ is the saturating current
    ur, vr = cur.centroid()
    # Rejected readings are never used: poisoning them changes nothing.
    ur_poison = np.where(ok, ur, 1e9)
    avg = average_readings(ur_poison, vr, ok)
    assert avg.u[1] == pytest.approx(np.mean(ur[1][ok[1]].astype(np.float64)), rel=1e-12)
    assert avg.n_used[1] == ok[1].sum()


def test_sighting_with_too_few_valid_readings_flagged():
    cfg = LepdConfig(min_valid_readings=60)
    d = 1.5 * np.sqrt(40000 * 0.9 / (FS - 2300))  # about half the readings saturate
    res = measure_sightings([0.8], [0.0], d, 1.0, 100, np.random.default_rng(12), cfg)
    assert 20 < res.n_used[0] < 60
    assert not res.valid[0]
    assert np.isnan(res.u[0])


# ------------------------------------------------------------------ quantization


def test_quantization_clips_instead_of_wrapping():
    cfg = LepdConfig(dark_bias=0.0, ambient=0.0)  # dark phases at 0 → noise goes negative
    rng = np.random.default_rng(13)
    raw = simulate_dld_readings([0.8, 0.0], [0.0, 0.0], [0.9, 1.5], 1.0, 200, rng, cfg)
    for phase in (raw.dark1, raw.light, raw.dark2):
        assert phase.dtype == np.uint16 and phase.shape == (4, 2, 200)
    # Negative values are clipped to 0, not wrapped to ~65535.
    assert raw.dark1.min() == 0 and raw.dark1.max() < 1000
    assert raw.dark2.min() == 0 and raw.dark2.max() < 1000
    # Over-range values are clipped at full scale: the saturated x+ is exactly 65535.
    assert np.all(raw.light[1, 0] == FS)
    assert raw.light[:, 1].max() < FS
    cur = dld_combine(raw)
    assert np.all(cur.x_plus * 2 == np.rint(cur.x_plus * 2))  # multiples of 1/2 count


def test_quantization_12_bit():
    cfg = LepdConfig(adc_bits=12, signal_nominal=2000.0, sigma_nominal=1e-2, read_noise=1.0)
    assert cfg.full_scale == 4095
    raw = simulate_dld_readings(
        [0.5, 0.9], [0.0, 0.0], [1.5, 1.1], 1.0, 100, np.random.default_rng(14), cfg
    )
    assert raw.light.max() == 4095  # sighting 1: x+ = 2300 + 0.95·3719 > 4095
    assert raw.light[:, 0].max() < 4095
    ok = reading_valid(raw, cfg)
    assert ok[0].all() and not ok[1].any()


# ------------------------------------------------------------------ configuration and inputs


@pytest.mark.parametrize(
    "kwargs",
    [
        {"adc_bits": 17},
        {"adc_bits": 0},
        {"dark_bias": -1.0},
        {"dark_bias": 65000.0, "ambient": 600.0},
        {"signal_nominal": 0.0},
        {"reference_distance_m": -1.5},
        {"min_valid_readings": 1},
        {"ambient": 10.0, "ambient_drift": 40.0},
        {"sigma_nominal": 1e-6},  # below the read-noise + rounding floor
        {"sigma_nominal": float("nan")},
    ],
)
def test_config_validation(kwargs):
    with pytest.raises(ValueError):
        LepdConfig(**kwargs)


def test_config_frozen_and_noise_off_allows_zero_sigma():
    cfg = LepdConfig(sigma_nominal=0.0, read_noise=0.0, noise=False)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.adc_bits = 12  # type: ignore[misc]
    assert LepdConfig().full_scale == FS


def test_input_validation():
    rng = np.random.default_rng(15)
    with pytest.raises(ValueError):
        simulate_dld_readings([1.2], [0.0], 1.5, 1.0, 10, rng)
    with pytest.raises(ValueError):
        simulate_dld_readings([0.0], [0.0], 0.0, 1.0, 10, rng)
    with pytest.raises(ValueError):
        simulate_dld_readings([0.0], [0.0], 1.5, 1.0, 0, rng)
    with pytest.raises(ValueError):
        DldReadings(dark1=np.zeros((4, 1, 1)), light=np.zeros((4, 1, 1)), dark2=np.zeros((4, 1, 1)))


def test_reproducible_with_seed():
    a = measure_sightings([0.1, -0.3], [0.2, 0.0], 1.5, 1.0, 50, np.random.default_rng(16))
    b = measure_sightings([0.1, -0.3], [0.2, 0.0], 1.5, 1.0, 50, np.random.default_rng(16))
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.sigma_v, b.sigma_v)


def test_average_currents_removes_the_ratio_bias_of_the_mean_centroid():
    """Far away (4 m: sigma 0.011 per reading) the mean of the per-reading centroids is
    magnified by 1 + sigma²/(1 + u²) (5.7e-5 at u = 0.9), the centroid of the summed currents
    is not: 20,000 sightings of 100 readings give a standard error of 7.6e-6 on the mean, so
    the old average is 7 SE off and the new one within 4 SE of the truth."""
    rng = np.random.default_rng(11)
    n, u0, d = 20000, 0.9, 4.0
    raw = lepd.simulate_dld_readings(np.full(n, u0), np.full(n, -u0), d, 1.0, 100, rng)
    cur = lepd.dld_combine(raw)
    ok = lepd.reading_valid(raw, None, cur)
    old = average_readings(*cur.centroid(), ok, 10)
    new = lepd.average_currents(cur, ok, 10)
    assert new.valid.all() and np.array_equal(new.sem_u, old.sem_u)
    s = lepd.reading_sigma(d, 1.0)
    predicted = u0 * s**2 / (1 + u0**2)
    se = np.std(new.u) / np.sqrt(n)
    assert abs(np.mean(old.u) - u0 - predicted) < 4 * se
    assert np.mean(old.u) - u0 > 5 * se
    assert abs(np.mean(new.u) - u0) < 4 * se
    assert abs(np.mean(new.v) + u0) < 4 * se

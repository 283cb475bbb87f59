"""The simulated true head: identity distortion, agreement with the pinhole model, magnitudes of
machining errors and distortion, determinism and serialization; the true head of a goniometer
simulation read back and reused by static campaigns (``--head-truth-from``)."""

from __future__ import annotations

import numpy as np
import pytest

from hiball_graph import head as hd
from hiball_graph.simulate.head_truth import (
    Distortion,
    load_goniometer_truth,
    nominal_true_head,
    perturbed_head,
)


def _points(model, view, rng, n=200, d=1.0):
    uv = rng.uniform(-0.8, 0.8, size=(n, 2))
    o, u = hd.backproject(model, np.full(n, view), uv)
    return uv, o + d * u


def test_nominal_true_head_is_the_nominal_pinhole_model():
    rng = np.random.default_rng(0)
    true = nominal_true_head()
    for view in (0, 7, 20):
        uv, p = _points(hd.nominal_head(), view, rng)
        np.testing.assert_allclose(true.measure(np.full(len(p), view), p), uv, atol=1e-12)
    assert Distortion.none().is_identity


def test_perturbed_head_without_distortion_equals_its_pinhole_model():
    rng = np.random.default_rng(1)
    true = perturbed_head(np.random.default_rng(2), distortion_level=0.0)
    model = hd.model_from_geometry(true.geometry)
    uv, p = _points(model, 11, rng)
    np.testing.assert_allclose(true.measure(np.full(len(p), 11), p), uv, atol=1e-12)


def test_machining_errors_have_the_documented_size():
    heads = [perturbed_head(np.random.default_rng(s)) for s in range(20)]
    nom = hd.nominal_geometry()
    dl = np.concatenate([h.geometry.lens_centres - nom.lens_centres for h in heads]).ravel()
    ds = np.concatenate([h.geometry.sensor_centres - nom.sensor_centres for h in heads]).ravel()
    # 360 draws of N(0, 0.2 mm): the sample σ is within ±15 % (4 standard errors of σ).
    assert 0.17e-3 < np.std(dl) < 0.23e-3 and 0.17e-3 < np.std(ds) < 0.23e-3
    scale = np.concatenate(
        [np.linalg.norm(h.geometry.sensor_u_axes, axis=1) / hd.HALF_WIDTH_M for h in heads]
    )
    assert 0.006 < np.std(scale) < 0.014


def test_distortion_magnitude_and_smoothness():
    """Level 1: distortion up to ~1e-3..1e-2 (mostly affine for secondary views); a pinhole
    view-wise affine fit leaves a residual of a few 1e-4 (a few times the ~1e-4 noise floor)."""
    rng = np.random.default_rng(3)
    true = perturbed_head(np.random.default_rng(4))
    model = hd.model_from_geometry(true.geometry)
    residuals = []
    for view in range(hd.N_VIEWS):
        uv, p = _points(model, view, rng, n=400)
        m = true.measure(np.full(len(p), view), p)
        A = np.c_[uv, np.ones(len(uv))]
        coef, *_ = np.linalg.lstsq(A, m - uv, rcond=None)
        residuals.append(m - uv - A @ coef)
    rms = float(np.sqrt(np.mean(np.concatenate(residuals) ** 2)))
    assert 1e-4 < rms < 1e-3


def test_perturbed_head_is_deterministic_and_distortion_round_trips():
    a = perturbed_head(np.random.default_rng(9))
    b = perturbed_head(np.random.default_rng(9))
    np.testing.assert_array_equal(a.geometry.lens_centres, b.geometry.lens_centres)
    back = Distortion.from_dict(a.distortion.to_dict())
    uv = np.random.default_rng(0).uniform(-1, 1, (50, 2))
    views = np.arange(50) % 26
    np.testing.assert_array_equal(back.apply(views, uv), a.distortion.apply(views, uv))


# -- the true head of a goniometer simulation, reused by static campaigns (--head-truth-from) ----
@pytest.fixture(scope="module")
def gonio_dir(tmp_path_factory):
    """A small noise-free goniometer simulation (3 views, 1 deg step) written to disk."""
    from hiball_graph.simulate import goniometer as gsim

    opts = gsim.GoniometerOptions(step_deg=1.0, seed=5, views=(0, 7, 20), noise=False)
    sim = gsim.simulate_goniometer(opts)
    out = tmp_path_factory.mktemp("gonio") / "gonio"
    gsim.write_goniometer_datasets(sim, out, "test-gonio")
    return out, sim


def test_true_head_option_reproduces_goniometer_measurements_exactly(gonio_dir):
    """Noise-free sightings through ``--head-truth-from`` equal the goniometer's readings to rounding:
    project_head of the true pinhole (head_truth.json) then the true distortion."""
    from hiball_graph.simulate.goniometer import led_in_head
    from hiball_graph.simulate.static import StaticOptions, _true_head

    out, sim = gonio_dir
    p_H = led_in_head(sim.azimuth, sim.elevation, sim.distance, sim.options.axis_offset_m)
    for path in (out, out / "truth"):  # OUT or OUT/truth
        head = _true_head(StaticOptions(true_head_path=str(path)), np.random.default_rng(0))
        geometry, measure = head.geometry, head.measure
        np.testing.assert_array_equal(geometry.lens_centres, sim.true_head.geometry.lens_centres)
        uv = measure(sim.view, p_H)
        assert len(uv) > 300
        np.testing.assert_array_equal(sim.uv, sim.uv_true)  # noise-free readings
        np.testing.assert_allclose(uv, sim.uv, rtol=0, atol=1e-13)
    # the distortion matters (~1e-3): the undistorted pinhole alone is far from the readings
    pinhole = load_goniometer_truth(out).pinhole
    assert np.abs(hd.project_head(pinhole, sim.view, p_H).uv - sim.uv).max() > 1e-4


def test_true_head_option_in_a_static_simulation(gonio_dir, tmp_path):
    """A validation set simulated with --head-truth-from: its truth holds the goniometer's true pinhole,
    and its measurements agree with that head (distorted) within the noise, not with the nominal."""
    from hiball_graph.cli import main
    from hiball_graph.dataset import load_dataset

    out, _ = gonio_dir
    dest = tmp_path / "val"
    argv = ["simulate", "validation", "-o", str(dest), "--rows", "14", "--strips", "5"]
    assert main([*argv, "--poses", "20", "--seed", "2", "--head-truth-from", str(out)]) == 0
    bad = [
        "--poses",
        "10",
        "--overwrite",
        "--head-truth-from",
        str(out),
        "--head-truth",
        "perturbed",
    ]
    assert main([*argv, *bad]) == 2
    truth = load_dataset(dest / "truth")
    assert truth.metadata["true_head"] == "goniometer truth"
    assert truth.read_file("head_truth") == (out / "truth" / "head_truth.json").read_bytes()
    s = load_dataset(dest / "measurements").table("sightings")
    tp, tc = truth.table("truth_poses"), truth.table("truth_ceiling")
    from hiball_graph.geometry import rotation_from_quat

    R = rotation_from_quat(np.column_stack([tp[k] for k in ("qw", "qx", "qy", "qz")]))
    t = np.column_stack([tp[k] for k in "xyz"])
    leds = np.column_stack([tc[k] for k in "xyz"])
    i = np.searchsorted(tp["pose_id"], s["pose_id"])
    p_H = np.einsum("nji,nj->ni", R[i], leds[s["led_id"]] - t[i])
    uv = np.column_stack([s["u"], s["v"]])
    sem = np.column_stack([s["sigma_u"], s["sigma_v"]])
    gonio = load_goniometer_truth(out)
    chi = (uv - gonio.measure(s["view"], p_H)) / sem
    chi_nominal = (uv - hd.project_head(hd.nominal_head(), s["view"], p_H).uv) / sem
    assert len(chi) > 500
    assert 0.7 < np.sqrt(np.mean(chi**2)) < 1.5  # consistent with the goniometer's true head
    assert np.sqrt(np.mean(chi_nominal**2)) > 10  # and not with the nominal design


def test_load_goniometer_truth_rejects_other_truth(tmp_path):
    from hiball_graph.ceiling import CeilingLayout
    from hiball_graph.simulate.static import StaticOptions, simulate_static, write_static_datasets

    opts = StaticOptions(layout=CeilingLayout(14, 5), kind="validation", n_random_poses=3, seed=1)
    write_static_datasets(simulate_static(opts), tmp_path / "v", "test-v")
    with pytest.raises(ValueError, match="not the truth of a goniometer simulation"):
        load_goniometer_truth(tmp_path / "v")

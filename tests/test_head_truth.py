"""The simulated true head: identity distortion, agreement with the pinhole model, magnitudes of
machining errors and distortion, determinism and serialization."""

from __future__ import annotations

import numpy as np

from hiball_graph import head as hd
from hiball_graph.simulate.head_truth import Distortion, nominal_true_head, perturbed_head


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

"""Ceiling map comparison: id matching, Umeyama alignment, per-LED differences, ``hiball compare``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hiball_graph import cli
from hiball_graph.ceiling import CeilingLayout, nominal_map
from hiball_graph.compare import (
    CHI3_WITHIN_3SIGMA,
    MapMismatchError,
    align_maps,
    map_differences,
)
from hiball_graph.dataset import write_ceiling_csv
from hiball_graph.geometry import so3_exp

LAYOUT = CeilingLayout(n_rows=12, strips_per_row=4)


def _ceiling(seed: int = 0) -> np.ndarray:
    """A slightly non-planar grid (so the alignment is not only determined by a plane)."""
    rng = np.random.default_rng(seed)
    return nominal_map(LAYOUT) + rng.uniform(-5e-3, 5e-3, (LAYOUT.n_leds, 3))


def _motion():
    return so3_exp(np.array([0.02, -0.01, 0.3])), np.array([0.5, -0.2, 0.03])


def test_align_maps_recovers_a_rigid_motion_and_scale_exactly():
    A = _ceiling()
    R, t = _motion()
    s = 1.0 + 80e-6
    B = s * A @ R.T + t
    R_est, t_est, s_est = align_maps(A, B, with_scale=True)
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(t_est, t, atol=1e-12)
    assert s_est == pytest.approx(s, abs=1e-12)
    R_r, t_r, s_r = align_maps(A, A @ R.T + t)  # rigid: s stays 1
    assert s_r == 1.0
    np.testing.assert_allclose(R_r, R, atol=1e-12)
    np.testing.assert_allclose(t_r, t, atol=1e-12)


def test_align_maps_agrees_with_open3d():
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(2)
    A = _ceiling(1)
    R, t = _motion()
    B = A @ R.T + t + rng.normal(0, 1e-3, A.shape)
    pa = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(A))
    pb = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(B))
    corr = o3d.utility.Vector2iVector(np.stack([np.arange(len(A))] * 2, axis=1))
    for scaling in (False, True):
        est = o3d.pipelines.registration.TransformationEstimationPointToPoint(with_scaling=scaling)
        T = est.compute_transformation(pa, pb, corr)
        R_est, t_est, s_est = align_maps(A, B, with_scale=scaling)
        np.testing.assert_allclose(s_est * R_est, T[:3, :3], atol=1e-9)
        np.testing.assert_allclose(t_est, T[:3, 3], atol=1e-9)


def test_map_differences_per_led():
    A = _ceiling()
    R, t = _motion()
    ids = np.arange(LAYOUT.n_leds)
    B = A @ R.T + t
    # shuffled row order in B: matching is by id, not by row
    perm = np.random.default_rng(3).permutation(len(ids))
    d = map_differences(ids, A, ids[perm], B[perm])
    np.testing.assert_array_equal(d.ids, ids)
    assert d.max < 1e-12 and abs(d.scale_ppm) < 1e-6
    np.testing.assert_allclose(d.raw, B - A, atol=1e-15)
    assert d.raw_rms == pytest.approx(np.sqrt(np.mean(np.sum((B - A) ** 2, axis=1))))
    # one LED moved by 2 mm in z: after alignment it carries most of the difference; the fit
    # shifts and tilts by ~1/N of it (N = 384), which reaches ~1 % at the far corners.
    B2 = B.copy()
    B2[100, 2] += 2e-3
    d2 = map_differences(ids, A, ids, B2)
    assert int(d2.ids[np.argmax(d2.aligned_norm)]) == 100
    assert d2.aligned[100, 2] == pytest.approx(2e-3, rel=0.01)
    assert np.max(np.delete(d2.aligned_norm, 100)) < 2e-3 * 0.02
    assert d2.rms_axes[2] == pytest.approx(np.sqrt(np.mean(d2.aligned[:, 2] ** 2)))


def test_map_differences_sigma_fraction():
    rng = np.random.default_rng(4)
    A = _ceiling()
    ids = np.arange(LAYOUT.n_leds)
    sigma = np.full(A.shape, 0.1e-3)
    B = A + rng.normal(0, 1, A.shape) * np.sqrt(2) * sigma
    d = map_differences(ids, A, ids, B, sigma, sigma)
    # N = 1536 LEDs: the binomial sd of the fraction is sqrt(0.97 * 0.03 / 1536) = 0.0043
    assert d.within_3sigma == pytest.approx(CHI3_WITHIN_3SIGMA, abs=0.02)
    d_big = map_differences(ids, A, ids, B + rng.normal(0, 1e-3, A.shape), sigma, sigma)
    assert d_big.within_3sigma < 0.5
    assert map_differences(ids, A, ids, B).within_3sigma is None


def test_mismatched_ids_are_a_clear_error():
    A = _ceiling()
    ids = np.arange(LAYOUT.n_leds)
    with pytest.raises(MapMismatchError, match=r"3 LED id\(s\) of a.csv are missing from b.csv"):
        map_differences(ids, A, ids[:-3], A[:-3], name_a="a.csv", name_b="b.csv")
    with pytest.raises(MapMismatchError, match=r"1 LED id\(s\) of b.csv are missing from a.csv"):
        map_differences(ids[1:], A[1:], ids, A, name_a="a.csv", name_b="b.csv")
    d = map_differences(ids, A, ids[:-3], A[:-3], allow_partial=True)
    assert d.n_only_a == 3 and d.n_only_b == 0 and len(d.ids) == len(ids) - 3


def test_compare_command(tmp_path, capsys):
    A = _ceiling()
    R, t = _motion()
    ids = np.arange(LAYOUT.n_leds)
    s = 1.0 + 50e-6
    sigma = np.full(A.shape, 0.05e-3)
    write_ceiling_csv(tmp_path / "a.csv", ids, A, sigma)
    write_ceiling_csv(tmp_path / "b.csv", ids, s * A @ R.T + t, sigma)
    assert cli.main(["compare", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["similarity"]["scale_minus_1_ppm"] == pytest.approx(50.0, abs=1e-5)
    assert r["n_leds"] == LAYOUT.n_leds
    # the rigid alignment cannot absorb a 50 ppm scale: ~0.05 mm at 1 m from the centroid
    assert 1e-5 < r["aligned"]["max_m"] < 1e-4
    out = tmp_path / "rep"
    argv = ["compare", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"), "-o", str(out)]
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "s - 1 = 50.00 ppm" in text and "within 3 combined sigma" in text
    assert (out / "map_differences.png").stat().st_size > 1000
    assert len(json.loads((out / "compare.json").read_text())["per_led"]["led_id"]) == len(ids)
    write_ceiling_csv(tmp_path / "c.csv", ids[:-2], A[:-2])
    assert cli.main(["compare", str(tmp_path / "a.csv"), str(tmp_path / "c.csv")]) == 2
    err = capsys.readouterr().err
    assert "2 LED id(s)" in err and "missing from" in err and "c.csv" in err

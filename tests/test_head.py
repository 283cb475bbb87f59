"""Head model: pinhole == ray-plane intersection, Jacobians, tables, file round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hiball_graph.geometry import compose_perturbation, so3_exp
from hiball_graph.head import (
    N_VIEWS,
    VIEWS,
    CorrectionTable,
    HeadGeometry,
    HeadModelError,
    backproject,
    head_from_dict,
    head_to_dict,
    load_head,
    model_from_geometry,
    nominal_geometry,
    project,
    project_head,
    ray_plane_measurement,
    save_head,
)


def _perturbed_geometry(rng: np.random.Generator) -> HeadGeometry:
    """Machining-error geometry: 0.2 mm centre errors, tilted and non-orthogonal sensor axes."""
    g = nominal_geometry()
    u = g.sensor_u_axes * (1 + 0.02 * rng.standard_normal((6, 1))) + 1e-4 * rng.standard_normal(
        (6, 3)
    )
    v = g.sensor_v_axes * (1 + 0.02 * rng.standard_normal((6, 1))) + 1e-4 * rng.standard_normal(
        (6, 3)
    )
    return HeadGeometry(
        g.lens_centres + 2e-4 * rng.standard_normal((6, 3)),
        g.sensor_centres + 2e-4 * rng.standard_normal((6, 3)),
        u,
        v,
    )


def _points_in_view(model, view: int, n: int, rng: np.random.Generator) -> np.ndarray:
    o, d = backproject(model, np.full(n, view), rng.uniform(-0.95, 0.95, (n, 2)))
    return o + d * rng.uniform(0.3, 4.0, (n, 1))


def test_view_table_matches_spec():
    assert len(VIEWS) == N_VIEWS == 26
    assert VIEWS[:6] == tuple((k, k) for k in range(6))
    assert set(VIEWS[6:11]) == {(0, s) for s in range(1, 6)}
    assert (1, 5) in VIEWS and (1, 2) in VIEWS and (5, 4) in VIEWS and (5, 1) in VIEWS
    assert len(set(VIEWS)) == 26


@pytest.mark.parametrize("perturbed", [False, True])
def test_pinhole_equals_ray_plane_intersection(perturbed):
    rng = np.random.default_rng(1)
    geometry = _perturbed_geometry(rng) if perturbed else nominal_geometry()
    model = model_from_geometry(geometry)
    for view in range(N_VIEWS):
        p = _points_in_view(model, view, 200, rng)
        ref = ray_plane_measurement(geometry, np.full(200, view), p)
        got = project_head(model, np.full(200, view), p).uv
        # both are closed forms of the same intersection: agreement to rounding (|uv| ~ 1)
        assert np.max(np.abs(ref - got)) < 1e-12


def test_nominal_model_properties():
    model = model_from_geometry(nominal_geometry())
    assert np.allclose(model.alpha, model.beta)
    assert np.allclose(model.gamma, np.pi / 2)
    assert np.allclose(model.alpha[:6], 0.0362 / 0.0022)  # primary focal length / half-width
    assert np.all(np.abs(model.u0[6:]) + np.abs(model.v0[6:]) > 2.0)  # secondaries: far off


def test_projection_jacobians_match_central_differences():
    rng = np.random.default_rng(2)
    model = model_from_geometry(_perturbed_geometry(rng))
    n = 60
    views = rng.integers(0, N_VIEWS, n)
    R = so3_exp(0.3 * rng.standard_normal((n, 3)))
    t = rng.normal(0, 1.0, (n, 3))
    p_H = np.concatenate([_points_in_view(model, int(v), 1, rng) for v in views])
    p_W = np.einsum("nij,nj->ni", R, p_H) + t
    proj = project(model, views, R, t, p_W, jacobians=True)
    h = 1e-6
    J_pose = np.zeros((n, 2, 6))
    for k in range(6):
        xi = np.zeros((n, 6))
        xi[:, k] = h
        Rp, tp = compose_perturbation(R, t, xi)
        Rm, tm = compose_perturbation(R, t, -xi)
        up = project(model, views, Rp, tp, p_W).uv
        um = project(model, views, Rm, tm, p_W).uv
        J_pose[:, :, k] = (up - um) / (2 * h)
    J_point = np.zeros((n, 2, 3))
    for k in range(3):
        d = np.zeros((n, 3))
        d[:, k] = h
        J_point[:, :, k] = (
            project(model, views, R, t, p_W + d).uv - project(model, views, R, t, p_W - d).uv
        ) / (2 * h)
    # central differences with h = 1e-6: truncation ~h^2 * |d3u| and rounding ~1e-16 / h
    scale_pose = np.abs(proj.J_pose).max()
    scale_point = np.abs(proj.J_point).max()
    assert np.max(np.abs(J_pose - proj.J_pose)) < 1e-6 * scale_pose
    assert np.max(np.abs(J_point - proj.J_point)) < 1e-6 * scale_point


def test_pose_jacobian_agrees_with_gtsam():
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(3)
    model = model_from_geometry(nominal_geometry())
    view = 7
    R = so3_exp(0.2 * rng.standard_normal(3))
    t = np.array([1.0, 2.0, -1.3])
    p_W = (R @ _points_in_view(model, view, 1, rng)[0]) + t
    R_hc, t_hc = model.head_from_camera(view)
    body = gtsam.Pose3(gtsam.Rot3(R_hc), t_hc)
    K = gtsam.Cal3_S2(*model.calibration(view))
    proj = project(model, [view], R[None], t[None], p_W[None], jacobians=True)
    noise = gtsam.noiseModel.Unit.Create(2)
    f = gtsam.GenericProjectionFactorCal3_S2(
        proj.uv[0], noise, gtsam.symbol("x", 0), gtsam.symbol("l", 0), K, body
    )
    values = gtsam.Values()
    values.insert(gtsam.symbol("x", 0), gtsam.Pose3(gtsam.Rot3(R), t))
    values.insert(gtsam.symbol("l", 0), p_W)
    assert np.linalg.norm(f.unwhitenedError(values)) < 1e-12
    lin = f.linearize(values)
    A, _ = lin.jacobian()
    # GTSAM's error is (predicted - measured): its Jacobian equals ours exactly
    assert np.allclose(A[:, :6], proj.J_pose[0], atol=1e-9)
    assert np.allclose(A[:, 6:], proj.J_point[0], atol=1e-9)


def test_correction_table_round_trip_exact():
    rng = np.random.default_rng(4)
    # a smooth field with slope well below 1 (physical tables are ~1e-2)
    g = np.linspace(-1, 1, 25)
    U, V = np.meshgrid(g, g)
    table = CorrectionTable(3, 1.0, 0.02 * U**3 - 0.01 * V, 0.015 * U * V + 0.005)
    m = rng.uniform(-1, 1, (2000, 2))
    ideal = table.to_ideal(m)
    assert np.max(np.abs(ideal - m)) > 1e-3  # the table does something
    assert np.max(np.abs(table.to_measured(ideal) - m)) < 1e-9
    assert np.max(np.abs(table.to_ideal(table.to_measured(m)) - m)) < 1e-9


def test_table_interpolates_nodes_exactly():
    rng = np.random.default_rng(5)
    du, dv = rng.normal(0, 0.01, (2, 25, 25))
    table = CorrectionTable(0, 1.0, du, dv)
    g = np.linspace(-1, 1, 25)
    iu, iv = 7, 19
    off = table.offset(np.array([[g[iu], g[iv]]]))
    assert np.allclose(off[0], [du[iv, iu], dv[iv, iu]], atol=1e-15)


def test_head_file_round_trip(tmp_path):
    rng = np.random.default_rng(6)
    model = model_from_geometry(_perturbed_geometry(rng))
    tables = tuple(
        CorrectionTable(v, d, rng.normal(0, 1e-3, (25, 25)), rng.normal(0, 1e-3, (25, 25)))
        for v in (0, 5)
        for d in (0.6, 1.4)
    )
    model = model.with_tables(tables)
    path = tmp_path / "head.json"
    save_head(model, path)
    back = load_head(path)
    for name in ("lens_centres", "alpha", "beta", "gamma", "u0", "v0", "roll"):
        assert np.array_equal(getattr(back, name), getattr(model, name)), name
    assert np.allclose(back.sensor_rotations, model.sensor_rotations, atol=1e-15)
    assert len(back.tables) == 4
    views = np.array([0, 0, 5, 9])
    uv = rng.uniform(-0.8, 0.8, (4, 2))
    assert np.allclose(
        back.ideal_from_measured(views, uv, 1.0), model.ideal_from_measured(views, uv, 1.0)
    )
    assert np.allclose(
        model.measured_from_ideal(views, model.ideal_from_measured(views, uv, 1.0), 1.0),
        uv,
        atol=1e-12,
    )


@pytest.mark.parametrize(
    ("mutate", "needle"),
    [
        (lambda d: d.update(version=2), "version"),
        (lambda d: d["views"][4].pop("alpha"), "views[4]: missing field 'alpha'"),
        (lambda d: d["views"][3].update(u0=float("nan")), "views[3], field 'u0'"),
        (lambda d: d["lenses"][2].update(centre_m=[0.0, 0.0]), "lenses[2], field 'centre_m'"),
        (lambda d: d["views"][2].update(sensor=4), "views[2]"),
        (lambda d: d.update(model="fancy"), "model"),
    ],
)
def test_head_file_errors_name_the_field(tmp_path, mutate, needle):
    data = head_to_dict(model_from_geometry(nominal_geometry()))
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(HeadModelError, match=None) as info:
        load_head(path)
    assert needle in str(info.value)
    assert "bad.json" in str(info.value)


def test_head_from_dict_accepts_its_own_output():
    model = model_from_geometry(nominal_geometry())
    back = head_from_dict(json.loads(json.dumps(head_to_dict(model))))
    assert np.allclose(back.view_rotations, model.view_rotations)

"""Head models compared at tracking distances (``intrinsics.downstream``): a model that fits the
goniometer as well as another but is wrong at 1.3-2.5 m cannot look fine."""

from __future__ import annotations

import numpy as np
import pytest

from hiball_graph import head as hd
from hiball_graph.intrinsics import DEFAULT_MODEL
from hiball_graph.intrinsics.calibrate import (
    GoniometerData,
    IntrinsicsOptions,
    calibrate_intrinsics,
)
from hiball_graph.intrinsics.downstream import (
    compare_at_tracking_distances,
    predicted_uv,
    tracking_distance_markdown,
    tracking_points,
)
from hiball_graph.simulate import goniometer as gsim

VIEWS = (0, 6, 13, 20)  # four views on four lenses keep the fits at ~1 s each


def test_one_default_model_in_the_api_and_the_cli():
    from hiball_graph.cli import build_parser

    assert IntrinsicsOptions().model == DEFAULT_MODEL == "revised+axis"
    args = build_parser()[0].parse_args(["intrinsics", "g", "-o", "o"])
    assert args.model == DEFAULT_MODEL


def test_a_lateral_led_offset_reads_back_in_mm():
    """Each LED moved 1 mm across its ray: the difference reads 1 mm at the LED (to the
    curvature of the projection over 1 mm at >= 1.3 m, < 1 %)."""
    head = hd.nominal_head()
    pts = tracking_points(head, views=(0, 9, 21))
    rays = pts.p_H - head.lens_centres[hd.VIEW_LENS[pts.views]]
    across = np.cross(rays, [0.3, 0.5, 0.8])
    across /= np.linalg.norm(across, axis=1, keepdims=True)
    # the offset perpendicular to the optical axis, so that the depth is unchanged
    axis = head.view_rotations[pts.views][:, 2, :]  # camera z in H (rows of camera_from_head)
    across -= np.einsum("ij,ij->i", across, axis)[:, None] * axis
    across /= np.linalg.norm(across, axis=1, keepdims=True)

    def moved(views, p_H):
        return predicted_uv(head, views, p_H + 1e-3 * across)

    check = compare_at_tracking_distances({"m": head}, "m", moved, pts)
    d = check["vs_truth"]["m"]
    assert d.rms_mm == pytest.approx(1.0, rel=0.01) and d.max_mm == pytest.approx(1.0, rel=0.02)
    assert check["vs_reference"] == {}


@pytest.fixture(scope="module")
def fits():
    """revised and revised+axis on a goniometer rig with a 0.5 mm axis offset, and on one
    without, same head and seed."""
    out = {}
    for offset in (5e-4, 0.0):
        opts = gsim.GoniometerOptions(step_deg=0.5, views=VIEWS, axis_offset_m=offset, seed=11)
        sim = gsim.simulate_goniometer(opts)
        data = GoniometerData(sim.view, sim.azimuth, sim.elevation, sim.distance, sim.uv, sim.sem)
        res = {
            m: calibrate_intrinsics(data, hd.nominal_head(), IntrinsicsOptions(model=m))
            for m in ("revised", "revised+axis")
        }
        out[offset] = (sim, res)
    return out


def test_an_axis_offset_hidden_at_the_goniometer_shows_at_tracking_distances(fits):
    sim, res = fits[5e-4]
    # at the goniometer the two models are indistinguishable: same residuals with tables,
    # in-sample and on held-out readings (2-fold)
    a, b = res["revised"], res["revised+axis"]
    assert a.stats_tables.rms == pytest.approx(b.stats_tables.rms, rel=0.01)
    assert a.stats_tables_holdout.rms == pytest.approx(b.stats_tables_holdout.rms, rel=0.01)
    heads = {m: r.head for m, r in res.items()}
    pts = tracking_points(heads["revised+axis"], views=VIEWS)
    check = compare_at_tracking_distances(heads, "revised+axis", sim.true_head.measure, pts)
    wrong, right = check["vs_truth"]["revised"], check["vs_truth"]["revised+axis"]
    between = check["vs_reference"]["revised"]
    # measured: revised 7.7e-4 (0.14 mm at the LED), revised+axis 1.2e-4 (0.02 mm)
    assert wrong.rms_uv > 4 * right.rms_uv and wrong.rms_mm > 0.08
    # without the truth, the difference between the models shows it (it is the wrong one's error)
    assert between.rms_uv == pytest.approx(wrong.rms_uv, rel=0.25)
    assert between.rms_over_sigma > 0.25  # a quarter of a sighting's sigma, on every sighting
    md = tracking_distance_markdown(check, "revised+axis")
    assert "At tracking distances (1.3, 1.9, 2.5 m)" in md and md.count("\n| revised") == 3


def test_without_an_axis_offset_the_models_agree(fits):
    sim, res = fits[0.0]
    heads = {m: r.head for m, r in res.items()}
    pts = tracking_points(heads["revised+axis"], views=VIEWS)
    check = compare_at_tracking_distances(heads, "revised+axis", sim.true_head.measure, pts)
    # measured 4e-6: 1/20 of the models' common error vs truth (~1e-4, the noise of the fit)
    assert check["vs_reference"]["revised"].rms_uv < 0.2 * check["vs_truth"]["revised"].rms_uv
    assert abs(res["revised+axis"].axis_offset_m) < 20e-6

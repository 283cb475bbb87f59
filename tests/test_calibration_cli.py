"""End to end: ``hiball simulate campaign`` -> ``hiball calibrate`` -> every output read back;
and a head with correction tables through ``campaign_from_dataset``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hiball_graph.calibration.problem import campaign_from_dataset
from hiball_graph.calibration.solve import CalibrationOptions, calibrate
from hiball_graph.ceiling import CeilingLayout, nominal_map
from hiball_graph.cli import main
from hiball_graph.dataset import load_dataset, read_ceiling_covariance_csv, read_ceiling_csv
from hiball_graph.head import N_VIEWS, CorrectionTable, load_head


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """A small simulated campaign on disk (16 rows x 4 strips = 512 LEDs, 14 bar positions)."""
    root = tmp_path_factory.mktemp("camp")
    args = ["-o", str(root / "camp"), "--rows", "16", "--strips", "4", "--positions", "14"]
    rc = main(["simulate", "campaign", *args, "--seed", "3"])
    assert rc == 0
    return root / "camp"


@pytest.mark.slow
def test_calibrate_command_writes_readable_outputs(campaign, tmp_path):
    out = tmp_path / "cal"
    rc = main(["calibrate", str(campaign), "-o", str(out), "--quiet"])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    assert report["format"] == "hiball-calibration-report" and report["usable"]
    assert report["grade"] in "ABC"
    n = report["leds"]["total"]
    assert n == 512 and report["sightings"]["used"] > 0
    assert report["solver"]["final_cost"] < report["solver"]["initial_cost"]
    assert report["bar"]["max_mm"] < report["bar"]["initial_max_mm"]
    assert report["bar"]["scale_sigma"] > 0
    frame = report["leds"]["frame"]
    assert len(frame["origin_sigma_mm"]) == 3 and len(frame["axes_sigma_mrad"]) == 3
    assert "leds_shape" in report["truth"]  # truth found beside the measurements
    assert report["prediction"]["n_poses"] > 50 and report["bar"]["in_sample"]["n_positions"] == 14

    ids, xyz, sig = read_ceiling_csv(out / "ceiling.csv", require_contiguous=True)
    _, xyz_s, sig_s = read_ceiling_csv(out / "ceiling_shape_sigma.csv", require_contiguous=True)
    assert len(ids) == n and sig is not None and np.all(sig > 0)
    assert np.all(sig >= sig_s)  # a world sigma is never below the shape sigma
    np.testing.assert_array_equal(xyz_s, xyz)  # same map, other sigma
    # the default world frame is the rigid fit onto the nominal map: no mean offset left
    nominal = nominal_map(CeilingLayout(n_rows=16, strips_per_row=4))
    np.testing.assert_allclose(xyz[np.argsort(ids)].mean(axis=0), nominal.mean(axis=0), atol=1e-9)
    seen = np.median(sig_s, axis=0)
    assert np.all(seen < 1e-3)  # sub-mm shape sigma
    cids, n_poses, shape_cov, world_cov = read_ceiling_covariance_csv(
        out / "ceiling_covariance.csv"
    )
    np.testing.assert_array_equal(cids, ids)
    np.testing.assert_allclose(np.sqrt(np.einsum("nii->ni", shape_cov)), sig_s, rtol=1e-12)
    assert np.all(np.sqrt(np.einsum("nii->ni", world_cov)) <= sig * (1 + 1e-12))
    few, many = n_poses <= 1, n_poses >= 3  # LEDs that one pose saw are the weakest
    assert few.any() and np.median(sig_s[few, 2]) > 3 * np.median(sig_s[many, 2])
    names = ("residual_histogram", "residual_review", "per_view_rms", "per_pose_rms")
    for name in (*names, "led_sigma_z", "cost", "truth_error_map"):
        assert (out / f"{name}.png").stat().st_size > 1000, name

    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(out / "ceiling.ply"))
    pts = np.asarray(pcd.points)
    assert pts.shape == (n, 3)
    np.testing.assert_allclose(
        pts, xyz[np.argsort(ids)], atol=1e-6
    )  # open3d may keep float32 in the PLY

    # `rerun rrd verify` exits 0 on garbage (docs/system.md: library notes): read the chunks back instead
    import rerun as rr

    chunks = {}
    for c in rr.chunk.RrdReader(str(out / "calibration.rrd")).stream():
        chunks.setdefault(c.entity_path, []).append(c)
    for ent in (
        "/world/leds/nominal",
        "/world/leds/calibrated",
        "/plots/cost/pass_0",
        "/world/poses/solved",
        "/review/worst_sightings",
    ):
        assert ent in chunks, sorted(chunks)
    rb = chunks["/world/leds/calibrated"][0].to_record_batch()
    positions = rb.column("Points3D:positions").to_pylist()[0]
    assert len(positions) == n
    np.testing.assert_allclose(np.array(positions), xyz[np.argsort(ids)], atol=1e-6)
    costs = sum(
        c.num_rows
        for e, cs in chunks.items()
        if e.startswith("/plots/cost/pass_") and e != "/plots/cost/pass_start"
        for c in cs
        if not c.is_static
    )
    assert costs == len(report["solver"]["cost_per_iteration"])
    first = report["review"]["worst_sightings"][0]["sighting_id"]
    rb = chunks["/review/worst_sightings"][0].to_record_batch()
    assert rb.column("WorstSighting:sighting_id").to_pylist()[0][0] == first


def test_a_calibration_that_is_not_usable_leaves_no_map_unless_forced(campaign, tmp_path):
    """The user's head model is not the head that measured (machined differently by ~0.2 mm,
    1 % in scale): the calibration cannot fit, it is not usable, and no map is written, only
    the report saying why; --force writes the map with every covariance inflated by the misfit
    (k = whitened RMS), and the report still says not usable."""
    from hiball_graph.head import model_from_geometry, save_head
    from hiball_graph.simulate.head_truth import perturbed_head

    wrong = model_from_geometry(perturbed_head(np.random.default_rng(1)).geometry)
    save_head(wrong, tmp_path / "wrong_head.json")
    out = tmp_path / "cal"
    argv = ["calibrate", str(campaign), "-o", str(out), "-q", "--no-plots", "--no-rrd"]
    argv += ["--head", str(tmp_path / "wrong_head.json")]
    assert main(argv) == 1
    report = json.loads((out / "report.json").read_text())
    assert not report["usable"] and report["grade"] == "D"
    assert report["map_written"]["written"] is False
    for name in ("ceiling.csv", "ceiling_shape_sigma.csv", "ceiling_covariance.csv", "ceiling.ply"):
        assert not (out / name).exists(), name
    assert main([*argv, "--force", "--overwrite"]) == 1
    report = json.loads((out / "report.json").read_text())
    k = report["map_written"]["covariance_inflation"]
    assert not report["usable"] and report["map_written"]["written"] and k > 2
    assert k == pytest.approx(report["sightings"]["whitened_rms"])
    _, _, sig = read_ceiling_csv(out / "ceiling.csv")
    _, _, sig_s = read_ceiling_csv(out / "ceiling_shape_sigma.csv")
    assert np.all(sig >= sig_s) and np.median(sig_s) > 2e-5


def test_a_failed_solve_writes_its_report_with_the_reason(campaign, tmp_path, monkeypatch, capsys):
    from hiball_graph.calibration import solve
    from hiball_graph.calibration.optimize import CalibrationFailed
    from hiball_graph.calibration.result import IterationRecord

    def failing(data, options, progress=None):
        raise CalibrationFailed(
            "non-finite cost (inf) at solve pass 0, iteration 3", (IterationRecord(0, 0, 1.0, 0.0),)
        )

    monkeypatch.setattr(solve, "calibrate", failing)
    out = tmp_path / "cal"
    assert main(["calibrate", str(campaign), "-o", str(out), "-q"]) == 1
    report = json.loads((out / "report.json").read_text())
    assert report["grade"] == "D" and not report["usable"]
    assert "non-finite cost" in report["failed"] and report["solver"]["cost_per_iteration"]
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["report.json"]
    err = capsys.readouterr().err
    assert "solver failed: non-finite cost" in err and "Traceback" not in err


class _WithMeasuredUV:
    """A loaded dataset whose sightings table carries other (u, v): the readings of a head
    with correction tables (duck-typed: ``campaign_from_dataset`` only reads tables)."""

    def __init__(self, dataset, uv):
        self._d, self._uv = dataset, uv

    def __getattr__(self, name):
        return getattr(self._d, name)

    def table(self, name):
        t = self._d.table(name)
        if name != "sightings":
            return t
        t = dict(t)
        t["u"], t["v"] = self._uv[:, 0].copy(), self._uv[:, 1].copy()
        return t


def test_head_with_correction_tables_through_campaign_from_dataset(campaign):
    """A head with a smooth distortion table per view: readings made 'measured' with the
    inverse tables give, through campaign_from_dataset, the ideal (u, v) back to 1e-12, and the
    same calibration as the table-free original (to 1e-9 m); without the tables they differ."""
    ds = load_dataset(campaign / "measurements")
    head = load_head(ds.file_path("head"))
    g = np.linspace(-1, 1, 25)
    U, V = np.meshgrid(g, g)  # [iv, iu]
    tables = tuple(
        CorrectionTable(v, 1.35, 2e-3 * (1 + v / N_VIEWS) * U * V, -1.5e-3 * (U**2 - V**2))
        for v in range(N_VIEWS)
    )
    head_t = head.with_tables(tables)
    plain = campaign_from_dataset(ds)
    s = ds.table("sightings")
    measured = head_t.measured_from_ideal(s["view"], np.column_stack([s["u"], s["v"]]))
    assert np.max(np.abs(measured - plain.uv)) > 1e-4  # the tables do something
    shim = _WithMeasuredUV(ds, measured)
    with_tables = campaign_from_dataset(shim, head=head_t)
    np.testing.assert_allclose(with_tables.uv, plain.uv, atol=1e-12)
    opts = CalibrationOptions(covariance="none")
    a = calibrate(plain, opts)
    b = calibrate(with_tables, opts)
    np.testing.assert_allclose(b.leds, a.leds, atol=1e-9)
    c = calibrate(campaign_from_dataset(shim, head=head), opts)  # tables ignored
    assert c.summary.whitened_rms > 2 * a.summary.whitened_rms

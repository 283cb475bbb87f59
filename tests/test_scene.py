"""Scenes: ``hiball simulate ... --scene OUT`` reads the true ceiling and head of OUT's truth."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from hiball_graph.cli import main
from hiball_graph.dataset import load_dataset
from hiball_graph.head import load_head, project_head

SMALL = ["--rows", "12", "--strips", "4", "--readings", "20", "-q"]


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """A small campaign with a perturbed (distorted) true head: the world."""
    d = tmp_path_factory.mktemp("scene") / "camp"
    argv = ["simulate", "campaign", "-o", str(d), "--positions", "14", "--head-truth", "perturbed"]
    assert main([*argv, *SMALL, "--seed", "5"]) == 0
    return d


def _table(path, name):
    return load_dataset(path).table(name)


def test_trajectory_and_validation_live_in_the_campaign_world(campaign, tmp_path):
    traj, val = tmp_path / "traj", tmp_path / "val"
    scene = ["--scene", str(campaign), "-q"]
    assert main(["simulate", "trajectory", "-o", str(traj), "--duration", "1", *scene]) == 0
    assert main(["simulate", "validation", "-o", str(val), "--poses", "20", *scene]) == 0
    ceiling = _table(campaign / "truth", "truth_ceiling")
    for out in (traj, val):
        other = _table(out / "truth", "truth_ceiling")
        for c in ("led_id", "x", "y", "z"):
            np.testing.assert_array_equal(other[c], ceiling[c])
        # the head model the user has comes along (to rounding of its quaternions); the layout too
        mine, theirs = (load_head(d / "measurements/head.json") for d in (out, campaign))
        for name in ("lens_centres", "view_rotations", "fx", "fy", "skew", "u0", "v0"):
            np.testing.assert_allclose(getattr(mine, name), getattr(theirs, name), atol=1e-15)
        meta = load_dataset(out / "measurements").metadata
        assert meta["layout"] == load_dataset(campaign / "measurements").metadata["layout"]
        tmeta = load_dataset(out / "truth").metadata
        cmeta = load_dataset(campaign / "truth").metadata
        assert tmeta["distortion"] == cmeta["distortion"]
        assert tmeta["true_geometry"] == cmeta["true_geometry"]
        assert (
            tmeta["scene"]["measurement_dataset_id"]
            == load_dataset(campaign / "measurements").dataset_id
        )
    assert main(["check", str(traj), str(val)]) == 0


def test_the_stream_is_measured_through_the_scene_s_true_head(campaign, tmp_path):
    """Every 4th sighting falls on a truth sample: its (u, v) is the true distorted head's
    prediction within the reading noise (chi ~ 1), and not the pinhole's (the distortion of a
    perturbed head is several sigma of a 1-reading sighting at the edges)."""
    from hiball_graph.simulate.scene import load_scene
    from hiball_graph.tracking.evaluate import TruthTrajectory

    traj = tmp_path / "traj"
    assert main(["simulate", "trajectory", "-o", str(traj), "--duration", "2", "--scene",
                 str(campaign), "--seed", "9", "-q"]) == 0  # fmt: skip
    s = _table(traj / "measurements", "trajectory_sightings")
    truth = TruthTrajectory.from_table(_table(traj / "truth", "truth_trajectory"))
    scene = load_scene(campaign)
    on = np.isin(s["t"], truth.t)
    assert on.sum() > 500
    R, p = truth.at(s["t"][on])
    p_W = scene.true_leds[s["led_id"][on]]
    p_H = np.einsum("nji,nj->ni", R, p_W - p)
    views = s["view"][on]
    uv = np.column_stack([s["u"], s["v"]])[on]
    chi_true = (uv - scene.true_head.measure(views, p_H)) / s["sigma"][on, None]
    chi_pinhole = (uv - project_head(scene.true_pinhole, views, p_H).uv) / s["sigma"][on, None]
    assert 0.85 < np.sqrt(np.mean(chi_true**2)) < 1.15
    assert np.sqrt(np.mean(chi_pinhole**2)) > 1.5


def test_a_second_design_under_the_same_ceiling(campaign, tmp_path):
    out = tmp_path / "camp2"
    argv = ["simulate", "campaign", "-o", str(out), "--scene", str(campaign), "--positions", "22"]
    assert main([*argv, "--seed", "8", "--readings", "20", "-q"]) == 0
    a, b = _table(campaign / "truth", "truth_ceiling"), _table(out / "truth", "truth_ceiling")
    np.testing.assert_array_equal(a["x"], b["x"])
    # other seed, other design: other poses
    assert not np.array_equal(_table(campaign / "truth", "truth_poses")["x"][:10],
                              _table(out / "truth", "truth_poses")["x"][:10])  # fmt: skip


def test_scene_refusals(campaign, tmp_path, capsys):
    sim = ["simulate", "trajectory", "-o", str(tmp_path / "t"), "--duration", "0.5"]
    # the layout is the scene's: a different one is refused, the same one accepted
    assert main([*sim, "--scene", str(campaign), "--rows", "13"]) == 2
    assert "the scene's ceiling is 12 rows x 4 strips" in capsys.readouterr().err
    # the true head too
    val = ["simulate", "validation", "-o", str(tmp_path / "v"), "--scene", str(campaign)]
    assert main([*val, "--head-truth", "perturbed"]) == 2
    assert "--scene fixes the true head" in capsys.readouterr().err
    # no truth: not a scene (never a seed coincidence)
    bare = tmp_path / "bare"
    shutil.copytree(campaign / "measurements", bare / "measurements")
    assert main([*sim, "--scene", str(bare)]) == 2
    assert "no truth dataset" in capsys.readouterr().err
    # a truth that records no true head (written before scenes): refused with the reason
    old = tmp_path / "old"
    shutil.copytree(campaign, old)
    manifest = old / "truth" / "manifest.json"
    m = json.loads(manifest.read_text())
    del m["metadata"]["true_geometry"]
    manifest.write_text(json.dumps(m, indent=1))
    assert main([*sim, "--scene", str(old)]) == 2
    assert "records no true head" in capsys.readouterr().err
    # OUT/truth names the scene too; nothing was written by the refusals
    assert main([*sim, "--scene", str(campaign / "truth"), "-q"]) == 0
    assert not (tmp_path / "v").exists()


def test_trajectory_measurements_carry_no_truth_derived_map(campaign, tmp_path):
    traj = tmp_path / "traj"
    assert main(["simulate", "trajectory", "-o", str(traj), "--duration", "0.5", "-q"]) == 0
    meas = load_dataset(traj / "measurements")
    assert list(meas.manifest["files"]) == ["head"]
    truth = load_dataset(traj / "truth")
    assert "reference" in truth.metadata["reference_ceiling"]
    from hiball_graph.dataset import read_ceiling_csv

    _ids, xyz, sigma = read_ceiling_csv(truth.file_path("reference_ceiling"))
    c = truth.table("truth_ceiling")
    err = xyz - np.column_stack([c["x"], c["y"], c["z"]])
    assert 4e-5 < np.sqrt(np.mean(err**2)) < 6e-5 and np.allclose(sigma, 5e-5)

"""Static simulator: truth apart, measurements consistent with truth and noise, seeded, atomic."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from hiball_graph.ceiling import CeilingLayout, nominal_fit_frame, nominal_map
from hiball_graph.cli import main
from hiball_graph.dataset import DatasetError, load_dataset
from hiball_graph.geometry import angle_between_rotations
from hiball_graph.head import project
from hiball_graph.simulate.bar import BarImperfections, bar_head_poses, make_bar, thesis_positions
from hiball_graph.simulate.ceiling_truth import simulated_real_ceiling
from hiball_graph.simulate.static import StaticOptions, simulate_static

SMALL = CeilingLayout(n_rows=14, strips_per_row=5)


@pytest.fixture(scope="module")
def small_campaign():
    return simulate_static(StaticOptions(layout=SMALL, n_bar_positions=14, seed=3))


def test_real_ceiling_matches_thesis_model():
    layout = CeilingLayout()
    rng = np.random.default_rng(0)
    real = simulated_real_ceiling(layout, rng)
    nominal = nominal_map(layout)
    # strip ends within 10 mm, LEDs within 1 mm more; the map is then re-expressed in the
    # world frame, its own best rigid fit onto the nominal map. After the best rigid alignment
    # every LED is within 11 mm.
    c_r, c_n = real - real.mean(0), nominal - nominal.mean(0)
    U, _, Vt = np.linalg.svd(c_n.T @ c_r)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    aligned = c_r @ (U @ D @ Vt).T
    dev = np.linalg.norm(aligned - c_n, axis=1)
    assert dev.max() < 0.011 + 1e-3
    assert dev.mean() > 2e-3  # it is displaced, not nominal
    # the world frame: the map's own rigid fit onto the nominal map is the identity
    R, t = nominal_fit_frame(real, nominal)
    assert np.allclose(t, 0.0, atol=1e-12)
    assert np.allclose(R, np.eye(3), atol=1e-12)
    # LEDs of a strip stay at the nominal pitch to within the 1 mm per-LED displacement
    strip = real[8:16]
    steps = np.linalg.norm(np.diff(strip, axis=0), axis=1)
    assert np.all(np.abs(steps - layout.pitch_m) < 2e-3 + 1e-9)


def test_measurements_are_consistent_with_truth_and_noise(small_campaign):
    sim = small_campaign
    pred = project(
        sim.head_model,
        sim.sighting_view,
        sim.true_R[sim.sighting_pose],
        sim.true_t[sim.sighting_pose],
        sim.true_leds[sim.sighting_led],
    ).uv
    z = (sim.uv - pred) / sim.sem
    # normalized residuals ~ N(0, 1) (the sem is itself estimated from 100 readings: t-like,
    # variance 99/97); with ~10^4 samples the mean of z^2 is within +-0.05 of ~1.02
    assert abs(np.mean(z**2) - 1.02) < 0.06
    assert abs(np.mean(z)) < 0.05
    assert np.all(np.abs(sim.uv) <= 1.0)


def test_initial_guesses_come_from_the_nominal_map(small_campaign):
    sim = small_campaign
    err = np.linalg.norm(sim.initial_t - sim.true_t, axis=1)
    # the nominal map is off by up to ~12 mm: the vendor's poses are off by mm, not by 0 or by m
    assert 1e-4 < np.median(err) < 0.02
    ang = np.degrees(angle_between_rotations(sim.initial_R, sim.true_R))
    assert np.max(ang) < 2.0


def test_truth_poses_follow_the_bar(small_campaign):
    sim = small_campaign
    assert len(sim.true_t) == 14 * 16
    lengths = {(a, b): L for a, b, L in sim.bar_lengths}
    for k in range(14):
        for orient in (0, 90, 180, 270):
            sel = (sim.pose_bar_position == k) & (sim.pose_orientation_deg == orient)
            st = sim.pose_station[sel]
            t = sim.true_t[sel][np.argsort(st)]
            for (a, b), L in lengths.items():
                # translation play 0.03 mm peak to peak per placement
                assert abs(np.linalg.norm(t[b] - t[a]) - L) <= 0.03e-3 + 1e-12


def test_perfect_bar_is_a_pure_translation():
    rng = np.random.default_rng(2)
    bar = make_bar(rng, imperfections=BarImperfections.perfect())
    placement = thesis_positions(CeilingLayout().extent_m(), -1.35, 14)[3]
    R, t, _station, orient = bar_head_poses(bar, placement, rng)
    same = orient == 90
    Rs = R[same]
    assert np.max(angle_between_rotations(Rs[0][None], Rs)) < 1e-12
    assert np.allclose(np.linalg.norm(t[same][3] - t[same][0]), 0.75, atol=1e-12)


def test_seeded_and_reproducible():
    a = simulate_static(StaticOptions(layout=SMALL, kind="validation", n_random_poses=20, seed=5))
    b = simulate_static(StaticOptions(layout=SMALL, kind="validation", n_random_poses=20, seed=5))
    c = simulate_static(StaticOptions(layout=SMALL, kind="validation", n_random_poses=20, seed=6))
    assert np.array_equal(a.uv, b.uv) and np.array_equal(a.true_t, b.true_t)
    assert not np.array_equal(a.true_t, c.true_t)


def test_cli_writes_measurements_and_truth_apart(tmp_path, capsys):
    out = tmp_path / "camp"
    code = main(
        ["simulate", "validation", "-o", str(out), "--poses", "30", "--rows", "14", "--strips", "5"]
    )
    assert code == 0
    meas = load_dataset(out / "measurements", expected_kind="validation")
    truth = load_dataset(out / "truth", expected_kind="truth")
    assert truth.measurement_dataset_id == meas.dataset_id
    assert not any(name.startswith("truth") for name in meas.manifest["tables"])
    assert not meas.has_file("head_truth")
    assert meas.n_rows("poses") == 30
    assert "30 poses" in capsys.readouterr().out
    # refusing to overwrite, then a corrupted copy is refused with file, line and field
    assert main(["simulate", "validation", "-o", str(out), "--poses", "5"]) == 2
    bad = tmp_path / "bad"
    shutil.copytree(out / "measurements", bad)
    lines = (bad / "sightings.csv").read_text().splitlines(keepends=True)
    cells = lines[5].split(",")
    cells[4] = "nan"
    lines[5] = ",".join(cells)
    (bad / "sightings.csv").write_text("".join(lines))
    with pytest.raises(DatasetError) as info:
        load_dataset(bad)
    assert "sightings.csv" in str(info.value)


def test_interrupted_simulation_leaves_nothing(tmp_path, monkeypatch):
    import hiball_graph.simulate.static as static

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(static, "head_to_dict", boom)
    out = tmp_path / "x"
    with pytest.raises(KeyboardInterrupt):
        sim = simulate_static(StaticOptions(layout=SMALL, kind="validation", n_random_poses=5))
        static.write_static_datasets(sim, out, "sim-x")
    assert list(tmp_path.iterdir()) == []

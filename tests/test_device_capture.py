"""hiball capture through the simulated controller: equal to the simulator's dataset to the last
bit; crash-safe (kill -9, a torn journal line) and resumable; faults at random points of the
capture leave no sighting lost or duplicated and every fault in gaps.csv."""

from __future__ import annotations

import csv
import io
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hiball_graph.cli import main
from hiball_graph.dataset import load_dataset
from hiball_graph.device.journal import Journal, JournalError

TABLES = ("sightings.csv", "poses.csv", "bar.csv", "nominal_ceiling.csv", "head.json")
LAYOUT_ARGS = ["--rows", "24", "--strips", "7"]


@pytest.fixture(scope="module")
def plan(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("plan") / "plan.csv"
    p.write_text("bar_position,x,y,yaw_rad,z\n0,2.3,2.4,0.7853981633974483,-1.35\n")
    return p


@pytest.fixture(scope="module")
def simulated(tmp_path_factory, plan) -> Path:
    out = tmp_path_factory.mktemp("sim") / "camp"
    assert (
        main(
            [
                "simulate",
                "campaign",
                "--seed",
                "3",
                "--plan",
                str(plan),
                "-o",
                str(out),
                *LAYOUT_ARGS,
            ]
        )
        == 0
    )
    return out / "measurements"


def _keys(ds_dir: Path) -> list[tuple[int, int, int]]:
    t = load_dataset(ds_dir).table("sightings")
    return list(zip(t["pose_id"].tolist(), t["led_id"].tolist(), t["view"].tolist(), strict=True))


def test_capture_equals_the_simulator_to_the_byte(tmp_path, plan, simulated):
    out = tmp_path / "cap"
    assert (
        main(["capture", "--device", "sim:3", "--plan", str(plan), "-o", str(out), *LAYOUT_ARGS])
        == 0
    )
    for name in TABLES:
        assert (out / "measurements" / name).read_bytes() == (simulated / name).read_bytes(), name
    assert not (out / "capture.journal").exists()
    assert (out / "truth" / "manifest.json").exists()
    ds = load_dataset(out / "measurements")
    assert ds.metadata["capture"]["gaps"] == 0 and not ds.has_file("gaps")


def test_capture_under_a_scene_equals_the_simulator_under_it(tmp_path, plan):
    """--scene: the simulated rig captures under the true ceiling and head of datasets/demo;
    the result is the simulator's campaign under the same scene, to the byte, and its truth
    is the scene's ceiling."""
    scene = Path(__file__).resolve().parents[1] / "datasets" / "demo"
    sim, cap = tmp_path / "sim", tmp_path / "cap"
    common = ["--plan", str(plan), "--scene", str(scene), "--readings", "20", "-q"]
    assert main(["simulate", "campaign", "--seed", "5", "-o", str(sim), *common]) == 0
    assert main(["capture", "--device", "sim:5", "-o", str(cap), *common]) == 0
    for name in TABLES:
        a, b = (
            (cap / "measurements" / name).read_bytes(),
            (sim / "measurements" / name).read_bytes(),
        )
        assert a == b, name
    truth = load_dataset(cap / "truth", expected_kind="truth")
    assert truth.metadata["scene"]["source"] == str(scene)
    got = truth.table("truth_ceiling")
    want = load_dataset(scene / "truth", expected_kind="truth").table("truth_ceiling")
    assert np.array_equal(got["x"], want["x"]) and np.array_equal(got["z"], want["z"])
    # a scene is for the simulated rig only; and it fixes the layout
    assert main(["capture", "--device", "usb", "-o", str(tmp_path / "u"), *common]) == 2
    bad = ["--rows", "30", "-o", str(tmp_path / "r")]
    assert main(["capture", "--device", "sim:5", *common, *bad]) == 2


def test_kill_9_then_resume(tmp_path, plan, simulated):
    out = tmp_path / "cap"
    cmd = [
        sys.executable,
        "-m",
        "hiball_graph.cli",
        "capture",
        "--device",
        "sim:3",
        "--plan",
        str(plan),
        "-o",
        str(out),
        *LAYOUT_ARGS,
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    journal = out / "capture.journal"
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline:
            if journal.exists() and journal.read_bytes().count(b'"type":"pose_end"') >= 4:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    records = Journal.read(journal)
    done = {r["pose"] for r in records if r["type"] == "pose_end"}
    assert 4 <= len(done) < 16  # killed in the middle
    n_before = len(records)
    with open(journal, "ab") as fh:  # a torn last line, as a power loss would leave
        fh.write(b'1234abcd {"type":"sigh')
    # without --resume: refused (one-line error, exit 2), nothing touched
    assert (
        main(["capture", "--device", "sim:3", "--plan", str(plan), "-o", str(out), *LAYOUT_ARGS])
        == 2
    )
    assert (
        main(
            [
                "capture",
                "--device",
                "sim:3",
                "--plan",
                str(plan),
                "-o",
                str(out),
                "--resume",
                *LAYOUT_ARGS,
            ]
        )
        == 0
    )
    assert n_before > 0
    for name in TABLES:
        assert (out / "measurements" / name).read_bytes() == (simulated / name).read_bytes(), name


def test_damaged_journal_is_refused(tmp_path):
    j = Journal.create(tmp_path / "j", {"format": "x"})
    j.append({"type": "a", "x": 1.5})
    j.close()
    data = (tmp_path / "j").read_bytes().replace(b"1.5", b"2.5")
    (tmp_path / "j").write_bytes(data)
    with pytest.raises(JournalError, match="line 2"):
        Journal.open(tmp_path / "j")


def test_faults_at_random_points_lose_and_duplicate_nothing(tmp_path, plan, simulated):
    """Every fault class once, at random packets of the capture (seeded): the same sightings as
    without faults (retried readings draw fresh noise, so only the keys must match), each
    fault a row of gaps.csv with its time and cause."""
    rng = np.random.default_rng(12)
    at = rng.integers(20_000, 160_000, 8)
    kinds = ("corrupt", "truncate", "drop", "duplicate", "reorder", "stall", "unplug", "saturate")
    spec = ",".join(
        f"{k}@{a}" + (":0.7" if k == "stall" else ":0.2" if k == "unplug" else "")
        for k, a in zip(kinds, at, strict=True)
    )
    out = tmp_path / "cap"
    assert (
        main(
            [
                "capture",
                "--device",
                "sim:3",
                "--plan",
                str(plan),
                "-o",
                str(out),
                "--sim-faults",
                spec,
                *LAYOUT_ARGS,
            ]
        )
        == 0
    )
    got = _keys(out / "measurements")
    assert len(got) == len(set(got))
    assert got == _keys(simulated)
    ds = load_dataset(out / "measurements")
    rows = list(csv.DictReader(io.StringIO(ds.read_file("gaps").decode())))
    causes = {r["cause"] for r in rows}
    for cause in (
        "corrupt",
        "lost",
        "duplicate",
        "reordered",
        "timeout",
        "disconnected",
        "saturated",
    ):
        assert cause in causes, (cause, causes)
    assert all(r["t_start"] for r in rows if r["cause"] != "abandoned")
    sat = [r for r in rows if r["cause"] == "saturated"]
    assert sat[0]["led_id"] != "-1" and int(sat[0]["lost"]) == 1


@pytest.mark.slow
def test_full_campaign_through_the_device_calibrates_identically(tmp_path):
    """The target: 22 bar positions, 2,800 LEDs, captured through the simulated controller and
    calibrated, equals calibrating `hiball simulate campaign` of the same seed (same bytes)."""
    sim, cap = tmp_path / "sim", tmp_path / "cap"
    assert main(["simulate", "campaign", "--seed", "11", "-o", str(sim)]) == 0
    assert main(["capture", "--device", "sim:11", "-o", str(cap)]) == 0
    for name in TABLES:
        assert (cap / "measurements" / name).read_bytes() == (
            sim / "measurements" / name
        ).read_bytes(), name
    for d in (sim, cap):
        assert main(["calibrate", str(d), "-o", f"{d}-cal", "--no-rrd", "--no-plots"]) == 0
    for name in ("ceiling.csv", "ceiling_shape_sigma.csv"):
        assert (tmp_path / "sim-cal" / name).read_bytes() == (
            tmp_path / "cap-cal" / name
        ).read_bytes()

"""Nothing lost: one test per data-loss case found by trying the commands as a demanding user.

Each failed on the code before ``hiball_graph.output`` (checked by running this file against it):
an unrelated directory or the input dataset deleted by ``-o``, stale files of an earlier run left
beside new ones, a truth paired with another run's measurements, files left behind by Ctrl-C,
SIGTERM or kill -9. The rules are in ``hiball_graph/output.py``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import hiball_graph
from hiball_graph.cli import main

CODE_ROOT = Path(hiball_graph.__file__).resolve().parents[1]
CAMPAIGN = ["--rows", "12", "--strips", "4", "--positions", "14", "--readings", "20"]
FAST_CAL = ["--covariance", "none", "--no-plots", "--no-rrd"]


@pytest.fixture(scope="module")
def camp(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("safety") / "camp"
    assert main(["simulate", "campaign", "-o", str(out), *CAMPAIGN]) == 0
    return out


@pytest.fixture(scope="module")
def traj(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("safety") / "traj"
    assert main(["simulate", "trajectory", "-o", str(out), "--duration", "0.6"]) == 0
    return out


def _tree(path: Path) -> dict[str, bytes]:
    """Every file under ``path`` (hidden ones included) with its content."""
    return {
        str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()
    }


def _hidden_siblings(path: Path) -> list[str]:
    return sorted(n for n in os.listdir(path.parent) if n.startswith(f".{path.name}."))


def _user_dir(tmp_path: Path) -> Path:
    d = tmp_path / "mine"
    d.mkdir()
    (d / "thesis.tex").write_text("months of work\n")
    (d / "figures").mkdir()
    (d / "figures" / "fig1.pdf").write_bytes(b"%PDF-1.4")
    return d


def test_calibrate_refuses_an_unrelated_non_empty_directory(camp, tmp_path, capsys):
    d = _user_dir(tmp_path)
    before = _tree(d)
    assert main(["calibrate", str(camp), "-o", str(d), *FAST_CAL]) == 2
    assert _tree(d) == before
    err = capsys.readouterr().err
    assert str(d) in err and "not written by hiball" in err and len(err.splitlines()) == 1
    # --overwrite does not change that: it replaces only what calibrate wrote
    assert main(["calibrate", str(camp), "-o", str(d), "--overwrite", *FAST_CAL]) == 2
    assert _tree(d) == before


@pytest.mark.parametrize("where", ["measurements", "root", "inside"])
def test_calibrate_never_writes_over_its_input_dataset(camp, tmp_path, capsys, where):
    ds = tmp_path / "camp"
    shutil.copytree(camp, ds)
    before = _tree(ds)
    out = {
        "measurements": ds / "measurements",
        "root": ds,
        "inside": ds / "measurements" / "cal",
    }[where]
    rc = main(["calibrate", str(ds), "-o", str(out), *FAST_CAL])
    assert rc == 2
    assert _tree(ds) == before
    assert "input" in capsys.readouterr().err
    assert main(["check", str(ds)]) == 0


def test_check_refuses_an_output_whose_measurements_are_gone(camp, tmp_path, capsys):
    ds = tmp_path / "camp"
    shutil.copytree(camp, ds)
    shutil.rmtree(ds / "measurements")
    assert main(["check", str(ds)]) == 2
    assert "measurements" in capsys.readouterr().err


def test_simulate_overwrite_refuses_an_unrelated_directory(tmp_path):
    d = _user_dir(tmp_path)
    before = _tree(d)
    argv = ["simulate", "validation", "-o", str(d), "--overwrite", "--poses", "5"]
    assert main([*argv, "--rows", "12", "--strips", "4"]) == 2
    assert _tree(d) == before
    # and an earlier simulation is replaced as a whole
    sim = tmp_path / "sim"
    argv = ["simulate", "validation", "-o", str(sim), "--poses", "5", "--rows", "12"]
    assert main([*argv, "--strips", "4"]) == 0
    first = json.loads((sim / "measurements" / "manifest.json").read_text())["dataset_id"]
    assert main([*argv, "--strips", "4"]) == 2  # exists: refused without --overwrite
    assert main([*argv, "--strips", "4", "--overwrite", "--seed", "3"]) == 0
    second = json.loads((sim / "measurements" / "manifest.json").read_text())["dataset_id"]
    assert first != second and main(["check", str(sim)]) == 0


def test_track_never_mixes_two_runs_in_one_directory(traj, tmp_path, capsys):
    ref = traj / "truth" / "reference_ceiling.csv"
    out = tmp_path / "track"
    args = ["track", str(traj), "--ceiling", str(ref), "-o", str(out), "--no-rrd"]
    assert main([*args, "--refine-map"]) == 0
    assert (out / "map_changes.csv").exists()
    first = _tree(out)
    capsys.readouterr()
    # a second run into the same directory is refused: nothing merged, nothing lost
    assert main([*args, "--method", "scaat"]) == 2
    assert _tree(out) == first
    assert "--overwrite" in capsys.readouterr().err
    # with --overwrite the directory holds exactly the new run (no stale map_changes.csv)
    assert main([*args, "--method", "scaat", "--overwrite"]) == 0
    assert not (out / "map_changes.csv").exists()
    assert json.loads((out / "summary.json").read_text())["method"] == "scaat"


def test_validate_and_compare_never_merge_into_a_used_directory(camp, tmp_path):
    ceiling = camp / "truth" / "truth_ceiling.csv"
    for argv in (
        ["validate", str(camp), "--ceiling", str(ceiling)],
        ["compare", str(ceiling), str(camp / "measurements" / "nominal_ceiling.csv")],
    ):
        out = tmp_path / argv[0]
        out.mkdir()
        (out / "old_result.json").write_text("{}")
        assert main([*argv, "-o", str(out)]) == 2
        assert sorted(os.listdir(out)) == ["old_result.json"]
        shutil.rmtree(out)
        assert main([*argv, "-o", str(out)]) == 0
        assert main([*argv, "-o", str(out)]) == 2  # a second time: refused


def test_a_truth_is_never_paired_with_another_runs_measurements(tmp_path, capsys):
    """Two runs with the same seed and duration differ in their dataset ids, so a truth moved
    beside the other run's measurements (what a kill between two writes left) is refused."""
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["simulate", "trajectory", "-o", str(a), "--duration", "0.3"]) == 0
    argv = ["simulate", "trajectory", "-o", str(b), "--duration", "0.3", "--depth", "1.4"]
    assert main(argv) == 0
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copytree(b / "measurements", mixed / "measurements")
    shutil.copytree(a / "truth", mixed / "truth")
    capsys.readouterr()
    assert main(["check", str(mixed)]) == 2
    assert "measurement_dataset_id" in capsys.readouterr().err


def test_interrupted_replacement_keeps_the_earlier_pair(tmp_path, monkeypatch):
    """Ctrl-C while the truth is being written (after the new measurements): the earlier pair
    stays as it was, and nothing else is left."""
    from hiball_graph.dataset import DatasetWriter

    out = tmp_path / "traj"
    argv = ["simulate", "trajectory", "-o", str(out), "--duration", "0.3"]
    assert main(argv) == 0
    before = _tree(out)
    real_commit = DatasetWriter.commit

    def commit(self):
        if self.kind == "truth":
            raise KeyboardInterrupt
        return real_commit(self)

    monkeypatch.setattr(DatasetWriter, "commit", commit)
    assert main([*argv, "--overwrite", "--depth", "1.4"]) == 130
    assert _tree(out) == before
    assert _hidden_siblings(out) == []
    monkeypatch.setattr(DatasetWriter, "commit", real_commit)
    assert main(["check", str(out)]) == 0


@pytest.mark.parametrize("command", ["track", "intrinsics"])
def test_ctrl_c_leaves_nothing_and_says_so(command, traj, tmp_path, monkeypatch, capsys):
    """Ctrl-C in the middle of writing the outputs: no output directory, no temporary left, and
    the message says nothing partial was left behind (which is then true)."""
    if command == "track":
        import hiball_graph.viz.tracking as viz

        monkeypatch.setattr(viz, "plot_latency", _interrupt)
        ceiling = traj / "truth" / "reference_ceiling.csv"
        argv = ["track", str(traj), "--ceiling", str(ceiling), "--method", "scaat", "--no-rrd"]
    else:
        import hiball_graph.viz.intrinsics as viz

        gonio = tmp_path / "gonio"
        assert main(["simulate", "goniometer", "-o", str(gonio), "--step-deg", "1.0"]) == 0
        monkeypatch.setattr(viz, "plot_residual_fields", _interrupt)
        argv = ["intrinsics", str(gonio), "--no-compare", "--no-tables"]
    out = tmp_path / "out"
    capsys.readouterr()
    assert main([*argv, "-o", str(out)]) == 130
    assert not out.exists() and _hidden_siblings(out) == []
    assert "nothing partial was left behind" in capsys.readouterr().err


def _interrupt(*args, **kwargs):
    raise KeyboardInterrupt


def _run_until_writing(argv: list[str], out: Path) -> subprocess.Popen:
    """Start ``hiball argv`` in a subprocess; return once it is writing its output (a hidden
    sibling of ``out`` exists)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys; from hiball_graph.cli import main; sys.exit(main())",
         *argv],
        cwd=CODE_ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not _hidden_siblings(out):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"never saw the output being written: {proc.communicate()[1]}")
        time.sleep(0.002)
    return proc


@pytest.mark.slow
def test_sigterm_while_writing_leaves_nothing(camp, tmp_path):
    out = tmp_path / "cal"
    proc = _run_until_writing(["calibrate", str(camp), "-o", str(out)], out)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert not out.exists() and _hidden_siblings(out) == []
    assert "terminated; nothing partial was left behind" in err


def test_kill_9_leaves_only_a_hidden_sibling_that_the_next_run_removes(camp, tmp_path):
    out = tmp_path / "cal"
    for _attempt in range(3):  # the kill may land after the output was moved into place
        proc = _run_until_writing(["calibrate", str(camp), "-o", str(out)], out)
        proc.kill()
        proc.wait(timeout=60)
        if not out.exists():
            break
        shutil.rmtree(out)
    left = _hidden_siblings(out)
    assert left and not out.exists()  # only the hidden temporary
    assert main(["calibrate", str(camp), "-o", str(out), *FAST_CAL]) == 0
    assert _hidden_siblings(out) == [] and (out / "ceiling.csv").exists()

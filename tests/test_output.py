"""``hiball_graph.output``: the rules for -o DIR, one property per test."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from hiball_graph.output import (
    MARKER_NAME,
    OutputError,
    new_run_id,
    prepare_output,
    read_marker,
    write_output,
    writing,
)


def _write(out, command="calibrate", overwrite=False, files=("a.txt",)):
    with write_output(out, command, overwrite=overwrite) as tmp:
        for f in files:
            (tmp / f).write_text(f)


def test_new_and_empty_directories_are_accepted(tmp_path):
    _write(tmp_path / "new" / "deeper")
    assert (tmp_path / "new" / "deeper" / "a.txt").read_text() == "a.txt"
    (tmp_path / "empty").mkdir()
    _write(tmp_path / "empty")
    m = read_marker(tmp_path / "empty")
    assert m["command"] == "calibrate" and m["files"] == ["a.txt"] and m["state"] == "complete"


def test_a_foreign_directory_is_refused_even_with_overwrite(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    (d / "keep.txt").write_text("x")
    for overwrite in (False, True):
        with pytest.raises(OutputError, match="not written by hiball"):
            prepare_output(d, "calibrate", overwrite=overwrite)
    assert os.listdir(d) == ["keep.txt"]


def test_an_earlier_output_needs_overwrite_and_the_same_command(tmp_path):
    out = tmp_path / "out"
    _write(out, files=("old.txt",))
    with pytest.raises(OutputError, match="--overwrite"):
        prepare_output(out, "calibrate")
    with pytest.raises(OutputError, match="holds the output of `hiball calibrate`"):
        prepare_output(out, "track", overwrite=True)
    _write(out, overwrite=True, files=("new.txt",))
    assert sorted(os.listdir(out)) == [MARKER_NAME, "new.txt"]  # old.txt gone: not merged


def test_overwrite_refuses_what_the_marker_does_not_list(tmp_path):
    out = tmp_path / "out"
    _write(out)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match=r"notes\.txt: not written by"):
        prepare_output(out, "calibrate", overwrite=True)


def test_files_symlinks_and_inputs_are_refused(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(OutputError, match="not a directory"):
        prepare_output(f, "plan")
    link = tmp_path / "link"
    link.symlink_to(tmp_path)
    with pytest.raises(OutputError, match="symbolic link"):
        prepare_output(link, "plan")
    ds = tmp_path / "ds"
    (ds / "measurements").mkdir(parents=True)
    for out, words in (
        (ds / "measurements", "is an input"),
        (ds, "contains the input"),
        (ds / "measurements" / "x", "lies inside the input"),
    ):
        with pytest.raises(OutputError, match=words):
            prepare_output(out, "calibrate", inputs=[ds / "measurements", None])
    with pytest.raises(OutputError, match="contains the input"):  # a file input too
        prepare_output(tmp_path, "validate", inputs=[f])


def test_an_exception_leaves_nothing_and_the_target_untouched(tmp_path):
    out = tmp_path / "out"
    _write(out, files=("first.txt",))
    before = sorted(os.listdir(out))
    with pytest.raises(KeyboardInterrupt), write_output(out, "calibrate", overwrite=True) as tmp:
        (tmp / "half.txt").write_text("half")
        raise KeyboardInterrupt
    assert sorted(os.listdir(out)) == before
    assert [n for n in os.listdir(tmp_path) if n.startswith(".")] == []


def test_a_target_that_changed_during_the_run_is_not_replaced(tmp_path):
    out = tmp_path / "out"
    target = prepare_output(out, "calibrate")
    with pytest.raises(OutputError, match="not written by hiball"), writing(target) as tmp:
        (tmp / "a.txt").write_text("a")
        out.mkdir()
        (out / "someone_elses.txt").write_text("b")
    assert os.listdir(out) == ["someone_elses.txt"]


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _stale(tmp_path, name, pid, with_marker=True):
    d = tmp_path / name
    d.mkdir()
    (d / "partial.csv").write_text("x")
    if with_marker:
        m = {"format": "hiball-output", "command": "calibrate", "files": ["partial.csv"]}
        m["pid"] = pid
        m["host"] = os.uname().nodename
        (d / MARKER_NAME).write_text(json.dumps(m))
    return d


def test_stale_temporaries_are_removed_only_when_ours_and_dead(tmp_path):
    dead = _stale(tmp_path, ".out.hiball-tmp-aaaa", _dead_pid())
    alive = _stale(tmp_path, ".out.hiball-tmp-bbbb", os.getppid())
    foreign = _stale(tmp_path, ".out.hiball-tmp-cccc", 0, with_marker=False)
    empty = tmp_path / ".out.hiball-tmp-dddd"
    empty.mkdir()
    other = _stale(tmp_path, ".other.hiball-tmp-eeee", _dead_pid())
    prepare_output(tmp_path / "out", "calibrate")
    assert not dead.exists() and not empty.exists()
    assert alive.exists() and foreign.exists() and other.exists()


def test_an_output_moved_aside_by_a_killed_replacement_is_put_back(tmp_path):
    old = _stale(tmp_path, ".out.hiball-old-aaaa", _dead_pid())
    prepare_output(tmp_path / "out", "calibrate", overwrite=True)
    assert (tmp_path / "out" / "partial.csv").exists() and not old.exists()


def test_run_ids_differ():
    ids = {new_run_id("sim-campaign-seed0") for _ in range(50)}
    assert len(ids) == 50 and all(i.startswith("sim-campaign-seed0-r") for i in ids)


def test_a_simulation_written_before_markers_counts_as_a_simulation(tmp_path):
    import shutil
    from pathlib import Path

    demo = Path(__file__).resolve().parents[1] / "datasets" / "demo"
    old = tmp_path / "demo"
    shutil.copytree(demo, old)
    assert read_marker(old) is None
    prepare_output(old, "simulate", overwrite=True)  # accepted: only measurements/ and truth/
    with pytest.raises(OutputError, match="holds the output of `hiball simulate`"):
        prepare_output(old, "calibrate", overwrite=True)
    (old / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="not written by hiball"):
        prepare_output(old, "simulate", overwrite=True)

"""``hiball check DIR``: accepts a good dataset, rejects a corrupted one naming file/line/field."""

from __future__ import annotations

import hashlib
import json
import shutil

import pytest

from hiball_graph import cli
from hiball_graph.ceiling import CeilingLayout
from hiball_graph.simulate.static import StaticOptions, simulate_static, write_static_datasets


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    sim = simulate_static(
        StaticOptions(
            layout=CeilingLayout(n_rows=12, strips_per_row=4),
            kind="validation",
            n_random_poses=4,
            seed=0,
        )
    )
    return write_static_datasets(sim, tmp_path_factory.mktemp("check") / "val", "check-val")


def test_check_accepts_a_good_dataset(dataset, capsys):
    assert cli.main(["check", str(dataset / "measurements")]) == 0
    out = capsys.readouterr().out
    assert "OK" in out and "kind 'validation'" in out and "sightings" in out
    assert cli.main(["check", str(dataset)]) == 0  # OUT: measurements, truth, and the pair
    out = capsys.readouterr().out
    assert "is the truth of" in out and "kind 'truth'" in out


def test_check_rejects_a_nan_naming_file_line_and_field(dataset, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(dataset / "measurements", bad)
    path = bad / "sightings.csv"
    lines = path.read_text().split("\n")
    header = lines[0].split(",")
    row = lines[3].split(",")  # file line 4
    row[header.index("u")] = "nan"
    lines[3] = ",".join(row)
    data = "\n".join(lines).encode()
    path.write_bytes(data)
    # keep the manifest's checksum consistent, so the value check (not the SHA-256) catches it
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["tables"]["sightings"]["sha256"] = hashlib.sha256(data).hexdigest()
    (bad / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    assert cli.main(["check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "sightings.csv" in err and "line 4" in err and "field 'u'" in err
    assert "not a finite number" in err


def test_check_rejects_a_modified_file_without_new_checksum(dataset, tmp_path, capsys):
    bad = tmp_path / "bad2"
    shutil.copytree(dataset / "measurements", bad)
    p = bad / "sightings.csv"
    lines = p.read_text().split("\n")
    assert lines[1].endswith(",100")
    lines[1] = lines[1][: -len("100")] + "99"  # n_readings 100 -> 99: valid value, wrong checksum
    p.write_text("\n".join(lines))
    assert cli.main(["check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "sightings.csv" in err and "SHA-256" in err


def test_check_validates_attachments_and_a_truth_with_its_measurements(dataset, capsys):
    assert cli.main(["check", str(dataset / "truth")]) == 0  # the measurements beside it too
    out = capsys.readouterr().out
    assert "is the truth of" in out and "kind 'validation'" in out
    assert "attachment head (head.json): head model" in out
    assert "attachment head_truth (head_truth.json): head model" in out


def test_check_refuses_what_the_commands_refuse_in_a_head(dataset, tmp_path, capsys):
    bad = tmp_path / "bad3"
    shutil.copytree(dataset / "measurements", bad)
    head = json.loads((bad / "head.json").read_text())
    head["views"][5]["alpha"] = -head["views"][5]["alpha"]
    data = json.dumps(head).encode()
    (bad / "head.json").write_bytes(data)
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["files"]["head"]["sha256"] = hashlib.sha256(data).hexdigest()
    (bad / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    assert cli.main(["check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "head.json: views[5], field 'alpha'" in err and "not a camera" in err
    ceiling = tmp_path / "map.csv"
    ceiling.write_text("led_id,x,y,z\n" + "".join(f"{i},{i}.0,0.5,0\n" for i in range(48)))
    argv = ["validate", str(bad), "--ceiling", str(ceiling)]
    assert cli.main(argv) == 2
    assert err.split("error: ")[1] == capsys.readouterr().err.split("error: ")[1]

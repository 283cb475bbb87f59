"""Dataset format v1: exact round trips, every validation error, atomic writer, ceiling CSV."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hiball_graph import dataset as ds
from hiball_graph.dataset import DatasetError, DatasetWriter, load_dataset, tables

ROOT = Path(__file__).resolve().parents[1]

# Floats whose text form is easy to get wrong: signed zero, subnormal, 1/3, 0.1 + 0.2, extremes.
NASTY = np.array(
    [-0.0, 5e-324, 1 / 3, 0.1 + 0.2, 1.0, -1.0, 2.2250738585072014e-308, 0.7999999999999999]
)


def _quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _pose_columns(rng: np.random.Generator, n: int, key: str = "pose_id") -> dict[str, np.ndarray]:
    q = _quats(rng, n)
    xyz = rng.normal(size=(n, 3))
    xyz[0] = [1e300, -1e-300, 123456789.12345679]
    return {
        key: np.arange(n),
        "x": xyz[:, 0],
        "y": xyz[:, 1],
        "z": xyz[:, 2],
        "qw": q[:, 0],
        "qx": q[:, 1],
        "qy": q[:, 2],
        "qz": q[:, 3],
    }


def _averaged(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    u = rng.uniform(-0.8, 0.8, n)
    u[: len(NASTY)] = NASTY
    return {
        "view": rng.integers(0, 26, n),
        "u": u,
        "v": rng.uniform(-1, 1, n),
        "sigma_u": rng.uniform(1e-5, 3e-4, n),
        "sigma_v": rng.uniform(1e-5, 3e-4, n),
        "n_readings": rng.integers(3, 101, n),
    }


def _dld(sighting_ids: list[int]) -> dict[str, np.ndarray]:
    sid = np.repeat(sighting_ids, 3)
    counts = np.arange(len(sid)) * 1000 % 65536
    return {
        "sighting_id": sid,
        "reading": np.zeros(len(sid), dtype=int),
        "phase": np.array(["dark1", "light", "dark2"] * len(sighting_ids)),
        "x_minus": counts,
        "x_plus": counts[::-1].copy(),
        "y_minus": np.full(len(sid), 65535),
        "y_plus": np.zeros(len(sid), dtype=np.uint16),
    }


def make_tables(kind: str, seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """Valid tables of every kind (small, seeded)."""
    rng = np.random.default_rng(seed)
    n_leds = 20
    ceiling = {"led_id": np.arange(n_leds), **{a: rng.normal(size=n_leds) for a in "xyz"}}
    if kind in ("campaign", "validation"):
        n_poses, n = 8, 30
        poses = _pose_columns(rng, n_poses)
        on_bar = kind == "campaign"
        poses["bar_position"] = np.repeat([0, 1], 4) if on_bar else np.full(n_poses, -1)
        poses["station"] = np.tile([0, 1, 2, 3], 2) if on_bar else np.full(n_poses, -1)
        poses["orientation_deg"] = np.tile([0, 90, 180, 270], 2) if on_bar else np.full(n_poses, -1)
        sightings = {
            "sighting_id": np.arange(n) * 2 + 5,
            "pose_id": rng.integers(0, n_poses, n),
            "led_id": rng.integers(0, n_leds, n),
            **_averaged(rng, n),
        }
        tables = {"poses": poses, "sightings": sightings, "nominal_ceiling": ceiling}
        if on_bar:
            tables["bar"] = {
                "station_a": np.array([0, 0, 0, 1, 1, 2]),
                "station_b": np.array([1, 2, 3, 2, 3, 3]),
                "length_m": np.array([0.25, 0.5, 0.75, 0.25, 0.5, 0.25]),
            }
            tables["dld_readings"] = _dld([5, 7])
        return tables
    if kind == "trajectory":
        n = 40
        t = np.cumsum(rng.choice([0.0, 5e-4], n))  # equal times are allowed (non-decreasing)
        u = rng.uniform(-0.8, 0.8, n)
        u[: len(NASTY)] = NASTY
        stream = {
            "sighting_id": np.arange(n),
            "t": t,
            "led_id": rng.integers(0, n_leds, n),
            "view": rng.integers(0, 26, n),
            "u": u,
            "v": rng.uniform(-0.8, 0.8, n),
            "sigma": np.full(n, 1.5e-3),
        }
        return {
            "trajectory_sightings": stream,
            "nominal_ceiling": ceiling,
            "dld_readings": _dld([0, 3]),
        }
    if kind == "goniometer":
        n = 25
        return {
            "goniometer": {
                "sighting_id": np.arange(n),
                "azimuth_rad": np.linspace(-0.1, 0.1, n),
                "elevation_rad": np.linspace(0.3, -0.3, n),
                "led_distance_m": np.repeat([0.6, 1.0, 1.4], [8, 8, 9]),
                **_averaged(rng, n),
            }
        }
    if kind == "truth":
        n = 10
        traj = _pose_columns(rng, n, key="t")
        traj["t"] = np.linspace(0.0, 0.02, n)
        traj.update({f"v{a}": rng.normal(size=n) for a in "xyz"})
        traj.update({f"w{a}": rng.normal(size=n) for a in "xyz"})
        return {
            "truth_poses": _pose_columns(rng, 8),
            "truth_trajectory": traj,
            "truth_ceiling": ceiling,
        }
    raise AssertionError(kind)


def write(path: Path, kind: str, tables=None, **kw) -> Path:
    tables = make_tables(kind) if tables is None else tables
    if kind == "truth":
        kw.setdefault("measurement_dataset_id", "meas-1")
    with DatasetWriter(path, kind, kw.pop("dataset_id", f"{kind}-1"), "test_dataset", **kw) as w:
        for name, cols in tables.items():
            w.add_table(name, cols)
    return path


def assert_same(a: np.ndarray, b: np.ndarray) -> None:
    """Loaded column ``a`` equals written values ``b``; floats bit for bit (-0.0, subnormals)."""
    if a.dtype == np.float64:
        assert np.array_equal(a.view(np.int64), np.asarray(b, dtype=np.float64).view(np.int64))
    else:
        assert a.dtype == np.int64 or a.dtype.kind == "U"
        assert np.array_equal(a, np.asarray(b))


def manifest_of(path: Path) -> dict:
    return json.loads((path / "manifest.json").read_text())


def save_manifest(path: Path, m: dict) -> None:
    (path / "manifest.json").write_text(json.dumps(m, indent=2))


def edit_table(path: Path, table: str, fn, *, fix_manifest: bool = True) -> str:
    """Rewrite a table's text with ``fn``; by default re-sign it so only the content is wrong."""
    m = manifest_of(path)
    f = path / m["tables"][table]["file"]
    text = fn(f.read_bytes().decode())
    f.write_bytes(text.encode())
    if fix_manifest:
        m["tables"][table]["sha256"] = hashlib.sha256(text.encode()).hexdigest()
        m["tables"][table]["rows"] = max(text.count("\n") - 1, 0)
        save_manifest(path, m)
    return str(f)


def set_cell(line: int, field: str, value: str):
    def fn(text: str) -> str:
        lines = text.split("\n")
        header = lines[0].split(",")
        row = lines[line - 1].split(",")
        row[header.index(field)] = value
        lines[line - 1] = ",".join(row)
        return "\n".join(lines)

    return fn


def expect_error(path: Path, *fragments: str, **load_kw) -> str:
    with pytest.raises(DatasetError) as info:
        load_dataset(path, **load_kw)
    msg = str(info.value)
    for f in fragments:
        assert f in msg, f"{f!r} not in {msg!r}"
    return msg


# --------------------------------------------------------------------------------------------
# Round trips


@pytest.mark.parametrize("kind", list(ds.KINDS))
def test_round_trip_is_exact(tmp_path, kind):
    tables = make_tables(kind)
    meta = {
        "seeds": {"truth": 1, "noise": np.int64(2)},
        "sigma": 1.5e-3,
        "n_leds": 20,
        "tags": ("a", "b"),
    }
    path = write(tmp_path / "d", kind, tables, metadata=meta)
    loaded = load_dataset(path, expected_kind=kind)
    assert loaded.kind == kind and loaded.dataset_id == f"{kind}-1"
    assert list(loaded.tables) == list(tables)
    for name, cols in tables.items():
        got = loaded.table(name)
        assert list(got) == [c.name for c in ds.SCHEMAS[name].columns]
        for col, values in cols.items():
            assert_same(got[col], values)
            want = {"int": np.int64, "float": np.float64}.get(ds.SCHEMAS[name].column(col).dtype)
            assert got[col].dtype == want if want else got[col].dtype.kind == "U"
            assert not got[col].flags.writeable
    assert loaded.metadata["seeds"] == {"truth": 1, "noise": 2}
    assert loaded.metadata["sigma"] == 1.5e-3 and loaded.metadata["tags"] == ["a", "b"]
    if kind == "truth":
        assert loaded.measurement_dataset_id == "meas-1"


def test_manifest_declares_rows_and_hashes(tmp_path):
    path = write(tmp_path / "d", "campaign")
    m = manifest_of(path)
    assert (m["format"], m["format_version"], m["kind"]) == ("hiball-dataset", 1, "campaign")
    assert m["units"]["length"] == "m" and m["units"]["angle"] == "rad"
    assert {"world", "head", "pose", "sensor"} <= set(m["frames"])
    for name, entry in m["tables"].items():
        data = (path / entry["file"]).read_bytes()
        assert entry["sha256"] == hashlib.sha256(data).hexdigest()
        first_column = next(iter(make_tables("campaign")[name].values()))
        assert entry["rows"] == data.count(b"\n") - 1 == len(first_column)
    assert sorted(os.listdir(path)) == sorted(
        ["manifest.json", *(e["file"] for e in m["tables"].values())]
    )


def test_writer_output_is_deterministic(tmp_path):
    a = write(tmp_path / "a", "trajectory")
    b = write(tmp_path / "b", "trajectory")
    for f in os.listdir(a):
        assert (a / f).read_bytes() == (b / f).read_bytes()


def test_attachments_round_trip_and_are_hashed(tmp_path):
    src = tmp_path / "head_src.json"
    src.write_bytes(b'{"views": 26}\n')
    with DatasetWriter(tmp_path / "d", "goniometer", "g-1", "t") as w:
        w.add_table("goniometer", make_tables("goniometer")["goniometer"])
        w.add_file("head", src, "head.json")
        w.add_file("notes", b"binary\x00bytes", "notes.bin")
    d = load_dataset(tmp_path / "d")
    assert d.read_file("head") == b'{"views": 26}\n'
    assert d.read_file("notes") == b"binary\x00bytes"
    assert d.file_path("head") == tmp_path / "d" / "head.json"
    (tmp_path / "d" / "head.json").write_bytes(b'{"views": 25}\n')
    expect_error(tmp_path / "d", "head.json", "files.head.sha256", "modified")


def test_text_values_with_commas_and_quotes_round_trip(tmp_path):
    # Only dld_readings.phase is text, with fixed choices; exercise quoting through the parser.
    schema = ds.TableSchema(
        "t", "test", (ds.Column("i", "int", "-", "i"), ds.Column("s", "str", "-", "s"))
    )
    values = np.array(["a,b", 'say "hi"', "#not a comment", "", "plain"])
    data, cols = tables._format_table(schema, {"i": np.arange(5), "s": values}, "t.csv")
    assert np.array_equal(cols["s"], values)
    assert (
        tables._parse_table(schema, tables._split_lines(data, "t.csv"), "t.csv")["s"].tolist()
        == values.tolist()
    )


# --------------------------------------------------------------------------------------------
# Manifest errors


def test_missing_directory_and_manifest(tmp_path):
    expect_error(tmp_path / "nope", "nope", "no such dataset directory")
    (tmp_path / "empty").mkdir()
    expect_error(tmp_path / "empty", "manifest.json", "missing")


def test_bad_json_names_the_line(tmp_path):
    path = write(tmp_path / "d", "campaign")
    text = (
        (path / "manifest.json").read_text().replace('"kind": "campaign",', '"kind": "campaign",,')
    )
    (path / "manifest.json").write_text(text)
    line = next(i for i, ln in enumerate(text.split("\n"), 1) if '"kind"' in ln)
    expect_error(path, "manifest.json", f"line {line}", "invalid JSON")


@pytest.mark.parametrize(
    ("edit", "fragments"),
    [
        (lambda m: m.update(format="other"), ["field 'format'", "not a hiball dataset"]),
        (
            lambda m: m.update(format_version=2),
            ["field 'format_version'", "version 2 is not supported", "version 1 only"],
        ),
        (lambda m: m.update(format_version="1"), ["field 'format_version'", "not an integer"]),
        (lambda m: m.update(kind="movie"), ["field 'kind'", "unknown kind 'movie'"]),
        (lambda m: m.update(comment="hi"), ["field 'comment'", "unknown field"]),
        (lambda m: m.pop("created_by"), ["field 'created_by'", "missing field"]),
        (lambda m: m.update(dataset_id="has space"), ["field 'dataset_id'", "not a valid id"]),
        (
            lambda m: m["units"].update(length="mm"),
            ["field 'units.length'", "'mm' is not supported"],
        ),
        (lambda m: m["units"].pop("angle"), ["field 'units.angle'", "missing unit"]),
        (
            lambda m: m["tables"]["poses"].update(rows=-1),
            ["field 'tables.poses.rows'", "not a row count"],
        ),
        (
            lambda m: m["tables"]["poses"].update(sha256="xyz"),
            ["field 'tables.poses.sha256'", "hex"],
        ),
        (
            lambda m: m["tables"]["poses"].update(file="../poses.csv"),
            ["field 'tables.poses.file'", "plain file name"],
        ),
        (
            lambda m: m["tables"]["bar"].update(file="poses.csv"),
            ["field 'tables.bar.file'", "also the file"],
        ),
        (lambda m: m["tables"].pop("poses"), ["field 'tables'", "requires table 'poses'"]),
        (lambda m: m["tables"].update(things={}), ["field 'tables.things'", "unknown table"]),
        (lambda m: m["metadata"].update(n_leds=0), ["field 'metadata.n_leds'", "positive integer"]),
        (
            lambda m: m["metadata"].update(measurement_dataset_id="x"),
            ["field 'metadata.measurement_dataset_id'", "only a 'truth' dataset"],
        ),
    ],
)
def test_manifest_field_errors(tmp_path, edit, fragments):
    path = write(tmp_path / "d", "campaign")
    m = manifest_of(path)
    edit(m)
    save_manifest(path, m)
    msg = expect_error(path, str(path / "manifest.json"), *fragments)
    if "field 'format_version'" in fragments[0]:
        assert ", line 3," in msg  # the line of the field in the (indented) manifest


def test_truth_table_in_a_measurement_dataset_is_rejected(tmp_path):
    path = write(tmp_path / "d", "campaign")
    truth = write(tmp_path / "t", "truth")
    (path / "truth_poses.csv").write_bytes((truth / "truth_poses.csv").read_bytes())
    m = manifest_of(path)
    m["tables"]["truth_poses"] = manifest_of(truth)["tables"]["truth_poses"]
    save_manifest(path, m)
    expect_error(
        path, "field 'tables.truth_poses'", "not allowed in a 'campaign' dataset", "'truth'"
    )
    with pytest.raises(DatasetError, match="separate 'truth' dataset"):
        with DatasetWriter(tmp_path / "w", "campaign", "c", "t") as w:
            w.add_table("truth_poses", make_tables("truth")["truth_poses"])
    assert not (tmp_path / "w").exists()


def test_unlisted_file_in_dataset_directory_is_rejected(tmp_path):
    path = write(tmp_path / "d", "validation")
    (path / "truth.csv").write_text("led_id,x,y,z\n0,0,0,0\n")
    expect_error(path, "truth.csv", "not listed in manifest.json")


def test_truth_attachment_in_measurement_dataset_is_rejected(tmp_path):
    with pytest.raises(DatasetError, match=r"field 'files.truth_head'.*no ground truth"):
        with DatasetWriter(tmp_path / "d", "goniometer", "g", "t") as w:
            w.add_table("goniometer", make_tables("goniometer")["goniometer"])
            w.add_file("truth_head", b"{}", "truth_head.json")
    assert not (tmp_path / "d").exists()


def test_truth_dataset_must_name_its_measurements(tmp_path):
    with pytest.raises(DatasetError, match=r"field 'metadata.measurement_dataset_id'"):
        DatasetWriter(tmp_path / "t", "truth", "t-1", "test")
    with pytest.raises(DatasetError, match="cannot refer to itself"):
        DatasetWriter(tmp_path / "t", "truth", "t-1", "test", measurement_dataset_id="t-1")
    path = write(tmp_path / "t", "truth", {"truth_ceiling": make_tables("truth")["truth_ceiling"]})
    m = manifest_of(path)
    del m["metadata"]["measurement_dataset_id"]
    save_manifest(path, m)
    expect_error(path, "field 'metadata.measurement_dataset_id'", "names its measurements")


def test_truth_dataset_needs_a_table(tmp_path):
    with pytest.raises(DatasetError, match=r"field 'tables'.*at least one of"):
        write(tmp_path / "t", "truth", {})


def test_non_finite_json_and_duplicate_keys(tmp_path):
    path = write(tmp_path / "d", "campaign")
    text = (path / "manifest.json").read_text()
    (path / "manifest.json").write_text(
        text.replace('"metadata": {}', '"metadata": {"sigma": NaN}')
    )
    expect_error(path, "manifest.json", "NaN")
    (path / "manifest.json").write_text(
        text.replace('"kind": "campaign",', '"kind": "campaign", "kind": "campaign",')
    )
    expect_error(path, "manifest.json", "field 'kind'", "duplicate key")


def test_expected_kind(tmp_path):
    path = write(tmp_path / "d", "goniometer")
    expect_error(path, "field 'kind'", "expected 'campaign'", expected_kind="campaign")
    assert load_dataset(path, expected_kind=("campaign", "goniometer")).kind == "goniometer"


# --------------------------------------------------------------------------------------------
# Table content errors: file, line and field named


# Rules over several columns name them all.
MULTI_COLUMN_FIELDS = {
    ("poses", "qw", "2.0"): "qw,qx,qy,qz",
    ("dld_readings", "phase", "dark1"): "sighting_id,reading,phase",
}


@pytest.mark.parametrize(
    ("kind", "table", "line", "field", "value", "fragment"),
    [
        ("campaign", "sightings", 17, "u", "nan", "not a finite number ('nan')"),
        ("campaign", "sightings", 3, "v", "-inf", "not a finite number ('-inf')"),
        ("campaign", "sightings", 4, "u", "1e999", "not a finite number ('1e999')"),
        ("campaign", "sightings", 5, "u", "0.1x", "not a number ('0.1x')"),
        ("campaign", "sightings", 6, "u", " 0.1", "not a number"),
        ("campaign", "sightings", 7, "u", "1.0000001", "exceeds 1"),
        ("campaign", "sightings", 8, "view", "26", "26 is outside [0, 25]"),
        ("campaign", "sightings", 9, "view", "-1", "outside [0, 25]"),
        ("campaign", "sightings", 10, "view", "3.0", "not an integer ('3.0')"),
        ("campaign", "sightings", 11, "sigma_u", "0.0", "must be > 0"),
        ("campaign", "sightings", 12, "sigma_v", "-1e-4", "must be > 0"),
        ("campaign", "sightings", 13, "n_readings", "0", "below the minimum 1"),
        ("campaign", "sightings", 14, "led_id", "99999999999999999999", "int64"),
        ("campaign", "sightings", 5, "sighting_id", "5", "duplicate value 5 (first on line 2)"),
        ("campaign", "sightings", 15, "pose_id", "99", "99 is not a pose_id of poses.csv"),
        ("campaign", "sightings", 16, "led_id", "20", "20 is not a led_id of nominal_ceiling.csv"),
        ("campaign", "poses", 3, "qw", "2.0", "quaternion norm"),
        ("campaign", "poses", 4, "station", "-1", "all -1 (not on the bar) or all set"),
        ("campaign", "poses", 5, "orientation_deg", "45", "45 is not one of -1, 0, 90, 180, 270"),
        ("campaign", "poses", 6, "pose_id", "0", "duplicate value 0"),
        ("campaign", "bar", 5, "station_a", "3", "station_a = 3 must be < station_b = 2"),
        ("campaign", "bar", 3, "length_m", "0", "must be > 0"),
        (
            "campaign",
            "dld_readings",
            2,
            "phase",
            "bright",
            "'bright' is not one of dark1, light, dark2",
        ),
        ("campaign", "dld_readings", 3, "x_plus", "65536", "outside [0, 65535]"),
        (
            "campaign",
            "dld_readings",
            4,
            "sighting_id",
            "6",
            "6 is not a sighting_id of sightings.csv",
        ),
        ("campaign", "dld_readings", 5, "reading", "1000", "the sighting has"),
        (
            "campaign",
            "dld_readings",
            3,
            "phase",
            "dark1",
            "duplicate (sighting_id=5, reading=0, phase='dark1')",
        ),
        ("campaign", "nominal_ceiling", 4, "led_id", "-3", "below the minimum 0"),
        ("trajectory", "trajectory_sightings", 9, "t", "-1.0", "values must be non-decreasing"),
        ("trajectory", "trajectory_sightings", 10, "sigma", "0", "must be > 0"),
        (
            "trajectory",
            "dld_readings",
            2,
            "reading",
            "1",
            "reading 1 but the sighting has 1 reading",
        ),
        ("goniometer", "goniometer", 5, "led_distance_m", "-0.6", "must be > 0"),
        ("goniometer", "goniometer", 6, "azimuth_rad", "7", "exceeds"),
        ("truth", "truth_trajectory", 6, "t", "0.0", "strictly increasing"),
        ("truth", "truth_ceiling", 3, "z", "NaN", "not a finite number ('NaN')"),
    ],
)
def test_value_errors_name_file_line_and_field(tmp_path, kind, table, line, field, value, fragment):
    path = write(tmp_path / "d", kind)
    file = edit_table(path, table, set_cell(line, field, value))
    named = MULTI_COLUMN_FIELDS.get((table, field, value), field)
    expect_error(path, file, f"line {line}", f"field '{named}'", fragment)


def test_led_ids_checked_against_declared_led_count(tmp_path):
    tables = make_tables("validation")
    del tables["nominal_ceiling"]
    path = write(tmp_path / "d", "validation", tables, metadata={"n_leds": 20})
    file = edit_table(path, "sightings", set_cell(7, "led_id", "20"))
    expect_error(path, file, "line 7", "field 'led_id'", "metadata.n_leds = 20")
    layout = {"n_rows": 2, "strips_per_row": 1, "leds_per_strip": 8}
    with pytest.raises(
        DatasetError, match=r"field 'metadata.n_leds'.*does not match metadata.layout"
    ):
        write(tmp_path / "e", "validation", tables, metadata={"n_leds": 20, "layout": layout})
    with pytest.raises(
        DatasetError, match=r"sightings.csv, line \d+, field 'led_id': \d+ ≥ metadata.n_leds = 16"
    ):
        write(tmp_path / "e", "validation", tables, metadata={"layout": layout})


def test_incomplete_dld_reading(tmp_path):
    path = write(tmp_path / "d", "campaign")
    file = edit_table(
        path, "dld_readings", lambda t: "\n".join(t.split("\n")[:3] + t.split("\n")[4:])
    )
    expect_error(path, file, "line 2", "field 'phase'", "exactly three rows")


def test_bar_table_required_when_poses_are_on_the_bar(tmp_path):
    tables = make_tables("campaign")
    del tables["bar"]
    with pytest.raises(
        DatasetError, match=r"poses.csv, line 2, field 'bar_position': .*no 'bar' table"
    ):
        write(tmp_path / "d", "campaign", tables)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    ("edit", "line", "field", "fragment"),
    [
        (
            lambda t: (
                "\n".join(",".join(r.split(",")[:5] + r.split(",")[6:]) for r in t.split("\n")[:-1])
                + "\n"
            ),
            1,
            "v",
            "missing column",
        ),
        (
            lambda t: (
                "\n".join(
                    r + (",extra" if i == 0 else ",1") for i, r in enumerate(t.split("\n")[:-1])
                )
                + "\n"
            ),
            1,
            "extra",
            "unknown column",
        ),
        (lambda t: t.replace("view,u,v", "view,v,u", 1), 1, "v", "column out of order"),
        (lambda t: t.replace("view,u,v", "view,u,u", 1), 1, "u", "duplicate column"),
        (lambda t: t.replace("sighting_id", "Sighting_id", 1), 1, "Sighting_id", "unknown column"),
    ],
)
def test_header_errors(tmp_path, edit, line, field, fragment):
    path = write(tmp_path / "d", "campaign")
    file = edit_table(path, "sightings", edit)
    expect_error(path, file, f"line {line}", f"field '{field}'", fragment)


@pytest.mark.parametrize(
    ("edit", "line", "fragment"),
    [
        (
            lambda t: t.replace("\n", "\n# a comment\n", 2).replace("\n# a comment\n", "\n", 1),
            3,
            "comment lines are not allowed",
        ),
        (lambda t: t.replace("\n", "\n\n", 2).replace("\n\n", "\n", 1), 3, "empty line"),
        (lambda t: t.replace("\n", "\r\n"), 1, "carriage return"),
        (
            lambda t: "\n".join([*t.split("\n")[:3], t.split("\n")[3] + ",1", *t.split("\n")[4:]]),
            4,
            "10 fields, the header has 9",
        ),
        (lambda t: "\ufeff" + t, 1, "byte-order mark"),
    ],
)
def test_syntax_errors(tmp_path, edit, line, fragment):
    path = write(tmp_path / "d", "campaign")
    file = edit_table(path, "sightings", edit)
    expect_error(path, file, f"line {line}", fragment)


def test_empty_table_is_rejected(tmp_path):
    path = write(tmp_path / "d", "campaign")
    file = edit_table(path, "bar", lambda t: t.split("\n")[0] + "\n")
    expect_error(path, file, "line 2", "no data rows")
    with pytest.raises(DatasetError, match=r"bar.csv, line 2: .*no data rows"):
        with DatasetWriter(tmp_path / "e", "campaign", "c", "t") as w:
            w.add_table("bar", {"station_a": [], "station_b": [], "length_m": []})
    assert not (tmp_path / "e").exists()


def test_truncated_last_line(tmp_path):
    path = write(tmp_path / "d", "campaign")
    size = (path / "sightings.csv").stat().st_size
    file = edit_table(
        path, "sightings", lambda t: t.encode()[: size // 2].decode(), fix_manifest=False
    )
    n_lines = (path / "sightings.csv").read_bytes().count(b"\n") + 1
    expect_error(path, file, f"line {n_lines}", "no newline", "truncated")
    # Even with a manifest re-signed for the cut file, a missing final newline is truncation.
    edit_table(path, "sightings", lambda t: t, fix_manifest=True)
    expect_error(path, file, "no newline")


def test_truncated_at_a_line_boundary(tmp_path):
    path = write(tmp_path / "d", "campaign")
    file = edit_table(
        path, "sightings", lambda t: "\n".join(t.split("\n")[:11]) + "\n", fix_manifest=False
    )
    expect_error(
        path,
        file,
        "line 11",
        "10 data rows",
        "field 'tables.sightings.rows' declares 30",
        "truncated",
    )


def test_modified_file_fails_its_hash(tmp_path):
    path = write(tmp_path / "d", "campaign")
    file = edit_table(path, "poses", lambda t: t.replace(",90,", ",180,", 1), fix_manifest=False)
    expect_error(path, file, "field 'tables.poses.sha256'", "file modified")


def test_missing_table_file(tmp_path):
    path = write(tmp_path / "d", "campaign")
    (path / "bar.csv").unlink()
    expect_error(path, "bar.csv", "missing", "tables.bar.file")


# --------------------------------------------------------------------------------------------
# Writer: validation, atomicity, overwrite


def test_writer_rejects_bad_columns(tmp_path):
    good = make_tables("campaign")["sightings"]
    target = tmp_path / "d"
    cases = [
        ({**good, "view": good["view"].astype(float)}, "field 'view': expected integers"),
        (
            {**good, "u": np.where(np.arange(30) == 4, np.nan, good["u"])},
            "sightings.csv, line 6, field 'u': not a finite number ('nan')",
        ),
        ({k: v for k, v in good.items() if k != "sigma_v"}, "field 'sigma_v': missing column"),
        ({**good, "extra": good["u"]}, "field 'extra': unknown column"),
        ({**good, "v": good["v"][:-1]}, "field 'v': 29 values"),
        ({**good, "u": good["u"].reshape(5, 6)}, "field 'u': expected a 1-D array"),
    ]
    for cols, fragment in cases:
        w = DatasetWriter(target, "campaign", "c", "t")
        with pytest.raises(DatasetError) as info:
            w.add_table("sightings", cols)
        assert fragment in str(info.value)
    w = DatasetWriter(target, "campaign", "c", "t")
    w.add_table("bar", make_tables("campaign")["bar"])
    with pytest.raises(DatasetError, match="added twice"):
        w.add_table("bar", make_tables("campaign")["bar"])
    with pytest.raises(DatasetError, match="unknown table"):
        w.add_table("ceiling_map", {})
    with pytest.raises(DatasetError, match="field 'kind'"):
        DatasetWriter(target, "film", "c", "t")
    with pytest.raises(DatasetError, match="metadata field 'sigma': not a finite number"):
        w.set_metadata(sigma=float("nan"))
    assert not target.exists()


@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_interrupted_writer_leaves_nothing(tmp_path, exc):
    with pytest.raises(type(exc)):
        with DatasetWriter(tmp_path / "d", "campaign", "c", "t") as w:
            for name, cols in make_tables("campaign").items():
                w.add_table(name, cols)
            raise exc
    assert os.listdir(tmp_path) == []
    with pytest.raises(RuntimeError, match="aborted"):
        w.add_table("bar", make_tables("campaign")["bar"])


def test_failure_while_installing_leaves_nothing(tmp_path, monkeypatch):
    real_rename = os.rename

    def interrupted(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "rename", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write(tmp_path / "d", "campaign")
    monkeypatch.setattr(os, "rename", real_rename)
    assert os.listdir(tmp_path) == []


def test_commit_validation_error_leaves_nothing(tmp_path):
    tables = make_tables("campaign")
    tables["sightings"]["pose_id"][3] = 42
    with pytest.raises(
        DatasetError, match=r"sightings.csv, line 5, field 'pose_id': 42 is not a pose_id"
    ):
        write(tmp_path / "d", "campaign", tables)
    assert os.listdir(tmp_path) == []


def test_existing_target_is_refused_without_overwrite(tmp_path):
    path = write(tmp_path / "d", "campaign")
    before = {f: (path / f).read_bytes() for f in os.listdir(path)}
    with pytest.raises(FileExistsError, match="overwrite=True"):
        write(path, "validation")
    assert {f: (path / f).read_bytes() for f in os.listdir(path)} == before


def test_target_created_meanwhile_is_refused(tmp_path):
    w = DatasetWriter(tmp_path / "d", "goniometer", "g", "t")
    w.add_table("goniometer", make_tables("goniometer")["goniometer"])
    write(tmp_path / "d", "campaign")
    with pytest.raises(FileExistsError):
        w.commit()
    assert load_dataset(tmp_path / "d").kind == "campaign"
    assert sorted(os.listdir(tmp_path)) == ["d"]


def test_overwrite_replaces_and_cleans_up(tmp_path):
    path = write(tmp_path / "d", "campaign")
    write(path, "goniometer", overwrite=True)
    assert load_dataset(path).kind == "goniometer"
    assert "poses.csv" not in os.listdir(path)
    assert os.listdir(tmp_path) == ["d"]


def test_overwrite_interrupted_keeps_the_old_dataset(tmp_path, monkeypatch):
    path = write(tmp_path / "d", "campaign")
    real_rename = os.rename
    calls = []

    def second_fails(src, dst):
        calls.append((src, dst))
        if len(calls) == 2:  # old aside worked; new in is interrupted
            raise KeyboardInterrupt
        return real_rename(src, dst)

    monkeypatch.setattr(os, "rename", second_fails)
    with pytest.raises(KeyboardInterrupt):
        write(path, "goniometer", overwrite=True)
    monkeypatch.setattr(os, "rename", real_rename)
    assert load_dataset(path).kind == "campaign"
    assert os.listdir(tmp_path) == ["d"]


def test_overwrite_refuses_what_is_not_a_dataset(tmp_path):
    precious = tmp_path / "results"
    precious.mkdir()
    (precious / "thesis.tex").write_text("do not delete")
    with pytest.raises(FileExistsError, match="not a hiball dataset"):
        write(precious, "campaign", overwrite=True)
    assert (precious / "thesis.tex").read_text() == "do not delete"
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileExistsError, match="not a dataset directory"):
        write(tmp_path / "file", "campaign", overwrite=True)
    empty = tmp_path / "empty"
    empty.mkdir()
    write(empty, "campaign", overwrite=True)
    assert load_dataset(empty).kind == "campaign"
    assert sorted(os.listdir(tmp_path)) == ["empty", "file", "results"]


def test_writer_is_single_use(tmp_path):
    w = DatasetWriter(tmp_path / "d", "goniometer", "g", "t")
    w.add_table("goniometer", make_tables("goniometer")["goniometer"])
    assert w.commit() == tmp_path / "d"
    with pytest.raises(RuntimeError, match="committed"):
        w.commit()


def test_atomic_write_helpers(tmp_path):
    p = tmp_path / "sub" / "report.txt"
    ds.atomic_write_text(p, "first\n")
    ds.atomic_write_bytes(p, b"second\n")
    assert p.read_bytes() == b"second\n"
    assert os.listdir(p.parent) == ["report.txt"]


def test_atomic_write_failure_keeps_old_content(tmp_path, monkeypatch):
    p = tmp_path / "report.txt"
    p.write_text("old\n")

    def fail(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(KeyboardInterrupt):
        ds.atomic_write_text(p, "new\n")
    assert p.read_text() == "old\n"
    assert os.listdir(tmp_path) == ["report.txt"]


# --------------------------------------------------------------------------------------------
# Truth against measurements


def test_check_truth(tmp_path):
    meas = load_dataset(write(tmp_path / "m", "campaign", dataset_id="meas-1"))
    truth = load_dataset(write(tmp_path / "t", "truth"))
    ds.check_truth(truth, meas)
    other = load_dataset(write(tmp_path / "t2", "truth", measurement_dataset_id="meas-2"))
    with pytest.raises(DatasetError, match=r"field 'metadata.measurement_dataset_id'.*'meas-2'"):
        ds.check_truth(other, meas)
    tables = make_tables("truth")
    tables["truth_poses"] = {k: v[:-1] for k, v in tables["truth_poses"].items()}
    short = load_dataset(write(tmp_path / "t3", "truth", tables))
    with pytest.raises(
        DatasetError, match=r"poses.csv, line 9, field 'pose_id': pose 7 has no row"
    ):
        ds.check_truth(short, meas)


# --------------------------------------------------------------------------------------------
# Ceiling map CSV (docs/system.md: ceiling)


def test_ceiling_csv_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    ids = rng.permutation(50)
    xyz = rng.normal(size=(50, 3))
    xyz[0] = NASTY[:3]
    sigma = rng.uniform(1e-6, 1e-3, size=(50, 3))
    ds.write_ceiling_csv(tmp_path / "map.csv", ids, xyz)
    ds.write_ceiling_csv(tmp_path / "cal.csv", ids, xyz, sigma)
    assert (tmp_path / "map.csv").read_text().startswith("led_id,x,y,z\n")
    assert (tmp_path / "cal.csv").read_text().startswith("led_id,x,y,z,sx,sy,sz\n")
    i, p, s = ds.read_ceiling_csv(tmp_path / "map.csv", require_contiguous=True)
    assert s is None and np.array_equal(i, ids) and i.dtype == np.int64
    assert np.array_equal(p.view(np.int64), xyz.view(np.int64))
    i, p, s = ds.read_ceiling_csv(tmp_path / "cal.csv")
    assert np.array_equal(i, ids) and np.array_equal(p, xyz) and np.array_equal(s, sigma)
    assert p.shape == s.shape == (50, 3)


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        (
            "led_id,x,y,z\n0,0,0,0\n1,0,0,0\n0,1,1,1\n",
            "line 4, field 'led_id': duplicate value 0 (first on line 2)",
        ),
        ("led_id,x,y,z\n0,0,0,0\n-1,0,0,0\n", "line 3, field 'led_id': -1 is below the minimum 0"),
        ("led_id,x,y,z\n0,0,nan,0\n", "line 2, field 'y': not a finite number ('nan')"),
        ("led_id,x,y,z,sx,sy,sz\n0,0,0,0,1e-3,0,1e-3\n", "line 2, field 'sy': 0 must be > 0"),
        ("led_id,x,y,z,sx\n0,0,0,0,1e-3\n", "line 1, field 'sy': missing column"),
        ("led,x,y,z\n0,0,0,0\n", "line 1, field 'led': unknown column"),
        ("led_id,x,y\n0,0,0\n", "line 1, field 'z': missing column"),
        ("led_id,x,y,z\n0,0,0,0", "line 2: last line has no newline"),
        ("led_id,x,y,z\n", "line 2: table 'ceiling_map' has no data rows"),
    ],
)
def test_ceiling_csv_errors(tmp_path, text, fragment):
    p = tmp_path / "map.csv"
    p.write_text(text)
    with pytest.raises(DatasetError) as info:
        ds.read_ceiling_csv(p)
    assert str(info.value).startswith(f"{p}, ")
    assert fragment in str(info.value)


def test_ceiling_csv_contiguity_and_writer_errors(tmp_path):
    p = tmp_path / "map.csv"
    ds.write_ceiling_csv(p, [0, 1, 3], np.zeros((3, 3)))
    assert ds.read_ceiling_csv(p)[0].tolist() == [0, 1, 3]
    with pytest.raises(
        DatasetError, match=r"line 4, field 'led_id': ids must be 0..2: 3 present, 2 missing"
    ):
        ds.read_ceiling_csv(p, require_contiguous=True)
    with pytest.raises(DatasetError, match=r"expected \(N,\) and \(N, 3\)"):
        ds.write_ceiling_csv(tmp_path / "bad.csv", [0, 1], np.zeros((3, 3)))
    with pytest.raises(DatasetError, match="line 3, field 'sz': -1 must be > 0"):
        ds.write_ceiling_csv(
            tmp_path / "bad.csv", [0, 1], np.zeros((2, 3)), [[1, 1, 1], [1, 1, -1]]
        )
    with pytest.raises(DatasetError, match="line 2, field 'x': not a finite number"):
        ds.write_ceiling_csv(tmp_path / "bad.csv", [0], [[np.inf, 0, 0]])
    assert sorted(os.listdir(tmp_path)) == ["map.csv"]


def test_ceiling_covariance_round_trip_and_refusals(tmp_path):
    rng = np.random.default_rng(3)
    A = rng.normal(size=(4, 3, 3)) * 1e-5
    shape = A @ np.swapaxes(A, 1, 2) + np.eye(3) * 1e-12
    world = 2 * shape
    p = tmp_path / "ceiling_covariance.csv"
    ds.write_ceiling_covariance_csv(p, np.arange(4), [1, 5, 0, 9], shape, world)
    ids, n, s, w = ds.read_ceiling_covariance_csv(p)
    assert ids.tolist() == [0, 1, 2, 3] and n.tolist() == [1, 5, 0, 9]
    np.testing.assert_array_equal(s, shape)
    np.testing.assert_array_equal(w, world)
    bad = shape.copy()
    bad[2] = -np.eye(3) * 1e-10
    ds.write_ceiling_covariance_csv(p, np.arange(4), [1, 5, 0, 9], bad, world)
    with pytest.raises(ds.DatasetError, match=r"line 4, field 'shape_xx'.*positive definite"):
        ds.read_ceiling_covariance_csv(p)
    p.write_text(p.read_text().replace("led_id,n_poses", "led_id,n_pose"))
    with pytest.raises(ds.DatasetError, match="n_pose"):
        ds.read_ceiling_covariance_csv(p)


def test_truth_ceiling_is_a_valid_ceiling_map(tmp_path):
    path = write(tmp_path / "t", "truth")
    ids, xyz, sigma = ds.read_ceiling_csv(path / "truth_ceiling.csv")
    assert sigma is None and np.array_equal(ids, np.arange(20))
    assert np.array_equal(xyz[:, 2], load_dataset(path).table("truth_ceiling")["z"])


# --------------------------------------------------------------------------------------------
# Command line and documentation


def test_main_summary_and_errors(tmp_path, capsys):
    meas = write(tmp_path / "m", "campaign", dataset_id="meas-1")
    truth = write(tmp_path / "t", "truth")
    assert ds.main([str(meas), str(truth)]) == 0
    out = capsys.readouterr().out
    assert "kind 'campaign'" in out and "table sightings (sightings.csv): 30 rows" in out
    assert "consistent with" in out
    edit_table(meas, "sightings", set_cell(4, "view", "30"))
    assert ds.main([str(meas)]) == 2
    err = capsys.readouterr().err
    assert "sightings.csv, line 4, field 'view': 30 is outside [0, 25]" in err


def test_module_entry_point(tmp_path):
    path = write(tmp_path / "d", "goniometer")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    ok = subprocess.run(
        [sys.executable, "-m", "hiball_graph.dataset", str(path)],
        capture_output=True,
        text=True,
        env=env,
    )
    assert ok.returncode == 0 and "kind 'goniometer'" in ok.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "hiball_graph.dataset", str(tmp_path / "x")],
        capture_output=True,
        text=True,
        env=env,
    )
    assert bad.returncode == 2 and "no such dataset directory" in bad.stderr


def test_readme_documents_every_table_and_column():
    readme = (ROOT / "datasets" / "README.md").read_text()
    assert ds.schema_markdown() in readme, (
        "regenerate with python -m hiball_graph.dataset --schema-markdown"
    )
    for name in [*ds.KINDS, "manifest.json", "format_version", "measurement_dataset_id"]:
        assert name in readme

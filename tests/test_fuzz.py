"""Fuzz harness: each kind of dataset (campaign, validation, trajectory, goniometer), the head
file and the ceiling map, mutated the ways users and disks break them, through the ``hiball``
entry point in-process. Every run must end in a clean refusal (exit 2, exactly one line on
stderr, naming the file) or a flagged result (a warning or "not usable" on stderr), never a
traceback, an internal error or a hang; the format-level mutations are also refused by
``hiball check``. A representative subset runs by default, the whole set with ``-m slow``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from hiball_graph.cli import main

# -- base datasets (small: a few seconds in all) -------------------------------------------------

_SIMULATE = {
    "campaign": ["--rows", "12", "--strips", "4", "--positions", "14", "--readings", "20"],
    "validation": ["--rows", "12", "--strips", "4", "--poses", "20", "--readings", "20"],
    "trajectory": ["--duration", "1.0"],
    "goniometer": ["--step-deg", "1.0"],
}


@pytest.fixture(scope="module")
def bases(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("fuzz-bases")
    out = {}
    for kind, extra in _SIMULATE.items():
        assert main(["simulate", kind, "-o", str(root / kind), "-q", *extra]) == 0
        out[kind] = root / kind
    return out


# -- editing helpers -----------------------------------------------------------------------------


def rehash(meas: Path) -> None:
    """Make the manifest agree with the files again (SHA-256 and row counts)."""
    m = json.loads((meas / "manifest.json").read_text())
    for entry in m["tables"].values():
        data = (meas / entry["file"]).read_bytes()
        entry["sha256"] = hashlib.sha256(data).hexdigest()
        entry["rows"] = data.count(b"\n") - 1
    for entry in m["files"].values():
        entry["sha256"] = hashlib.sha256((meas / entry["file"]).read_bytes()).hexdigest()
    (meas / "manifest.json").write_text(json.dumps(m, indent=1) + "\n")


def edit_csv(path: Path, fn: Callable[[list[str], list[list[str]]], None]) -> None:
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    rows = [ln.split(",") for ln in lines[1:]]
    fn(header, rows)
    path.write_text("\n".join([",".join(header), *(",".join(r) for r in rows)]) + "\n")


def set_cell(table: str, column: str, value: str, row: int = 3, rehashed: bool = True):
    def apply(d: Path) -> None:
        def fn(header, rows):
            rows[row][header.index(column)] = value

        edit_csv(d / "measurements" / table, fn)
        if rehashed:
            rehash(d / "measurements")

    return apply


def scale_column(table: str, column: str, factor: float):
    def apply(d: Path) -> None:
        def fn(header, rows):
            k = header.index(column)
            for r in rows:
                r[k] = repr(float(r[k]) * factor)

        edit_csv(d / "measurements" / table, fn)
        rehash(d / "measurements")

    return apply


def drop_column(table: str, column: str):
    def apply(d: Path) -> None:
        def fn(header, rows):
            k = header.index(column)
            del header[k]
            for r in rows:
                del r[k]

        edit_csv(d / "measurements" / table, fn)
        rehash(d / "measurements")

    return apply


def extra_column(table: str):
    def apply(d: Path) -> None:
        def fn(header, rows):
            header.append("bogus")
            for r in rows:
                r.append("1")

        edit_csv(d / "measurements" / table, fn)
        rehash(d / "measurements")

    return apply


def duplicate_row(table: str, row: int = 2):
    def apply(d: Path) -> None:
        edit_csv(d / "measurements" / table, lambda h, rows: rows.insert(row + 1, list(rows[row])))
        rehash(d / "measurements")

    return apply


def truncate(table: str):
    def apply(d: Path) -> None:
        p = d / "measurements" / table
        data = p.read_bytes()
        p.write_bytes(data[: len(data) // 2])

    return apply


def fifo(table: str):
    def apply(d: Path) -> None:
        p = d / "measurements" / table
        p.unlink()
        os.mkfifo(p)

    return apply


def dev_zero(table: str):
    def apply(d: Path) -> None:
        p = d / "measurements" / table
        p.unlink()
        p.symlink_to("/dev/zero")

    return apply


def symlink_out(table: str):
    def apply(d: Path) -> None:
        p = d / "measurements" / table
        outside = d / f"outside-{table}"
        shutil.move(p, outside)
        p.symlink_to(outside)

    return apply


def manifest_text(text: str):
    def apply(d: Path) -> None:
        (d / "measurements" / "manifest.json").write_text(text)

    return apply


def manifest_version_2(d: Path) -> None:
    p = d / "measurements" / "manifest.json"
    m = json.loads(p.read_text())
    m["format_version"] = 2
    p.write_text(json.dumps(m, indent=1) + "\n")


def keep_rows(table: str, predicate: Callable[[dict[str, str]], bool]):
    def apply(d: Path) -> None:
        def fn(header, rows):
            rows[:] = [r for r in rows if predicate(dict(zip(header, r)))]

        edit_csv(d / "measurements" / table, fn)
        rehash(d / "measurements")

    return apply


def single_bar_position(d: Path) -> None:
    keep = None

    def poses(header, rows):
        nonlocal keep
        rows[:] = [r for r in rows if r[header.index("bar_position")] in ("0", "-1")]
        keep = {r[header.index("pose_id")] for r in rows}

    edit_csv(d / "measurements" / "poses.csv", poses)
    edit_csv(
        d / "measurements" / "sightings.csv",
        lambda h, rows: rows.__setitem__(
            slice(None), [r for r in rows if r[h.index("pose_id")] in keep]
        ),
    )
    rehash(d / "measurements")


def times(fn: Callable[[list[float]], list[float]]):
    def apply(d: Path) -> None:
        def edit(header, rows):
            k = header.index("t")
            new = fn([float(r[k]) for r in rows])
            for r, t in zip(rows, new):
                r[k] = repr(t)

        edit_csv(d / "measurements" / "trajectory_sightings.csv", edit)
        rehash(d / "measurements")

    return apply


def duplicate_times(ts: list[float]) -> list[float]:
    out = list(ts)
    for i in range(10, len(out) - 1, 7):
        out[i + 1] = out[i]
    return out


def head_edit(fn: Callable[[dict], None] | None = None, text: str | None = None):
    """Edit the dataset's head.json (and its checksum)."""

    def apply(d: Path) -> None:
        p = d / "measurements" / "head.json"
        if text is not None:
            p.write_text(text)
        else:
            h = json.loads(p.read_text())
            fn(h)
            p.write_text(json.dumps(h, indent=1))
        rehash(d / "measurements")

    return apply


def _neg_focal(h: dict) -> None:
    for v in h["views"]:
        v["alpha"], v["beta"] = -v["alpha"], -v["beta"]


def _zero_quaternion(h: dict) -> None:
    h["sensors"][2]["camera_from_head_wxyz"] = [0.0, 0.0, 0.0, 0.0]


def _nan_in_head(h: dict) -> None:
    h["views"][4]["u0"] = float("nan")  # json.dumps writes NaN, which JSON does not have


def _map_edit(kind: str) -> Callable[[Path], None]:
    """Mutations of the ceiling map given with --ceiling (map.csv beside the dataset)."""

    def nan(p: Path) -> None:
        edit_csv(p, lambda h, rows: rows[3].__setitem__(h.index("x"), "nan"))

    def huge(p: Path) -> None:
        edit_csv(p, lambda h, rows: rows[3].__setitem__(h.index("y"), "1e300"))

    def missing(p: Path) -> None:
        def fn(h, rows):
            k = h.index("z")
            del h[k]
            for r in rows:
                del r[k]

        edit_csv(p, fn)

    def dup(p: Path) -> None:
        edit_csv(p, lambda h, rows: rows.insert(3, list(rows[2])))

    def make_fifo(p: Path) -> None:
        p.unlink()
        os.mkfifo(p)

    def zero(p: Path) -> None:
        p.unlink()
        p.symlink_to("/dev/zero")

    return {
        "nan": nan,
        "huge": huge,
        "missing": missing,
        "dup": dup,
        "fifo": make_fifo,
        "devzero": zero,
    }[kind]


# -- the cases -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    name: str
    kind: str  # campaign | validation | trajectory | goniometer
    apply: Callable[[Path], None]
    expect: str  # "refuse" | "flag"
    names: str  # what the one-line message must name
    check: bool = False  # `hiball check` must refuse it too
    fast: bool = False
    map_mutation: str | None = None  # mutate the --ceiling map instead
    head_file: bool = False  # give the mutated head.json with --head FILE


def _table_cases(kind: str, table: str, float_col: str, huge_col: str, int_col: str):
    fast = {"campaign": ("nan", "fifo"), "validation": ("missing",), "trajectory": ("devzero",)}
    fast |= {"goniometer": ("symlink_out",)}
    cases = [
        ("missing", drop_column(table, float_col), True),
        ("extra", extra_column(table), True),
        ("nan", set_cell(table, float_col, "nan"), True),
        ("inf", set_cell(table, float_col, "inf"), True),
        ("huge", set_cell(table, huge_col, "1e300"), False),
        ("wrong_type", set_cell(table, int_col, "abc"), True),
        ("truncated", truncate(table), True),
        ("duplicate_row", duplicate_row(table), True),
        ("fifo", fifo(table), True),
        ("devzero", dev_zero(table), True),
        ("symlink_out", symlink_out(table), True),
        ("wrong_hash", set_cell(table, float_col, "0.125", rehashed=False), True),
    ]
    return [
        Case(f"{kind}-{table}-{n}", kind, f, "refuse", table, check, n in fast.get(kind, ()))
        for n, f, check in cases
    ]


CASES: list[Case] = [
    *_table_cases("campaign", "sightings.csv", "u", "sigma_u", "led_id"),
    *_table_cases("campaign", "poses.csv", "qx", "x", "station"),
    *_table_cases("validation", "sightings.csv", "v", "sigma_v", "view"),
    *_table_cases("trajectory", "trajectory_sightings.csv", "u", "sigma", "led_id"),
    *_table_cases("goniometer", "goniometer.csv", "u", "led_distance_m", "view"),
    Case("campaign-bar-nan", "campaign", set_cell("bar.csv", "length_m", "nan", 1), "refuse",
         "bar.csv", check=True),
    # the manifest
    Case("campaign-manifest-not-json", "campaign", manifest_text("{not json"), "refuse",
         "manifest.json", check=True),
    Case("campaign-manifest-version-2", "campaign", manifest_version_2, "refuse", "manifest.json",
         check=True, fast=True),
    Case("trajectory-manifest-empty", "trajectory", manifest_text(""), "refuse", "manifest.json",
         check=True),
    # the head file: as the dataset's attachment, and as --head FILE
    Case("campaign-head-not-json", "campaign", head_edit(text="{]"), "refuse", "head.json",
         check=True),
    Case("campaign-head-version-2", "campaign", head_edit(lambda h: h.update(version=2)),
         "refuse", "head.json", check=True),
    Case("campaign-head-missing-field", "campaign", head_edit(lambda h: h.pop("views")),
         "refuse", "head.json", check=True, fast=True),
    Case("campaign-head-nan", "campaign", head_edit(_nan_in_head), "refuse", "head.json",
         check=True),
    Case("campaign-head-zero-quaternion", "campaign", head_edit(_zero_quaternion), "refuse",
         "head.json", check=True),
    Case("campaign-head-negative-focal", "campaign", head_edit(_neg_focal), "refuse",
         "head.json", check=True, fast=True),
    Case("trajectory-head-file-negative-focal", "trajectory", head_edit(_neg_focal), "refuse",
         "head.json", fast=True, head_file=True),
    Case("validation-head-file-zero-quaternion", "validation", head_edit(_zero_quaternion),
         "refuse", "head.json", head_file=True),
    Case("goniometer-head-negative-focal", "goniometer", head_edit(_neg_focal), "refuse",
         "head.json", check=True),
    # well-formed but absurd
    Case("campaign-sigma-1e-300", "campaign", set_cell("sightings.csv", "sigma_u", "1e-300", 5),
         "refuse", "sightings.csv", fast=True),
    Case("campaign-pose-1km", "campaign", set_cell("poses.csv", "x", "1000.5", 7), "refuse",
         "poses.csv", fast=True),
    Case("campaign-pose-30cm", "campaign", set_cell("poses.csv", "y", "0.3", 9), "refuse",
         "poses.csv"),
    Case("campaign-bar-x4e6", "campaign", scale_column("bar.csv", "length_m", 4e6), "refuse",
         "bar.csv", fast=True),
    Case("campaign-bar-x1.2", "campaign", scale_column("bar.csv", "length_m", 1.2), "refuse",
         "bar.csv"),
    Case("campaign-single-bar-position", "campaign", single_bar_position, "refuse", "poses.csv",
         fast=True),
    Case("validation-sigma-1e-300", "validation", set_cell("sightings.csv", "sigma_u", "1e-300"),
         "refuse", "sightings.csv"),
    Case("trajectory-duplicate-times", "trajectory", times(duplicate_times), "flag",
         "trajectory_sightings.csv", fast=True),
    Case("trajectory-equal-times", "trajectory", times(lambda ts: [0.25] * len(ts)), "refuse",
         "trajectory_sightings.csv", fast=True),
    Case("trajectory-one-sighting", "trajectory",
         keep_rows("trajectory_sightings.csv", lambda r: r["sighting_id"] == "0"), "refuse",
         "trajectory_sightings.csv", fast=True),
    Case("trajectory-sigma-1e-300", "trajectory",
         set_cell("trajectory_sightings.csv", "sigma", "1e-300"), "refuse",
         "trajectory_sightings.csv"),
    Case("goniometer-sigma-1e-300", "goniometer", set_cell("goniometer.csv", "sigma_v", "1e-300"),
         "refuse", "goniometer.csv"),
    # the ceiling map given with --ceiling
    *(
        Case(f"{kind}-map-{m}", kind, lambda d: None, "refuse", "map.csv", map_mutation=m,
             fast=(kind, m) in {("validation", "fifo"), ("trajectory", "huge")})
        for kind in ("validation", "trajectory")
        for m in ("nan", "huge", "missing", "dup", "fifo", "devzero")
    ),
]  # fmt: skip


def _prepare(case: Case, bases: dict[str, Path], tmp: Path) -> tuple[Path, list[str]]:
    """A mutated copy of the base (measurements only: the truth is not under test) and argv."""
    base = bases[case.kind]
    d = tmp / "ds"
    shutil.copytree(base / "measurements", d / "measurements", symlinks=True)
    map_src = (
        base / "truth" / "truth_ceiling.csv"
        if case.kind == "validation"
        else base / "truth" / "reference_ceiling.csv"
    )
    if case.kind in ("validation", "trajectory"):
        shutil.copy(map_src, d / "map.csv")
    if case.head_file:
        head = d / "head.json"
        shutil.copy(d / "measurements" / "head.json", head)
        case.apply(d)  # edits measurements/head.json ...
        shutil.move(d / "measurements" / "head.json", head)  # ... which becomes --head FILE
        shutil.copy(base / "measurements" / "head.json", d / "measurements" / "head.json")
        rehash(d / "measurements")
    elif case.map_mutation:
        _map_edit(case.map_mutation)(d / "map.csv")
    else:
        case.apply(d)
    out = str(tmp / "result")
    argv = {
        "campaign": ["calibrate", str(d), "-o", out, "--covariance", "none", "--no-plots"],
        "validation": ["validate", str(d), "--ceiling", str(d / "map.csv")],
        "trajectory": ["track", str(d), "--ceiling", str(d / "map.csv"), "--method", "scaat"],
        "goniometer": ["intrinsics", str(d), "-o", out, "--no-compare", "--no-tables"],
    }[case.kind]
    if case.kind == "trajectory":
        argv += ["-o", out]
    if case.kind != "validation":
        argv += ["--no-rrd"]
    if case.kind == "goniometer":
        argv += ["--distortion-iterations", "0"]
    if case.head_file:
        argv += ["--head", str(d / "head.json")]
    return d, [*argv, "-q"]


class _Hang(Exception):
    pass


def _run(argv: list[str], capsys) -> tuple[int, str, str]:
    """``hiball`` in-process with a watchdog: a FIFO read would block forever."""

    def on_alarm(signum, frame):
        raise _Hang(f"hiball {argv[0]} hung")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(60)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            rc = main(argv)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    # a warning that escapes the command would be printed on a user's stderr
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], caught
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def _assert_clean(case: Case, rc: int, err: str) -> None:
    assert "Traceback" not in err and "internal error" not in err, err
    lines = [ln for ln in err.strip().splitlines() if ln]
    if case.expect == "refuse":
        assert rc == 2, (rc, err)
        assert len(lines) == 1, err
        assert case.names in lines[0], err
    else:
        assert rc in (0, 1), (rc, err)
        assert any(("warning" in ln or "not usable" in ln) and case.names in ln for ln in lines), (
            err
        )


def _exercise(case: Case, bases, tmp_path, capsys) -> None:
    d, argv = _prepare(case, bases, tmp_path)
    rc, _out, err = _run(argv, capsys)
    _assert_clean(case, rc, err)
    if case.expect == "refuse":
        assert not (tmp_path / "result").exists()  # nothing written
    if case.check:
        rc, _out, check_err = _run(["check", str(d)], capsys)
        assert rc == 2, (rc, check_err)
        assert len(check_err.strip().splitlines()) == 1 and case.names in check_err, check_err
        # the same error as the command's (the same reader and checks)
        assert check_err.split(": error: ", 1)[1] == err.split(": error: ", 1)[1]


@pytest.mark.parametrize("case", [c for c in CASES if c.fast], ids=lambda c: c.name)
def test_fuzz_fast(case: Case, bases, tmp_path, capsys) -> None:
    _exercise(case, bases, tmp_path, capsys)


@pytest.mark.slow
@pytest.mark.parametrize("case", [c for c in CASES if not c.fast], ids=lambda c: c.name)
def test_fuzz_full(case: Case, bases, tmp_path, capsys) -> None:
    _exercise(case, bases, tmp_path, capsys)


def test_every_kind_and_mutation_is_covered() -> None:
    """The harness mutates each kind of dataset, the head file and the map in every listed way."""
    names = {c.name for c in CASES}
    for kind, table in (
        ("campaign", "sightings.csv"),
        ("validation", "sightings.csv"),
        ("trajectory", "trajectory_sightings.csv"),
        ("goniometer", "goniometer.csv"),
    ):
        for m in ("missing", "extra", "nan", "inf", "huge", "wrong_type", "truncated"):
            assert f"{kind}-{table}-{m}" in names
        for m in ("duplicate_row", "fifo", "devzero", "symlink_out", "wrong_hash"):
            assert f"{kind}-{table}-{m}" in names
    for n in (
        "campaign-head-not-json",
        "campaign-head-version-2",
        "campaign-head-missing-field",
        "campaign-head-nan",
        "campaign-head-zero-quaternion",
        "campaign-head-negative-focal",
        "campaign-manifest-not-json",
        "campaign-manifest-version-2",
        "campaign-sigma-1e-300",
        "campaign-pose-1km",
        "campaign-bar-x4e6",
        "campaign-single-bar-position",
        "trajectory-duplicate-times",
        "trajectory-equal-times",
        "trajectory-one-sighting",
        "validation-map-fifo",
        "trajectory-map-huge",
    ):
        assert n in names
    assert sum(c.fast for c in CASES) >= 15

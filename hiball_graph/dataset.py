"""Dataset format v1: one documented on-disk format for every measurement and truth set.

A dataset is a directory holding ``manifest.json`` and CSV tables (one header line, comma
separated, no comments), plus optional attachments (``head.json``...). The manifest names the
kind of data, the units and frames, and every file with its SHA-256 (and row count for tables);
the loader checks all of it and every value against the schemas defined below, and raises
``DatasetError`` naming the file, the 1-based line and the field. The full description, with a
table per schema, is ``datasets/README.md``; the schema tables in it are generated from
``SCHEMAS`` (``python -m hiball_graph.dataset --schema-markdown``) and a test keeps them in sync.

Frames and units (SPEC §1): SI only (m, rad, s). World W is the ceiling frame; a pose is
``world_from_head`` (p_W = R p_H + t) stored as t = (x, y, z) in m and a unit quaternion
(qw, qx, qy, qz); (u, v) are normalized LEPD centroids in [-1, 1].

Truth apart (SPEC §10): a measurement dataset (kind campaign, validation, trajectory,
goniometer) never holds ground truth; truth is a separate dataset of kind "truth" whose
``metadata.measurement_dataset_id`` names the measurements' ``dataset_id``.

Writing is atomic: ``DatasetWriter`` validates everything in memory, writes a temporary sibling
directory, fsyncs it and renames it into place; ``atomic_write_bytes``/``atomic_write_text``
(re-exported from ``hiball_graph.fileio``) do the same for single files.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import re
import secrets
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from hiball_graph.fileio import atomic_write_bytes, atomic_write_text

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "KINDS",
    "MANIFEST_NAME",
    "MEASUREMENT_KINDS",
    "SCHEMAS",
    "Column",
    "Dataset",
    "DatasetError",
    "DatasetWriter",
    "KindRule",
    "TableSchema",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_truth",
    "load_dataset",
    "main",
    "read_ceiling_csv",
    "resolve_dataset",
    "schema_markdown",
    "validate_dataset",
    "write_ceiling_csv",
]

FORMAT_NAME = "hiball-dataset"
FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
QUATERNION_NORM_TOL = 1e-6

#: Canonical units of format v1. The loader does not convert: these values are required.
CANONICAL_UNITS: dict[str, str] = {
    "length": "m",
    "angle": "rad",
    "time": "s",
    "sensor": "normalized [-1,1]",
}
DEFAULT_UNITS: dict[str, str] = {**CANONICAL_UNITS, "current": "ADC counts (0..65535)"}
DEFAULT_FRAMES: dict[str, str] = {
    "world": (
        "W, the ceiling frame (SPEC §1): origin at LED 0 of the chain, x along the first row, "
        "y along the first column, z = x cross y (up by default)"
    ),
    "head": (
        "H (SPEC §1): origin at the centre of the dodecahedron, z along lens 0's axis, "
        "x toward lens 1's azimuth"
    ),
    "pose": (
        "world_from_head: p_W = R p_H + t; t = (x, y, z) in m, R as the unit quaternion "
        "(qw, qx, qy, qz)"
    ),
    "sensor": "(u, v): normalized LEPD centroid of the view's sensor, [-1, 1] per axis",
}
_GONIOMETER_FRAME = (
    "azimuth_rad, elevation_rad: goniometer motor angles as read (SPEC §8); the axes are meant "
    "to cross at H's origin but may not; the rig model belongs to the intrinsics module"
)

_NAME_RE = re.compile(r"[a-z][a-z0-9_]{0,63}")
_FILENAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._:+-]{0,199}")
_SHA_RE = re.compile(r"[0-9a-f]{64}")
_INT_RE = re.compile(r"[-+]?[0-9]+")
_FLOAT_RE = re.compile(r"[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?")
_NON_FINITE = {"nan", "inf", "infinity"}
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


class DatasetError(ValueError):
    """Invalid dataset or table; the message names the file, the 1-based line and the field."""


def _where(file: object, line: int | None = None, field: str | None = None) -> str:
    out = str(file)
    if line is not None:
        out += f", line {line}"
    if field is not None:
        out += f", field '{field}'"
    return out


def _fail(file: object, msg: str, line: int | None = None, field: str | None = None) -> NoReturn:
    raise DatasetError(f"{_where(file, line, field)}: {msg}")


def _num(x: float) -> str:
    """A bound or value for messages: integers without '.0', floats in repr."""
    if isinstance(x, float | np.floating) and float(x).is_integer() and abs(x) < 1e15:
        return str(int(x))
    if isinstance(x, float | np.floating):
        return repr(float(x))
    return str(x)


# --------------------------------------------------------------------------------------------
# Schemas (data): columns, tables, kinds, foreign keys


@dataclass(frozen=True)
class Column:
    """One CSV column: name, dtype ("int" | "float" | "str"), unit, meaning and value checks.

    Floats must always be finite. Bounds are inclusive (``min``, ``max``), exclusive (``gt``) or
    on the magnitude (``abs_max``); ``choices`` lists the allowed values; ``unique`` forbids
    repeats; an ``optional`` column may be absent (see ``TableSchema.optional_groups``).
    """

    name: str
    dtype: str
    unit: str
    doc: str
    min: float | None = None
    max: float | None = None
    gt: float | None = None
    abs_max: float | None = None
    choices: tuple[Any, ...] | None = None
    unique: bool = False
    optional: bool = False

    def __post_init__(self) -> None:
        if self.dtype not in ("int", "float", "str"):
            raise ValueError(f"Column {self.name}: unknown dtype {self.dtype!r}")

    def rule(self) -> str:
        """Human-readable value rule (for the README)."""
        parts = ["finite"] if self.dtype == "float" else []
        if self.min is not None and self.max is not None:
            parts.append(f"in [{_num(self.min)}, {_num(self.max)}]")
        elif self.min is not None:
            parts.append(f"≥ {_num(self.min)}")
        elif self.max is not None:
            parts.append(f"≤ {_num(self.max)}")
        if self.gt is not None:
            parts.append(f"> {_num(self.gt)}")
        if self.abs_max is not None:
            parts.append(f"\\|x\\| ≤ {_num(self.abs_max)}")
        if self.choices is not None:
            parts.append("one of " + ", ".join(str(c) for c in self.choices))
        if self.unique:
            parts.append("unique")
        if self.optional:
            parts.append("optional")
        return ", ".join(parts) if parts else "any"


@dataclass(frozen=True)
class TableSchema:
    """An ordered list of columns plus table-level rules.

    unique_keys: column tuples whose combined values must not repeat.
    ordered_pairs: (a, b) with a < b on every row.
    monotonic: (column, strict): values non-decreasing (strictly increasing if strict).
    quaternions: (qw, qx, qy, qz) column names of a unit quaternion (norm 1 ± 1e-6).
    unset_together: columns that are all -1 ("not set") or all set, row by row.
    optional_groups: optional columns that must appear together or not at all.
    """

    name: str
    doc: str
    columns: tuple[Column, ...]
    min_rows: int = 1
    unique_keys: tuple[tuple[str, ...], ...] = ()
    ordered_pairs: tuple[tuple[str, str], ...] = ()
    monotonic: tuple[tuple[str, bool], ...] = ()
    quaternions: tuple[tuple[str, str, str, str], ...] = ()
    unset_together: tuple[tuple[str, ...], ...] = ()
    optional_groups: tuple[tuple[str, ...], ...] = ()

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.columns)

    def column(self, name: str) -> Column:
        for c in self.columns:
            if c.name == name:
                return c
        raise KeyError(f"table {self.name!r} has no column {name!r}")


@dataclass(frozen=True)
class KindRule:
    """Tables a dataset kind must have (``required``) and may have (``optional``)."""

    doc: str
    required: tuple[str, ...]
    optional: tuple[str, ...]
    min_tables: int = 1

    @property
    def allowed(self) -> tuple[str, ...]:
        return self.required + self.optional


@dataclass(frozen=True)
class _ForeignKey:
    table: str
    column: str
    ref_tables: tuple[str, ...]  # the first one present in the dataset is the reference
    ref_column: str


def _c(name: str, dtype: str, unit: str, doc: str, **checks: Any) -> Column:
    return Column(name, dtype, unit, doc, **checks)


def _sighting_id() -> Column:
    return _c(
        "sighting_id", "int", "-", "id of the sighting, unique in the table", min=0, unique=True
    )


def _led_id(doc: str = "LED address: its 0-based position in the chain (SPEC §4)") -> Column:
    return _c("led_id", "int", "-", doc, min=0)


def _view() -> Column:
    return _c(
        "view", "int", "-", "view index (lens, sensor) of `head.VIEWS` (SPEC §2)", min=0, max=25
    )


def _uv(averaged: bool) -> tuple[Column, ...]:
    what = "mean normalized centroid" if averaged else "normalized centroid of one DLD reading"
    return (
        _c("u", "float", "normalized", f"{what}, sensor u axis", abs_max=1.0),
        _c("v", "float", "normalized", f"{what}, sensor v axis", abs_max=1.0),
    )


def _sems() -> tuple[Column, ...]:
    doc = "standard error of the mean of {} (sample σ / √n_readings)"
    return (
        _c("sigma_u", "float", "normalized", doc.format("u"), gt=0.0),
        _c("sigma_v", "float", "normalized", doc.format("v"), gt=0.0),
    )


def _n_readings() -> Column:
    return _c("n_readings", "int", "-", "valid DLD readings averaged into this sighting", min=1)


def _xyz(what: str, frame: str = "W") -> tuple[Column, ...]:
    return tuple(_c(a, "float", "m", f"{what}, {a} in {frame}") for a in "xyz")


def _quat(what: str) -> tuple[Column, ...]:
    doc = "{} component of the unit quaternion of R (" + what + ")"
    return tuple(
        _c(n, "float", "-", doc.format(p))
        for n, p in (("qw", "w"), ("qx", "x"), ("qy", "y"), ("qz", "z"))
    )


_Q = ("qw", "qx", "qy", "qz")

SCHEMAS: dict[str, TableSchema] = {
    s.name: s
    for s in (
        TableSchema(
            "sightings",
            "One averaged sighting (one LED on one view from one static pose), SPEC §6.",
            (
                _sighting_id(),
                _c("pose_id", "int", "-", "the pose it was taken from (`poses.pose_id`)", min=0),
                _led_id(),
                _view(),
                *_uv(averaged=True),
                *_sems(),
                _n_readings(),
            ),
        ),
        TableSchema(
            "poses",
            "Static HiBall poses of a campaign: the initial guess world_from_head (SPEC §10: the "
            "pose solved against the nominal map, never the truth) and where the head was.",
            (
                _c("pose_id", "int", "-", "id of the pose, unique", min=0, unique=True),
                _c("bar_position", "int", "-", "bar position index, -1 if not on the bar", min=-1),
                _c(
                    "station",
                    "int",
                    "-",
                    "bar station 0..3 the plate is mounted on, -1 if not on the bar",
                    choices=(-1, 0, 1, 2, 3),
                ),
                _c(
                    "orientation_deg",
                    "int",
                    "deg",
                    "plate orientation on the station (a label, not a measured angle), -1 if "
                    "not on the bar",
                    choices=(-1, 0, 90, 180, 270),
                ),
                *_xyz("initial guess of t (head origin)"),
                *_quat("initial guess of world_from_head"),
            ),
            quaternions=(_Q,),
            unset_together=(("bar_position", "station", "orientation_deg"),),
        ),
        TableSchema(
            "bar",
            "Known spacing of the calibration bar's stations (SPEC §6): one row per station pair.",
            (
                _c("station_a", "int", "-", "first station, 0..3", min=0, max=3),
                _c("station_b", "int", "-", "second station, 0..3, > station_a", min=0, max=3),
                _c(
                    "length_m",
                    "float",
                    "m",
                    "known distance between the head origins mounted at the two stations",
                    gt=0.0,
                ),
            ),
            unique_keys=(("station_a", "station_b"),),
            ordered_pairs=(("station_a", "station_b"),),
        ),
        TableSchema(
            "nominal_ceiling",
            "The map the measurements come with: the nominal layout (vendor's map, SPEC §10), "
            "the calibration's initial guess. Never the installed (true) positions.",
            (
                _c(
                    "led_id", "int", "-", "LED address (chain position), unique", min=0, unique=True
                ),
                *_xyz("nominal LED position"),
            ),
        ),
        TableSchema(
            "trajectory_sightings",
            "Tracking stream (SPEC §5, §10): one DLD reading of one LED on one view per row, in "
            "time order.",
            (
                _sighting_id(),
                _c("t", "float", "s", "sighting time (any origin, shared with the truth)"),
                _led_id(),
                _view(),
                *_uv(averaged=False),
                _c("sigma", "float", "normalized", "σ of one reading, per axis (SPEC §3)", gt=0.0),
            ),
            monotonic=(("t", False),),
        ),
        TableSchema(
            "dld_readings",
            "Raw Dark-Light-Dark readings behind sightings (SPEC §3): three rows (phases) per "
            "reading, four 16-bit photocurrents each.",
            (
                _c(
                    "sighting_id",
                    "int",
                    "-",
                    "the sighting (`sighting_id` of the dataset's sightings table)",
                    min=0,
                ),
                _c(
                    "reading",
                    "int",
                    "-",
                    "reading index within the sighting, 0..n_readings-1",
                    min=0,
                ),
                _c(
                    "phase",
                    "str",
                    "-",
                    "dark1 (LED off), light (LED on), dark2 (LED off)",
                    choices=("dark1", "light", "dark2"),
                ),
                *(
                    _c(ch, "int", "ADC counts", f"photocurrent {ch}", min=0, max=65535)
                    for ch in ("x_minus", "x_plus", "y_minus", "y_plus")
                ),
            ),
            unique_keys=(("sighting_id", "reading", "phase"),),
        ),
        TableSchema(
            "goniometer",
            "Intrinsic calibration readings (SPEC §8): the fixed LED seen at one pair of motor "
            "angles, averaged over n_readings.",
            (
                _sighting_id(),
                _c("azimuth_rad", "float", "rad", "azimuth motor angle", abs_max=2 * math.pi),
                _c("elevation_rad", "float", "rad", "elevation motor angle", abs_max=math.pi),
                _c(
                    "led_distance_m",
                    "float",
                    "m",
                    "nominal distance of the fixed LED from the rotation centre (0.6, 1.0, 1.4)",
                    gt=0.0,
                ),
                _view(),
                *_uv(averaged=True),
                *_sems(),
                _n_readings(),
            ),
        ),
        TableSchema(
            "truth_poses",
            "True world_from_head of every static pose (truth datasets only).",
            (
                _c("pose_id", "int", "-", "the measurement's `poses.pose_id`", min=0, unique=True),
                *_xyz("true t (head origin)"),
                *_quat("true world_from_head"),
            ),
            quaternions=(_Q,),
        ),
        TableSchema(
            "truth_trajectory",
            "True motion sampled in time (truth datasets only).",
            (
                _c("t", "float", "s", "time, strictly increasing, same origin as the sightings"),
                *_xyz("true t (head origin)"),
                *_quat("true world_from_head"),
                *(
                    _c(f"v{a}", "float", "m/s", f"velocity of the head origin, {a} in W")
                    for a in "xyz"
                ),
                *(
                    _c(
                        f"w{a}",
                        "float",
                        "rad/s",
                        f"angular velocity, {a} in H (body rate: R' = R Exp(ω dt))",
                    )
                    for a in "xyz"
                ),
            ),
            monotonic=(("t", True),),
            quaternions=(_Q,),
        ),
        TableSchema(
            "truth_ceiling",
            "Installed (true) LED positions (truth datasets only).",
            (
                _c(
                    "led_id", "int", "-", "LED address (chain position), unique", min=0, unique=True
                ),
                *_xyz("true LED position"),
            ),
        ),
        TableSchema(
            "ceiling_map",
            "Standalone ceiling map file (SPEC §4), read by `read_ceiling_csv`; not a dataset "
            "table. Calibrated maps add the 1-σ columns.",
            (
                _c(
                    "led_id", "int", "-", "LED address (chain position), unique", min=0, unique=True
                ),
                *_xyz("LED position"),
                *(
                    _c(f"s{a}", "float", "m", f"1-σ uncertainty of {a}", gt=0.0, optional=True)
                    for a in "xyz"
                ),
            ),
            optional_groups=(("sx", "sy", "sz"),),
        ),
    )
}

KINDS: dict[str, KindRule] = {
    "campaign": KindRule(
        "static calibration campaign (SPEC §6): averaged sightings from bar poses",
        ("sightings", "poses"),
        ("bar", "nominal_ceiling", "dld_readings"),
    ),
    "validation": KindRule(
        "validation set (SPEC §7): static poses, compared with the bar or with truth",
        ("sightings", "poses"),
        ("bar", "nominal_ceiling", "dld_readings"),
    ),
    "trajectory": KindRule(
        "tracking stream (SPEC §5): single-reading sightings in time order",
        ("trajectory_sightings",),
        ("nominal_ceiling", "dld_readings"),
    ),
    "goniometer": KindRule(
        "intrinsic calibration readings on the goniometer (SPEC §8)",
        ("goniometer",),
        ("dld_readings",),
    ),
    "truth": KindRule(
        "ground truth of one measurement dataset (`metadata.measurement_dataset_id`)",
        (),
        ("truth_poses", "truth_trajectory", "truth_ceiling"),
    ),
}
MEASUREMENT_KINDS = tuple(k for k in KINDS if k != "truth")

_FOREIGN_KEYS: tuple[_ForeignKey, ...] = (
    _ForeignKey("sightings", "pose_id", ("poses",), "pose_id"),
    _ForeignKey("sightings", "led_id", ("nominal_ceiling",), "led_id"),
    _ForeignKey("trajectory_sightings", "led_id", ("nominal_ceiling",), "led_id"),
    _ForeignKey(
        "dld_readings",
        "sighting_id",
        ("sightings", "trajectory_sightings", "goniometer"),
        "sighting_id",
    ),
)

_MANIFEST_FIELDS = (
    "format",
    "format_version",
    "kind",
    "dataset_id",
    "created_by",
    "units",
    "frames",
    "tables",
    "files",
    "metadata",
)


# --------------------------------------------------------------------------------------------
# Table text -> columns (the one parser, used by the loader, the writer and the ceiling reader)


def _split_lines(data: bytes, display: str) -> list[str]:
    """Decode a CSV file and split it into lines; rejects truncation and foreign syntax."""
    if not data:
        _fail(display, "empty file: no header line", line=1)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        _fail(display, f"not valid UTF-8 ({exc.reason})", line=data.count(b"\n", 0, exc.start) + 1)
    if not text.endswith("\n"):
        _fail(display, "last line has no newline: file truncated", line=text.count("\n") + 1)
    if text.startswith("\ufeff"):
        _fail(display, "UTF-8 byte-order mark is not allowed", line=1)
    cr = text.find("\r")
    if cr >= 0:
        _fail(
            display,
            "carriage return (CRLF line ends are not allowed)",
            line=text.count("\n", 0, cr) + 1,
        )
    lines = text[:-1].split("\n")
    if "\n\n" in text or "\n#" in text or text[0] in "\n#":
        for i, ln in enumerate(lines):
            if not ln:
                _fail(display, "empty line", line=i + 1)
            if ln[0] == "#":
                _fail(display, "comment lines are not allowed", line=i + 1)
    return lines


def _parse_header(schema: TableSchema, header: str, display: str) -> list[Column]:
    names = header.split(",")
    seen: set[str] = set()
    for n in names:
        if n not in schema.names:
            _fail(
                display,
                f"unknown column (table '{schema.name}' has: {','.join(schema.names)})",
                line=1,
                field=n,
            )
        if n in seen:
            _fail(display, "duplicate column", line=1, field=n)
        seen.add(n)
    for c in schema.columns:
        if not c.optional and c.name not in seen:
            _fail(
                display,
                f"missing column (table '{schema.name}' needs: {_required(schema)})",
                1,
                c.name,
            )
    expected = [n for n in schema.names if n in seen]
    for got, want in zip(names, expected):
        if got != want:
            _fail(
                display, f"column out of order: the header must read {','.join(expected)}", 1, got
            )
    for group in schema.optional_groups:
        present = [n in seen for n in group]
        if any(present) and not all(present):
            missing = group[present.index(False)]
            _fail(display, f"missing column (columns {', '.join(group)} go together)", 1, missing)
    return [schema.column(n) for n in names]


def _required(schema: TableSchema) -> str:
    return ",".join(c.name for c in schema.columns if not c.optional)


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def _parse_column(col: Column, texts: Sequence[str], display: str) -> np.ndarray:
    if col.dtype == "int":
        if not all(map(_INT_RE.fullmatch, texts)):
            i = next(i for i, s in enumerate(texts) if not _INT_RE.fullmatch(s))
            _fail(display, f"not an integer ({texts[i]!r})", line=i + 2, field=col.name)
        values = [int(s) for s in texts]
        try:
            arr = np.array(values, dtype=np.int64)
        except OverflowError:
            i = next(i for i, x in enumerate(values) if not _INT64_MIN <= x <= _INT64_MAX)
            _fail(display, f"integer out of the int64 range ({texts[i]!r})", i + 2, col.name)
    elif col.dtype == "float":
        if not all(map(_FLOAT_RE.fullmatch, texts)):
            i = next(i for i, s in enumerate(texts) if not _FLOAT_RE.fullmatch(s))
            s = texts[i]
            what = (
                "not a finite number" if s.lower().lstrip("+-") in _NON_FINITE else "not a number"
            )
            _fail(display, f"{what} ({s!r})", line=i + 2, field=col.name)
        arr = np.array([float(s) for s in texts], dtype=np.float64)
        if not np.isfinite(arr).all():
            i = _first(~np.isfinite(arr))
            _fail(display, f"not a finite number ({texts[i]!r})", line=i + 2, field=col.name)
    else:
        arr = np.array(texts, dtype=str) if texts else np.array([], dtype=str)
    _check_values(col, arr, display)
    return arr


def _check_values(col: Column, arr: np.ndarray, display: str) -> None:
    def bad(mask: np.ndarray, msg: Callable[[Any], str]) -> None:
        if mask.any():
            i = _first(mask)
            v = arr[i].item()
            _fail(display, msg(v), line=i + 2, field=col.name)

    if col.choices is not None:
        allowed = ", ".join(str(c) for c in col.choices)
        bad(~np.isin(arr, np.array(col.choices)), lambda v: f"{v!r} is not one of {allowed}")
    if col.min is not None and col.max is not None:
        rng = f"[{_num(col.min)}, {_num(col.max)}]"
        bad((arr < col.min) | (arr > col.max), lambda v: f"{_num(v)} is outside {rng}")
    elif col.min is not None:
        bad(arr < col.min, lambda v: f"{_num(v)} is below the minimum {_num(col.min)}")
    elif col.max is not None:
        bad(arr > col.max, lambda v: f"{_num(v)} is above the maximum {_num(col.max)}")
    if col.gt is not None:
        bad(arr <= col.gt, lambda v: f"{_num(v)} must be > {_num(col.gt)}")
    if col.abs_max is not None:
        bad(np.abs(arr) > col.abs_max, lambda v: f"|{_num(v)}| exceeds {_num(col.abs_max)}")
    if col.unique and arr.size > 1:
        order = np.argsort(arr, kind="stable")
        dup = arr[order][1:] == arr[order][:-1]
        if dup.any():
            i = int(order[1:][dup].min())
            j = _first(arr == arr[i])
            _fail(
                display,
                f"duplicate value {_num(arr[i].item())} (first on line {j + 2})",
                i + 2,
                col.name,
            )


def _check_table_rules(schema: TableSchema, cols: dict[str, np.ndarray], display: str) -> None:
    for key in schema.unique_keys:
        codes = np.stack([np.unique(cols[c], return_inverse=True)[1] for c in key])
        if codes.shape[1] < 2:
            continue
        order = np.lexsort(codes[::-1])  # stable: equal keys keep their row order
        s = codes[:, order]
        dup = (s[:, 1:] == s[:, :-1]).all(axis=0)
        if dup.any():
            i = int(order[1:][dup].min())
            j = _first((codes == codes[:, i : i + 1]).all(axis=0))
            k = ", ".join(f"{c}={cols[c][i].item()!r}" for c in key)
            _fail(
                display, f"duplicate ({k}) (first on line {j + 2})", line=i + 2, field=",".join(key)
            )
    for a, b in schema.ordered_pairs:
        mask = cols[a] >= cols[b]
        if mask.any():
            i = _first(mask)
            msg = f"{a} = {cols[a][i]} must be < {b} = {cols[b][i]}"
            _fail(display, msg, line=i + 2, field=a)
    for name, strict in schema.monotonic:
        t = cols[name]
        if t.size > 1:
            d = np.diff(t)
            mask = d <= 0 if strict else d < 0
            if mask.any():
                i = _first(mask) + 1
                rule = "strictly increasing" if strict else "non-decreasing"
                msg = f"{_num(t[i])} after {_num(t[i - 1])}: values must be {rule}"
                _fail(display, msg, line=i + 2, field=name)
    for q in schema.quaternions:
        norm = np.sqrt(sum(cols[c] ** 2 for c in q))
        mask = np.abs(norm - 1.0) > QUATERNION_NORM_TOL
        if mask.any():
            i = _first(mask)
            msg = f"quaternion norm {float(norm[i])!r} is not 1 (tolerance {QUATERNION_NORM_TOL:g})"
            _fail(display, msg, line=i + 2, field=",".join(q))
    for group in schema.unset_together:
        unset = np.stack([cols[c] == -1 for c in group])
        mask = unset.any(axis=0) & ~unset.all(axis=0)
        if mask.any():
            i = _first(mask)
            vals = ", ".join(f"{c}={cols[c][i]}" for c in group)
            offender = group[int(np.flatnonzero(unset[:, i] != unset[0, i])[0])]
            msg = f"{vals}: these are all -1 (not on the bar) or all set"
            _fail(display, msg, line=i + 2, field=offender)


def _parse_table(schema: TableSchema, lines: list[str], display: str) -> dict[str, np.ndarray]:
    """Columns (read-only numpy arrays) of a table whose lines passed ``_split_lines``."""
    columns = _parse_header(schema, lines[0], display)
    body = lines[1:]
    if len(body) < schema.min_rows:
        _fail(
            display,
            f"table '{schema.name}' has no data rows (at least {schema.min_rows} required)",
            2,
        )
    n = len(columns)
    if any('"' in ln for ln in body):  # quoted text values: the csv module splits them
        rows = []
        for i, ln in enumerate(body):
            try:
                rows.append(next(csv.reader([ln], strict=True)))
            except csv.Error as exc:
                _fail(display, f"bad CSV quoting ({exc})", line=i + 2)
            if len(rows[-1]) != n:
                _fail(display, f"{len(rows[-1])} fields, the header has {n}", line=i + 2)
        texts = list(zip(*rows)) if rows else [() for _ in columns]
    else:  # fast path: one split of the whole body, after checking the field count per line
        if not all(ln.count(",") == n - 1 for ln in body):
            i = next(i for i, ln in enumerate(body) if ln.count(",") != n - 1)
            _fail(display, f"{body[i].count(',') + 1} fields, the header has {n}", line=i + 2)
        fields = ",".join(body).split(",") if body else []
        texts = [fields[k::n] for k in range(n)]
    cols = {c.name: _parse_column(c, t, display) for c, t in zip(columns, texts)}
    _check_table_rules(schema, cols, display)
    for a in cols.values():
        a.setflags(write=False)
    return cols


# --------------------------------------------------------------------------------------------
# Columns -> table text (the writer's side)


def _quote(s: str) -> str:
    if s and ("," in s or '"' in s or s[0] == "#"):
        return '"' + s.replace('"', '""') + '"'
    return s


def _format_column(col: Column, values: Any, display: str) -> list[str]:
    arr = np.asarray(values)
    if arr.ndim != 1:
        _fail(display, f"expected a 1-D array, got shape {arr.shape}", field=col.name)
    if arr.size == 0:
        return []
    kind = arr.dtype.kind
    if col.dtype == "int":
        if kind not in "iu":
            _fail(display, f"expected integers, got a {arr.dtype} array", field=col.name)
        return [str(x) for x in arr.tolist()]
    if col.dtype == "float":
        if kind not in "iuf":
            _fail(display, f"expected real numbers, got a {arr.dtype} array", field=col.name)
        return [repr(x) for x in arr.astype(np.float64).tolist()]
    out = []
    for i, s in enumerate(arr.tolist()):
        if not isinstance(s, str):
            _fail(display, f"expected text, got {type(s).__name__}", line=i + 2, field=col.name)
        if "\n" in s or "\r" in s:
            _fail(display, "line breaks are not allowed in text values", line=i + 2, field=col.name)
        out.append(_quote(s))
    return out


def _format_table(
    schema: TableSchema, columns: Mapping[str, Any], display: str
) -> tuple[bytes, dict[str, np.ndarray]]:
    """CSV bytes of ``columns`` (any order) and the columns as the loader will read them."""
    if not isinstance(columns, Mapping):
        _fail(display, f"columns must be a mapping name -> array, got {type(columns).__name__}")
    for name in columns:
        if name not in schema.names:
            _fail(
                display,
                f"unknown column (table '{schema.name}' has: {','.join(schema.names)})",
                field=name,
            )
    present = [c for c in schema.columns if c.name in columns]
    for c in schema.columns:
        if not c.optional and c.name not in columns:
            _fail(
                display,
                f"missing column (table '{schema.name}' needs: {_required(schema)})",
                field=c.name,
            )
    texts = [_format_column(c, columns[c.name], display) for c in present]
    for c, t in zip(present, texts):
        if len(t) != len(texts[0]):
            msg = f"{len(t)} values, but '{present[0].name}' has {len(texts[0])}"
            _fail(display, msg, field=c.name)
    lines = [",".join(c.name for c in present), *(",".join(r) for r in zip(*texts))]
    data = ("\n".join(lines) + "\n").encode("utf-8")
    return data, _parse_table(schema, _split_lines(data, display), display)


# --------------------------------------------------------------------------------------------
# Manifest


def _json_line(text: str | None, keys: Sequence[str]) -> int | None:
    """Best-effort 1-based line of the (nested) key path in a JSON text."""
    if not text or not keys:
        return None
    pos, found = 0, None
    for k in keys:
        m = re.compile(re.escape(json.dumps(k, ensure_ascii=False)) + r"\s*:").search(text, pos)
        if m is None:
            break
        found, pos = m.start(), m.end()
    return None if found is None else text.count("\n", 0, found) + 1


def _load_json(text: str, display: str) -> Any:
    def no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in pairs:
            if k in out:
                _fail(display, "duplicate key in JSON object", _json_line(text, [k]), k)
            out[k] = v
        return out

    def no_constants(name: str) -> NoReturn:
        m = re.search(r"\b" + re.escape(name.lstrip("-")) + r"\b", text)
        line = text.count("\n", 0, m.start()) + 1 if m else None
        _fail(display, f"not a finite number ({name}): JSON has no NaN or Infinity", line)

    try:
        return json.loads(text, object_pairs_hook=no_duplicates, parse_constant=no_constants)
    except json.JSONDecodeError as exc:
        _fail(display, f"invalid JSON, column {exc.colno}: {exc.msg}", line=exc.lineno)


@dataclass(frozen=True)
class _Manifest:
    kind: str
    tables: dict[str, tuple[str, int, str]]  # name -> (file, rows, sha256)
    files: dict[str, tuple[str, str]]  # name -> (file, sha256)
    n_leds: int | None


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _check_manifest(m: Any, text: str | None, display: str, *, complete: bool = True) -> _Manifest:
    """Validate a parsed manifest; errors name the field (and its line in ``text``).

    ``complete=False`` skips the tables a kind requires (the writer's early check).
    """

    def fail(msg: str, *keys: str) -> NoReturn:
        _fail(display, msg, _json_line(text, keys), ".".join(keys) if keys else None)

    if not isinstance(m, dict):
        fail("the manifest must be a JSON object")
    if "format" not in m:
        fail("missing field: not a hiball dataset manifest", "format")
    if m["format"] != FORMAT_NAME:
        fail(f"{m['format']!r} is not {FORMAT_NAME!r}: not a hiball dataset", "format")
    version = m.get("format_version")
    if version is None:
        fail("missing field", "format_version")
    if not _is_int(version):
        fail(f"{version!r} is not an integer", "format_version")
    if version != FORMAT_VERSION:
        hint = " (written by a newer hiball_graph: upgrade it)" if version > FORMAT_VERSION else ""
        fail(
            f"format version {version} is not supported; this loader reads version "
            f"{FORMAT_VERSION} only{hint}",
            "format_version",
        )
    for k in m:
        if k not in _MANIFEST_FIELDS:
            fail(f"unknown field in a version-{FORMAT_VERSION} manifest", k)
    for k in _MANIFEST_FIELDS:
        if k not in m:
            fail("missing field", k)

    kind = m["kind"]
    if kind not in KINDS:
        fail(f"unknown kind {kind!r} (one of: {', '.join(KINDS)})", "kind")
    for k in ("dataset_id", "created_by"):
        if not isinstance(m[k], str) or not m[k].strip():
            fail("must be a non-empty string", k)
    if not _ID_RE.fullmatch(m["dataset_id"]):
        fail(f"{m['dataset_id']!r} is not a valid id (letters, digits, . _ : + -)", "dataset_id")

    for k in ("units", "frames", "tables", "files", "metadata"):
        if not isinstance(m[k], dict):
            fail(f"must be a JSON object, got {type(m[k]).__name__}", k)
    for section in ("units", "frames"):
        for k, v in m[section].items():
            if not isinstance(v, str):
                fail("must be a string", section, k)
    for k, v in CANONICAL_UNITS.items():
        if k not in m["units"]:
            fail(f"missing unit (format v{FORMAT_VERSION} stores it in {v!r})", "units", k)
        if m["units"][k] != v:
            fail(
                f"{m['units'][k]!r} is not supported: format v{FORMAT_VERSION} uses {v!r}",
                "units",
                k,
            )

    rule = KINDS[kind]
    filenames: dict[str, str] = {}

    def check_entry(section: str, name: str, entry: Any, keys: tuple[str, ...]) -> None:
        if not _NAME_RE.fullmatch(name):
            fail("not a valid name (lowercase letters, digits, _)", section, name)
        if not isinstance(entry, dict):
            fail("must be a JSON object", section, name)
        for k in entry:
            if k not in keys:
                fail("unknown field", section, name, k)
        for k in keys:
            if k not in entry:
                fail("missing field", section, name, k)
        fn = entry["file"]
        if not isinstance(fn, str) or not _FILENAME_RE.fullmatch(fn) or fn == MANIFEST_NAME:
            fail(f"{fn!r} is not a plain file name in the dataset directory", section, name, "file")
        if fn in filenames:
            fail(f"{fn!r} is also the file of {filenames[fn]}", section, name, "file")
        filenames[fn] = f"{section}.{name}"
        if not isinstance(entry["sha256"], str) or not _SHA_RE.fullmatch(entry["sha256"]):
            fail("not a lowercase hex SHA-256", section, name, "sha256")

    tables: dict[str, tuple[str, int, str]] = {}
    for name, entry in m["tables"].items():
        if name not in SCHEMAS or name == "ceiling_map":
            fail(
                f"unknown table (known: {', '.join(n for n in SCHEMAS if n != 'ceiling_map')})",
                "tables",
                name,
            )
        if name not in rule.allowed:
            extra = (
                "; ground truth goes in a separate dataset of kind 'truth'"
                if name.startswith("truth_")
                else ""
            )
            fail(
                f"table not allowed in a {kind!r} dataset (allowed: {', '.join(rule.allowed)}){extra}",
                "tables",
                name,
            )
        check_entry("tables", name, entry, ("file", "rows", "sha256"))
        if not entry["file"].endswith(".csv"):
            fail(f"{entry['file']!r}: a table file ends in .csv", "tables", name, "file")
        if not _is_int(entry["rows"]) or entry["rows"] < 0:
            fail(f"{entry['rows']!r} is not a row count", "tables", name, "rows")
        tables[name] = (entry["file"], entry["rows"], entry["sha256"])
    for name in rule.required:
        if complete and name not in tables:
            fail(f"a {kind!r} dataset requires table {name!r}", "tables")
    if complete and len(tables) < rule.min_tables:
        fail(f"a {kind!r} dataset needs at least one of: {', '.join(rule.allowed)}", "tables")

    files: dict[str, tuple[str, str]] = {}
    for name, entry in m["files"].items():
        check_entry("files", name, entry, ("file", "sha256"))
        if kind != "truth" and ("truth" in name or "truth" in entry["file"].lower()):
            fail(
                "a measurement dataset holds no ground truth (put it in the 'truth' dataset)",
                "files",
                name,
            )
        files[name] = (entry["file"], entry["sha256"])

    meta = m["metadata"]
    ref = meta.get("measurement_dataset_id")
    if kind == "truth":
        if ref is None:
            fail(
                "a truth dataset names its measurements' dataset_id",
                "metadata",
                "measurement_dataset_id",
            )
        if not isinstance(ref, str) or not _ID_RE.fullmatch(ref):
            fail(f"{ref!r} is not a valid dataset id", "metadata", "measurement_dataset_id")
        if ref == m["dataset_id"]:
            fail("a truth dataset cannot refer to itself", "metadata", "measurement_dataset_id")
    elif ref is not None:
        fail(
            "only a 'truth' dataset refers to a measurement dataset",
            "metadata",
            "measurement_dataset_id",
        )
    n_leds = meta.get("n_leds")
    if n_leds is not None and (not _is_int(n_leds) or n_leds < 1):
        fail(f"{n_leds!r} is not a positive integer", "metadata", "n_leds")
    layout = meta.get("layout")
    if isinstance(layout, dict) and all(
        _is_int(layout.get(k)) for k in ("n_rows", "strips_per_row", "leds_per_strip")
    ):
        from_layout = layout["n_rows"] * layout["strips_per_row"] * layout["leds_per_strip"]
        if n_leds is not None and n_leds != from_layout:
            fail(
                f"{n_leds} does not match metadata.layout ({from_layout} LEDs)",
                "metadata",
                "n_leds",
            )
        n_leds = from_layout
    return _Manifest(kind, tables, files, n_leds)


def _check_cross_tables(
    tables: Mapping[str, dict[str, np.ndarray]],
    n_leds: int | None,
    display: Callable[[str], str],
) -> None:
    """Rules between tables: foreign keys, LED count, bar presence, DLD completeness."""
    for fk in _FOREIGN_KEYS:
        ref = next((r for r in fk.ref_tables if r in tables), None)
        if fk.table not in tables or ref is None:
            continue
        vals = tables[fk.table][fk.column]
        mask = ~np.isin(vals, tables[ref][fk.ref_column])
        if mask.any():
            i = _first(mask)
            ref_file = Path(display(ref)).name
            _fail(
                display(fk.table),
                f"{vals[i]} is not a {fk.ref_column} of {ref_file}",
                i + 2,
                fk.column,
            )
    if n_leds is not None:
        for name, cols in tables.items():
            if "led_id" in cols and (cols["led_id"] >= n_leds).any():
                i = _first(cols["led_id"] >= n_leds)
                msg = f"{cols['led_id'][i]} ≥ metadata.n_leds = {n_leds} (ids are 0..{n_leds - 1})"
                _fail(display(name), msg, i + 2, "led_id")
    if "poses" in tables and "bar" not in tables:
        on_bar = tables["poses"]["bar_position"] >= 0
        if on_bar.any():
            i = _first(on_bar)
            msg = "this pose is on the bar but the dataset has no 'bar' table (station spacing)"
            _fail(display("poses"), msg, i + 2, "bar_position")
    if "dld_readings" in tables:
        dld = tables["dld_readings"]
        ref = next(r for r in ("sightings", "trajectory_sightings", "goniometer") if r in tables)
        ids = tables[ref]["sighting_id"]
        order = np.argsort(ids)
        idx = order[np.searchsorted(ids, dld["sighting_id"], sorter=order)]
        n_readings = tables[ref]["n_readings"][idx] if "n_readings" in tables[ref] else 1
        mask = dld["reading"] >= n_readings
        if mask.any():
            i = _first(mask)
            n = int(np.broadcast_to(n_readings, mask.shape)[i])
            _fail(
                display("dld_readings"),
                f"reading {dld['reading'][i]} but the sighting has {n} reading(s)",
                i + 2,
                "reading",
            )
        keys = dld["sighting_id"] * (int(dld["reading"].max()) + 1) + dld["reading"]
        _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
        mask = counts[inverse] != 3
        if mask.any():
            i = _first(mask)
            msg = "a DLD reading has exactly three rows (phases dark1, light, dark2)"
            _fail(display("dld_readings"), msg, i + 2, "phase")


# --------------------------------------------------------------------------------------------
# Loading


@dataclass(frozen=True, eq=False)
class Dataset:
    """A loaded, validated dataset. Columns are read-only numpy arrays (int64, float64, str)."""

    path: Path
    manifest: dict[str, Any] = field(repr=False)
    tables: dict[str, dict[str, np.ndarray]] = field(repr=False)

    @property
    def kind(self) -> str:
        return self.manifest["kind"]

    @property
    def dataset_id(self) -> str:
        return self.manifest["dataset_id"]

    @property
    def created_by(self) -> str:
        return self.manifest["created_by"]

    @property
    def metadata(self) -> dict[str, Any]:
        return self.manifest["metadata"]

    @property
    def measurement_dataset_id(self) -> str | None:
        """For a truth dataset: the ``dataset_id`` of the measurements it belongs to."""
        return self.metadata.get("measurement_dataset_id")

    def has_table(self, name: str) -> bool:
        return name in self.tables

    def table(self, name: str) -> dict[str, np.ndarray]:
        """Columns of table ``name``; KeyError naming the tables present if absent."""
        try:
            return self.tables[name]
        except KeyError:
            have = ", ".join(self.tables) or "none"
            raise KeyError(f"{self.path}: no table {name!r} (tables: {have})") from None

    def n_rows(self, name: str) -> int:
        return len(next(iter(self.table(name).values())))

    def has_file(self, name: str) -> bool:
        return name in self.manifest["files"]

    def file_path(self, name: str) -> Path:
        """Path of attachment ``name`` (e.g. ``head``)."""
        try:
            return self.path / self.manifest["files"][name]["file"]
        except KeyError:
            raise KeyError(f"{self.path}: no attachment {name!r}") from None

    def read_file(self, name: str) -> bytes:
        """Bytes of attachment ``name``, checked again against the manifest's SHA-256."""
        p = self.file_path(name)
        data = p.read_bytes()
        if hashlib.sha256(data).hexdigest() != self.manifest["files"][name]["sha256"]:
            _fail(p, f"SHA-256 does not match manifest field 'files.{name}.sha256' (file modified)")
        return data

    def summary(self) -> str:
        """A few lines for humans: kind, id, tables and row counts, attachments."""
        lines = [
            f"{self.path}: OK, {FORMAT_NAME} v{self.manifest['format_version']}, kind "
            f"{self.kind!r}, id {self.dataset_id!r}, created by {self.created_by!r}"
        ]
        if self.measurement_dataset_id:
            lines.append(f"  truth of dataset {self.measurement_dataset_id!r}")
        for name in self.tables:
            lines.append(
                f"  table {name} ({self.manifest['tables'][name]['file']}): {self.n_rows(name)} rows"
            )
        for name, e in self.manifest["files"].items():
            lines.append(
                f"  file {name} ({e['file']}): {(self.path / e['file']).stat().st_size} bytes"
            )
        return "\n".join(lines)


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        _fail(path, f"missing ({what})")
    except IsADirectoryError:
        _fail(path, f"is a directory, not a file ({what})")


def load_dataset(
    path: str | os.PathLike[str], expected_kind: str | Iterable[str] | None = None
) -> Dataset:
    """Load and fully validate the dataset directory ``path``.

    Checks the manifest, that the directory holds only the files it lists, every table's row
    count, SHA-256, header and values, and the rules between tables. ``expected_kind`` (a kind
    or several) rejects datasets of another kind. Raises ``DatasetError``.
    """
    root = Path(path)
    mpath = root / MANIFEST_NAME
    if not root.is_dir():
        _fail(root, "no such dataset directory" if not root.exists() else "not a directory")
    raw = _read(mpath, "not a hiball dataset directory")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        _fail(mpath, f"not valid UTF-8 ({exc.reason})", raw.count(b"\n", 0, exc.start) + 1)
    manifest = _load_json(text, str(mpath))
    info = _check_manifest(manifest, text, str(mpath))
    if expected_kind is not None:
        wanted = (expected_kind,) if isinstance(expected_kind, str) else tuple(expected_kind)
        for k in wanted:
            if k not in KINDS:
                raise ValueError(f"expected_kind: unknown kind {k!r}")
        if info.kind not in wanted:
            _fail(
                mpath,
                f"kind {info.kind!r}, expected {' or '.join(map(repr, wanted))}",
                _json_line(text, ["kind"]),
                "kind",
            )

    listed = (
        {MANIFEST_NAME} | {e[0] for e in info.tables.values()} | {e[0] for e in info.files.values()}
    )
    for entry in sorted(os.listdir(root)):
        if entry not in listed and not entry.startswith("."):
            _fail(
                root / entry,
                f"not listed in {MANIFEST_NAME}: a dataset directory holds only its manifest and "
                "the files it lists (ground truth goes in a separate 'truth' dataset)",
            )

    tables: dict[str, dict[str, np.ndarray]] = {}
    for name, (fn, rows, sha) in info.tables.items():
        display = str(root / fn)
        data = _read(root / fn, f"listed in {MANIFEST_NAME} field 'tables.{name}.file'")
        lines = _split_lines(data, display)
        if len(lines) - 1 != rows:
            _fail(
                display,
                f"{len(lines) - 1} data rows, but {MANIFEST_NAME} field 'tables.{name}.rows' "
                f"declares {rows} (file truncated or modified)",
                line=len(lines),
            )
        digest = hashlib.sha256(data).hexdigest()
        if digest != sha:
            _fail(
                display,
                f"SHA-256 {digest} does not match {MANIFEST_NAME} field 'tables.{name}.sha256' "
                f"({sha}): file modified",
            )
        tables[name] = _parse_table(SCHEMAS[name], lines, display)
    for name, (fn, sha) in info.files.items():
        data = _read(root / fn, f"listed in {MANIFEST_NAME} field 'files.{name}.file'")
        digest = hashlib.sha256(data).hexdigest()
        if digest != sha:
            _fail(
                root / fn,
                f"SHA-256 {digest} does not match {MANIFEST_NAME} field 'files.{name}.sha256' "
                f"({sha}): file modified",
            )
    _check_cross_tables(tables, info.n_leds, lambda n: str(root / info.tables[n][0]))
    return Dataset(root, manifest, tables)


def validate_dataset(path: str | os.PathLike[str]) -> Dataset:
    """Validate the dataset at ``path`` (all checks of ``load_dataset``); returns it."""
    return load_dataset(path)


def check_truth(truth: Dataset, measurement: Dataset) -> None:
    """Check that ``truth`` is the ground truth of ``measurement``; raises ``DatasetError``.

    The ids must match, truth_poses must cover exactly the measurement's poses, truth_ceiling
    every LED it sighted, and truth_trajectory the time span of its sightings.
    """
    tm = truth.path / MANIFEST_NAME
    if truth.kind != "truth":
        _fail(tm, f"kind {truth.kind!r}, expected 'truth'", field="kind")
    if measurement.kind == "truth":
        _fail(
            measurement.path / MANIFEST_NAME,
            "expected a measurement dataset, got 'truth'",
            field="kind",
        )
    if truth.measurement_dataset_id != measurement.dataset_id:
        _fail(
            tm,
            f"{truth.measurement_dataset_id!r} is not the dataset_id of {measurement.path} "
            f"({measurement.dataset_id!r})",
            field="metadata.measurement_dataset_id",
        )

    def tpath(name: str) -> Path:
        return truth.path / truth.manifest["tables"][name]["file"]

    def mpath(name: str) -> Path:
        return measurement.path / measurement.manifest["tables"][name]["file"]

    if truth.has_table("truth_poses") and measurement.has_table("poses"):
        have = truth.table("truth_poses")["pose_id"]
        want = measurement.table("poses")["pose_id"]
        missing = ~np.isin(want, have)
        if missing.any():
            i = _first(missing)
            _fail(
                mpath("poses"),
                f"pose {want[i]} has no row in {tpath('truth_poses')}",
                i + 2,
                "pose_id",
            )
        extra = ~np.isin(have, want)
        if extra.any():
            i = _first(extra)
            _fail(
                tpath("truth_poses"), f"pose {have[i]} is not in {mpath('poses')}", i + 2, "pose_id"
            )
    if truth.has_table("truth_ceiling"):
        have = truth.table("truth_ceiling")["led_id"]
        for name in ("sightings", "trajectory_sightings", "nominal_ceiling"):
            if measurement.has_table(name):
                ids = measurement.table(name)["led_id"]
                missing = ~np.isin(ids, have)
                if missing.any():
                    i = _first(missing)
                    _fail(
                        mpath(name),
                        f"LED {ids[i]} has no row in {tpath('truth_ceiling')}",
                        i + 2,
                        "led_id",
                    )
    if truth.has_table("truth_trajectory") and measurement.has_table("trajectory_sightings"):
        tt = truth.table("truth_trajectory")["t"]
        ts = measurement.table("trajectory_sightings")["t"]
        outside = (ts < tt[0]) | (ts > tt[-1])
        if outside.any():
            i = _first(outside)
            msg = f"time {_num(ts[i])} is outside the truth trajectory [{_num(tt[0])}, {_num(tt[-1])}]"
            _fail(mpath("trajectory_sightings"), msg, i + 2, "t")


# --------------------------------------------------------------------------------------------
# Writing


def _json_value(x: Any, where: str) -> Any:
    """Plain JSON value of metadata (numpy scalars and arrays converted; NaN rejected)."""
    if isinstance(x, np.ndarray):
        x = x.tolist()
    elif isinstance(x, np.generic):
        x = x.item()
    if x is None or isinstance(x, bool | str):
        return x
    if isinstance(x, int):
        return int(x)
    if isinstance(x, float):
        if not math.isfinite(x):
            raise DatasetError(f"metadata field '{where}': not a finite number ({x!r})")
        return float(x)
    if isinstance(x, Mapping):
        out = {}
        for k, v in x.items():
            if not isinstance(k, str):
                raise DatasetError(f"metadata field '{where}': keys must be strings, got {k!r}")
            out[k] = _json_value(v, f"{where}.{k}")
        return out
    if isinstance(x, list | tuple):
        return [_json_value(v, f"{where}[{i}]") for i, v in enumerate(x)]
    raise DatasetError(f"metadata field '{where}': {type(x).__name__} is not JSON data")


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError:  # some file systems cannot fsync a directory
        pass
    finally:
        os.close(fd)


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "xb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _check_replaceable(target: Path) -> None:
    """Overwriting is allowed only for an empty directory or a hiball dataset."""
    if target.is_symlink() or not target.is_dir():
        raise FileExistsError(f"refusing to overwrite {target}: not a dataset directory")
    entries = os.listdir(target)
    if not entries:
        return
    try:
        m = json.loads((target / MANIFEST_NAME).read_text(encoding="utf-8"))
        ok = isinstance(m, dict) and m.get("format") == FORMAT_NAME
    except (OSError, ValueError):
        ok = False
    if not ok:
        raise FileExistsError(
            f"refusing to overwrite {target}: not a hiball dataset (no valid {MANIFEST_NAME})"
        )


def _install(tmp: Path, target: Path, overwrite: bool) -> None:
    """Rename the finished ``tmp`` directory to ``target`` (replacing it if ``overwrite``)."""
    if not (target.exists() or target.is_symlink()):
        os.rename(tmp, target)  # an existing non-empty target makes this fail: never merged
        _fsync_dir(target.parent)
        return
    if not overwrite:
        raise FileExistsError(f"{target} exists (pass overwrite=True to replace it)")
    _check_replaceable(target)
    old = target.parent / f".{target.name}.old-{secrets.token_hex(4)}"
    os.rename(target, old)
    try:
        os.rename(tmp, target)
    except BaseException:
        os.rename(old, target)
        raise
    _fsync_dir(target.parent)
    shutil.rmtree(old)


class DatasetWriter:
    """Write one dataset atomically; use as a context manager.

    ::

        with DatasetWriter(out, "campaign", "sim-42", "hiball simulate 0.1") as w:
            w.add_table("sightings", {"sighting_id": ..., ...})
            w.add_file("head", head_json_bytes, "head.json")
            w.set_metadata(seeds={"noise": 42}, n_leds=2800)

    Each ``add_table`` validates its table at once (same checks as the loader); on a clean exit
    the manifest and the rules between tables are checked, then everything is written to
    ``.{name}.tmp-XXXX`` beside the target, fsynced and renamed into place. If the target exists
    it is refused unless ``overwrite=True``: then the old dataset is renamed aside, the new one
    renamed in and the old one deleted (only an empty directory or a hiball dataset is ever
    replaced). On an exception (KeyboardInterrupt included) nothing is left behind and the target
    is untouched. A truth dataset needs ``measurement_dataset_id``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        kind: str,
        dataset_id: str,
        created_by: str,
        *,
        measurement_dataset_id: str | None = None,
        units: Mapping[str, str] | None = None,
        frames: Mapping[str, str] | None = None,
        metadata: Mapping[str, Any] | None = None,
        overwrite: bool = False,
    ) -> None:
        self.path = Path(path)
        self.kind = kind
        self.overwrite = overwrite
        self._display = self.path / MANIFEST_NAME
        if kind not in KINDS:
            _fail(
                self._display, f"unknown kind {kind!r} (one of: {', '.join(KINDS)})", field="kind"
            )
        self._manifest: dict[str, Any] = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "kind": kind,
            "dataset_id": dataset_id,
            "created_by": created_by,
            "units": {**DEFAULT_UNITS, **(units or {})},
            "frames": {
                **DEFAULT_FRAMES,
                **({"goniometer": _GONIOMETER_FRAME} if kind == "goniometer" else {}),
                **(frames or {}),
            },
        }
        self._metadata: dict[str, Any] = {}
        self._tables: dict[str, tuple[bytes, dict[str, np.ndarray]]] = {}
        self._files: dict[str, tuple[str, bytes]] = {}
        self._state = "open"
        if measurement_dataset_id is not None:
            self.set_metadata(measurement_dataset_id=measurement_dataset_id)
        if metadata:
            self.set_metadata(metadata)
        # Catch id, unit and truth-link errors now rather than at the end of a long run.
        probe = {**self._manifest, "tables": {}, "files": {}, "metadata": self._metadata}
        _check_manifest(probe, None, str(self._display), complete=False)
        if (self.path.exists() or self.path.is_symlink()) and not overwrite:
            raise FileExistsError(f"{self.path} exists (pass overwrite=True to replace it)")

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: Any
    ) -> bool:
        if exc_type is None:
            self.commit()
        else:
            self._state = "aborted"
            self._tables.clear()
            self._files.clear()
        return False

    def _check_open(self) -> None:
        if self._state != "open":
            raise RuntimeError(f"DatasetWriter for {self.path} is {self._state}")

    def add_table(self, name: str, columns: Mapping[str, Any]) -> None:
        """Add table ``name`` from ``{column: 1-D array}`` (every schema column, any order)."""
        self._check_open()
        display = str(self.path / f"{name}.csv")
        if name not in SCHEMAS or name == "ceiling_map":
            _fail(display, f"unknown table {name!r}")
        allowed = KINDS[self.kind].allowed
        if name not in allowed:
            extra = (
                "; ground truth goes in a separate 'truth' dataset"
                if name.startswith("truth_")
                else ""
            )
            _fail(
                display,
                f"table not allowed in a {self.kind!r} dataset (allowed: {', '.join(allowed)}){extra}",
            )
        if name in self._tables:
            _fail(display, "table added twice")
        self._tables[name] = _format_table(SCHEMAS[name], columns, display)

    def add_file(
        self, name: str, src: bytes | str | os.PathLike[str], filename: str | None = None
    ) -> None:
        """Attach a non-table file: ``src`` is its content (bytes) or a path to copy.

        ``filename`` (default: the source's name) is its name in the dataset directory.
        """
        self._check_open()
        if isinstance(src, bytes | bytearray | memoryview):
            data = bytes(src)
            if filename is None:
                raise ValueError(f"add_file({name!r}): a filename is required for bytes content")
        else:
            data = Path(src).read_bytes()
            filename = filename or Path(src).name
        if not _FILENAME_RE.fullmatch(filename) or filename == MANIFEST_NAME:
            _fail(
                self._display, f"{filename!r} is not a plain file name", field=f"files.{name}.file"
            )
        if name in self._files:
            _fail(self.path / filename, f"attachment {name!r} added twice")
        self._files[name] = (filename, data)

    def set_metadata(self, mapping: Mapping[str, Any] | None = None, /, **items: Any) -> None:
        """Merge JSON-able entries (seeds, options, ``n_leds``, ``layout``...) into metadata."""
        self._check_open()
        for k, v in {**(mapping or {}), **items}.items():
            self._metadata[k] = _json_value(v, k)

    @property
    def table_names(self) -> tuple[str, ...]:
        return tuple(self._tables)

    def _build_manifest(self) -> dict[str, Any]:
        return {
            **self._manifest,
            "tables": {
                name: {
                    "file": f"{name}.csv",
                    "rows": len(next(iter(cols.values()))),
                    "sha256": hashlib.sha256(data).hexdigest(),
                }
                for name, (data, cols) in self._tables.items()
            },
            "files": {
                name: {"file": fn, "sha256": hashlib.sha256(data).hexdigest()}
                for name, (fn, data) in self._files.items()
            },
            "metadata": self._metadata,
        }

    def commit(self) -> Path:
        """Validate the whole dataset, write it and rename it into place; returns its path."""
        self._check_open()
        self._state = "failed"
        manifest = self._build_manifest()
        text = json.dumps(manifest, indent=2, ensure_ascii=False, allow_nan=False) + "\n"
        info = _check_manifest(manifest, text, str(self._display))
        parsed = {n: cols for n, (_, cols) in self._tables.items()}
        _check_cross_tables(parsed, info.n_leds, lambda n: str(self.path / f"{n}.csv"))
        if (self.path.exists() or self.path.is_symlink()) and not self.overwrite:
            raise FileExistsError(f"{self.path} exists (pass overwrite=True to replace it)")

        parent = self.path.parent
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.tmp-", dir=parent))
        try:
            os.chmod(tmp, 0o755)
            for name, (data, _) in self._tables.items():
                _write_synced(tmp / f"{name}.csv", data)
            for fn, data in self._files.values():
                _write_synced(tmp / fn, data)
            _write_synced(tmp / MANIFEST_NAME, text.encode("utf-8"))
            _fsync_dir(tmp)
            _install(tmp, self.path, self.overwrite)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self._state = "committed"
        return self.path


# --------------------------------------------------------------------------------------------
# Ceiling map files (SPEC §4)


def read_ceiling_csv(
    path: str | os.PathLike[str], *, require_contiguous: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read a ceiling map: header ``led_id,x,y,z`` (m), calibrated maps add ``sx,sy,sz`` (1-σ, m).

    Returns (ids (N,) int64, xyz (N, 3) float64, sigma (N, 3) float64 or None), in file order.
    Ids must be unique and non-negative (``require_contiguous``: exactly 0..N-1 in any order).
    """
    p = Path(path)
    display = str(p)
    cols = _parse_table(
        SCHEMAS["ceiling_map"], _split_lines(_read(p, "ceiling map"), display), display
    )
    ids = cols["led_id"].copy()
    if require_contiguous:
        missing = np.setdiff1d(np.arange(len(ids)), ids)
        if missing.size:
            i = _first(ids >= len(ids))
            msg = f"ids must be 0..{len(ids) - 1}: {ids[i]} present, {missing[0]} missing"
            _fail(display, msg, i + 2, "led_id")
    xyz = np.column_stack([cols["x"], cols["y"], cols["z"]])
    sigma = np.column_stack([cols["sx"], cols["sy"], cols["sz"]]) if "sx" in cols else None
    return ids, xyz, sigma


def write_ceiling_csv(
    path: str | os.PathLike[str], ids: Any, xyz: Any, sigma: Any | None = None
) -> None:
    """Write a ceiling map atomically (format of ``read_ceiling_csv``; floats repr-exact)."""
    display = str(path)
    ids = np.asarray(ids)
    xyz = np.asarray(xyz)
    if ids.ndim != 1 or xyz.shape != (len(ids), 3):
        _fail(display, f"ids {ids.shape} and xyz {xyz.shape}: expected (N,) and (N, 3)")
    columns: dict[str, Any] = {"led_id": ids, "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
    if sigma is not None:
        sigma = np.asarray(sigma)
        if sigma.shape != xyz.shape:
            _fail(display, f"sigma {sigma.shape}: expected {xyz.shape} like xyz")
        columns.update(sx=sigma[:, 0], sy=sigma[:, 1], sz=sigma[:, 2])
    data, _ = _format_table(SCHEMAS["ceiling_map"], columns, display)
    atomic_write_bytes(path, data)


# --------------------------------------------------------------------------------------------
# Documentation and command line


def schema_markdown() -> str:
    """Markdown tables of every kind and schema (the generated part of datasets/README.md)."""
    out = ["| kind | required tables | optional tables | content |", "|---|---|---|---|"]
    for kind, rule in KINDS.items():
        req = ", ".join(f"`{t}`" for t in rule.required) or "(at least one optional)"
        opt = ", ".join(f"`{t}`" for t in rule.optional)
        out.append(f"| `{kind}` | {req} | {opt} | {rule.doc} |")
    for s in SCHEMAS.values():
        out += ["", f"### `{s.name}`", "", s.doc, ""]
        rules = []
        if s.min_rows:
            rules.append(f"at least {s.min_rows} row")
        rules += [f"({', '.join(k)}) unique" for k in s.unique_keys]
        rules += [f"{a} < {b}" for a, b in s.ordered_pairs]
        rules += [
            f"{c} {'strictly increasing' if st else 'non-decreasing'}" for c, st in s.monotonic
        ]
        rules += [f"({', '.join(q)}) has norm 1 ± {QUATERNION_NORM_TOL:g}" for q in s.quaternions]
        rules += [f"{', '.join(g)} all -1 or all set" for g in s.unset_together]
        rules += [f"{', '.join(g)} present together or not at all" for g in s.optional_groups]
        out += [f"Table rules: {'; '.join(rules)}.", ""]
        out += ["| column | type | unit | meaning | rule |", "|---|---|---|---|---|"]
        for c in s.columns:
            out.append(f"| `{c.name}` | {c.dtype} | {c.unit} | {c.doc} | {c.rule()} |")
    return "\n".join(out) + "\n"


def resolve_dataset(
    path: str | os.PathLike[str], truth: str | os.PathLike[str] | None = None
) -> tuple[Path, Path | None]:
    """(measurement dataset directory, truth directory or None) for a user's DATASET argument.

    DATASET may be a dataset directory or the OUT of ``hiball simulate`` (holding measurements/
    and truth/). The truth is ``truth`` when given, else OUT/truth beside OUT/measurements when
    it exists; reports compare with it, estimators never read it.
    """
    p = Path(path)
    if not (p / MANIFEST_NAME).exists():
        if (p / "measurements" / MANIFEST_NAME).exists():
            p = p / "measurements"
        else:
            raise FileNotFoundError(
                f"{p}: not a dataset directory (no {MANIFEST_NAME}, no measurements/)"
            )
    if truth is not None:
        return p, Path(truth)
    beside = p.resolve().parent / "truth"
    found = (beside / MANIFEST_NAME).exists() and beside != p.resolve()
    return p, beside if found else None


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hiball_graph.dataset DIR [DIR...]``: validate, print a summary; exit 0 or 2.

    A truth dataset given together with its measurement dataset is also checked against it.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    if args in (["-h"], ["--help"]) or not args:
        print("usage: python -m hiball_graph.dataset DIR [DIR...] | --schema-markdown")
        return 0 if args else 2
    if args == ["--schema-markdown"]:
        sys.stdout.write(schema_markdown())
        return 0
    try:
        loaded = [validate_dataset(a) for a in args]
        by_id = {d.dataset_id: d for d in loaded if d.kind != "truth"}
        for d in loaded:
            print(d.summary())
        for d in loaded:
            if d.kind == "truth" and d.measurement_dataset_id in by_id:
                check_truth(d, by_id[d.measurement_dataset_id])
                print(f"{d.path}: consistent with {by_id[d.measurement_dataset_id].path}")
    except (DatasetError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

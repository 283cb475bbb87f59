"""Dataset format v1: units, frames, the table schemas and kind rules (data), and the error type.

Part of the dataset format v1 (see ``hiball_graph.dataset`` and datasets/README.md).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, NoReturn

import numpy as np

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
        "W, the ceiling's world frame (docs/system.md: frames): the rigid motion that best fits the "
        "installed LEDs onto the nominal map, every LED alike; z up by default"
    ),
    "head": (
        "H (docs/system.md: frames): origin at the centre of the dodecahedron, z along lens 0's axis, "
        "x toward lens 1's azimuth"
    ),
    "pose": (
        "world_from_head: p_W = R p_H + t; t = (x, y, z) in m, R as the unit quaternion "
        "(qw, qx, qy, qz)"
    ),
    "sensor": "(u, v): normalized LEPD centroid of the view's sensor, [-1, 1] per axis",
}
_GONIOMETER_FRAME = (
    "azimuth_rad, elevation_rad: goniometer motor angles as read (docs/system.md: intrinsics); the axes are meant "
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


def _led_id(
    doc: str = "LED address: its 0-based position in the chain (docs/system.md: ceiling)",
) -> Column:
    return _c("led_id", "int", "-", doc, min=0)


def _view() -> Column:
    return _c(
        "view",
        "int",
        "-",
        "view index (lens, sensor) of `head.VIEWS` (docs/system.md: head)",
        min=0,
        max=25,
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
            "One averaged sighting (one LED on one view from one static pose), docs/system.md: calibration.",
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
            "Static HiBall poses of a campaign: the initial guess world_from_head (docs/system.md: defaults: the "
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
            "Known spacing of the calibration bar's stations (docs/system.md: calibration): one row per station pair.",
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
            "The map the measurements come with: the nominal layout (vendor's map, docs/system.md: defaults), "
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
            "Tracking stream (docs/system.md: tracking, defaults): one DLD reading of one LED on one view per row, in "
            "time order.",
            (
                _sighting_id(),
                _c("t", "float", "s", "sighting time (any origin, shared with the truth)"),
                _led_id(),
                _view(),
                *_uv(averaged=False),
                _c(
                    "sigma",
                    "float",
                    "normalized",
                    "σ of one reading, per axis (docs/system.md: LEPD)",
                    gt=0.0,
                ),
            ),
            monotonic=(("t", False),),
        ),
        TableSchema(
            "dld_readings",
            "Raw Dark-Light-Dark readings behind sightings (docs/system.md: LEPD): three rows (phases) per "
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
            "Intrinsic calibration readings (docs/system.md: intrinsics): the fixed LED seen at one pair of motor "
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
            "Standalone ceiling map file (docs/system.md: ceiling), read by `read_ceiling_csv`; not a dataset "
            "table. Calibrated maps add the 1-σ columns; maps of non-point LEDs add `k`, `sk`.",
            (
                _c(
                    "led_id", "int", "-", "LED address (chain position), unique", min=0, unique=True
                ),
                *_xyz("LED position"),
                *(
                    _c(f"s{a}", "float", "m", f"1-σ uncertainty of {a}", gt=0.0, optional=True)
                    for a in "xyz"
                ),
                _c(
                    "k",
                    "float",
                    "m",
                    "non-point LED coefficient: the LED is seen at p + k·(in-plane part of the "
                    "unit direction toward the lens) (docs/led_model.md); 0 for a point LED",
                    optional=True,
                ),
                _c("sk", "float", "m", "1-σ uncertainty of k", gt=0.0, optional=True),
            ),
            optional_groups=(("sx", "sy", "sz"), ("k", "sk")),
        ),
        TableSchema(
            "ceiling_covariance",
            "Standalone sidecar of a calibrated map (`ceiling_covariance.csv`, written by "
            "`hiball calibrate` beside `ceiling.csv`), read by `read_ceiling_covariance_csv`; not "
            "a dataset table. Per LED: how many campaign poses saw it and its full 3 x 3 "
            "covariance, of the map's shape (after the best rigid fit: what `hiball validate` "
            "weights sightings by) and in the world frame (what `ceiling.csv`'s sigmas come "
            "from). Each matrix must be positive definite.",
            (
                _c(
                    "led_id", "int", "-", "LED address (chain position), unique", min=0, unique=True
                ),
                _c("n_poses", "int", "-", "distinct campaign poses with a used sighting", min=0),
                *(
                    _c(f"shape_{ab}", "float", "m²", f"shape covariance, {ab}")
                    for ab in ("xx", "xy", "xz", "yy", "yz", "zz")
                ),
                *(
                    _c(f"world_{ab}", "float", "m²", f"world-frame covariance, {ab}")
                    for ab in ("xx", "xy", "xz", "yy", "yz", "zz")
                ),
            ),
        ),
    )
}

STANDALONE_TABLES = ("ceiling_map", "ceiling_covariance")
"""Schemas of files that are not dataset tables."""

KINDS: dict[str, KindRule] = {
    "campaign": KindRule(
        "static calibration campaign (docs/system.md: calibration): averaged sightings from bar poses",
        ("sightings", "poses"),
        ("bar", "nominal_ceiling", "dld_readings"),
    ),
    "validation": KindRule(
        "validation set (docs/system.md: validation): static poses, compared with the bar or with truth",
        ("sightings", "poses"),
        ("bar", "nominal_ceiling", "dld_readings"),
    ),
    "trajectory": KindRule(
        "tracking stream (docs/system.md: tracking): single-reading sightings in time order",
        ("trajectory_sightings",),
        ("nominal_ceiling", "dld_readings"),
    ),
    "goniometer": KindRule(
        "intrinsic calibration readings on the goniometer (docs/system.md: intrinsics)",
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

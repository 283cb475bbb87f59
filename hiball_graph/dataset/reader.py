"""Loading and validating a dataset directory; truth-to-measurement check.

Part of the dataset format v1 (see ``hiball_graph.dataset`` and datasets/README.md).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hiball_graph.dataset.manifest import (
    _check_cross_tables,
    _check_manifest,
    _json_line,
    _load_json,
)
from hiball_graph.dataset.schemas import (
    FORMAT_NAME,
    KINDS,
    MANIFEST_NAME,
    SCHEMAS,
    DatasetError,
    _fail,
    _num,
)
from hiball_graph.dataset.tables import (
    _first,
    _parse_table,
    _split_lines,
)
from hiball_graph.fileio import InputFileError, read_regular_file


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
        data = _read(p, f"attachment {name!r}", within=self.path)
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


def _read(path: Path, what: str, within: Path | None = None) -> bytes:
    """Bytes of a regular file (no FIFO, device or directory; size-capped); with ``within``,
    only a file whose real path lies inside that directory. Raises ``DatasetError``."""
    try:
        return read_regular_file(path, what, within=within)
    except InputFileError as exc:
        raise DatasetError(str(exc)) from None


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
    raw = _read(mpath, "not a hiball dataset directory", within=root)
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
        data = _read(root / fn, f"listed in {MANIFEST_NAME} field 'tables.{name}.file'", root)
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
        data = _read(root / fn, f"listed in {MANIFEST_NAME} field 'files.{name}.file'", root)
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

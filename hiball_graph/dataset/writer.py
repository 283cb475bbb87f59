"""Atomic writing of a dataset directory (``DatasetWriter``).

Part of the dataset format v1 (see ``hiball_graph.dataset`` and datasets/README.md).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import secrets
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hiball_graph.dataset.manifest import (
    _check_cross_tables,
    _check_manifest,
)
from hiball_graph.dataset.schemas import (
    _FILENAME_RE,
    _GONIOMETER_FRAME,
    DEFAULT_FRAMES,
    DEFAULT_UNITS,
    FORMAT_NAME,
    FORMAT_VERSION,
    KINDS,
    MANIFEST_NAME,
    SCHEMAS,
    STANDALONE_TABLES,
    DatasetError,
    _fail,
)
from hiball_graph.dataset.tables import (
    _format_table,
)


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
        if name not in SCHEMAS or name in STANDALONE_TABLES:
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
# Ceiling map files (docs/system.md: ceiling)

"""The manifest of a dataset: JSON parsing, field checks, rules between tables.

Part of the dataset format v1 (see ``hiball_graph.dataset`` and datasets/README.md).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from hiball_graph.dataset.schemas import (
    _FILENAME_RE,
    _FOREIGN_KEYS,
    _ID_RE,
    _MANIFEST_FIELDS,
    _NAME_RE,
    _SHA_RE,
    CANONICAL_UNITS,
    FORMAT_NAME,
    FORMAT_VERSION,
    KINDS,
    MANIFEST_NAME,
    SCHEMAS,
    STANDALONE_TABLES,
    _fail,
)
from hiball_graph.dataset.tables import (
    _first,
)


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
        if name not in SCHEMAS or name in STANDALONE_TABLES:
            fail(
                f"unknown table (known: {', '.join(n for n in SCHEMAS if n not in STANDALONE_TABLES)})",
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

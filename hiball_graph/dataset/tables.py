"""CSV tables of the dataset format: split, parse and check values, format exactly.

Part of the dataset format v1 (see ``hiball_graph.dataset`` and datasets/README.md).
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from hiball_graph.dataset.schemas import (
    _FLOAT_RE,
    _INT64_MAX,
    _INT64_MIN,
    _INT_RE,
    _NON_FINITE,
    QUATERNION_NORM_TOL,
    Column,
    TableSchema,
    _fail,
    _num,
)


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

"""Ceiling-map CSV files (docs/system.md: ceiling), the schema documentation, locating datasets, the module's command line.

Part of the dataset format v1 (see ``hiball_graph.dataset`` and datasets/README.md).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hiball_graph.dataset.reader import (
    _read,
    check_truth,
    validate_dataset,
)
from hiball_graph.dataset.schemas import (
    KINDS,
    MANIFEST_NAME,
    QUATERNION_NORM_TOL,
    SCHEMAS,
    DatasetError,
    _fail,
)
from hiball_graph.dataset.tables import (
    _first,
    _format_table,
    _parse_table,
    _split_lines,
)
from hiball_graph.fileio import atomic_write_bytes


def read_ceiling_csv(
    path: str | os.PathLike[str], *, require_contiguous: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read a ceiling map: header ``led_id,x,y,z`` (m), calibrated maps add ``sx,sy,sz`` (1-σ, m).

    Returns (ids (N,) int64, xyz (N, 3) float64, sigma (N, 3) float64 or None), in file order.
    Ids must be unique and non-negative (``require_contiguous``: exactly 0..N-1 in any order).
    """
    p = Path(path)
    return parse_ceiling_csv(_read(p, "ceiling map"), str(p), require_contiguous=require_contiguous)


def parse_ceiling_csv(
    data: bytes, display: str, *, require_contiguous: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``read_ceiling_csv`` on the bytes of a map file; errors name ``display``."""
    cols = _parse_table(SCHEMAS["ceiling_map"], _split_lines(data, display), display)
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


def parse_ceiling_coefficients(
    data: bytes, display: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The non-point LED coefficients of a map file's bytes: (ids (N,), k (N,) m, sk (N,) m) in
    file order, or None when the map has no ``k, sk`` columns (point LEDs)."""
    cols = _parse_table(SCHEMAS["ceiling_map"], _split_lines(data, display), display)
    if "k" not in cols:
        return None
    return cols["led_id"].copy(), cols["k"].copy(), cols["sk"].copy()


def read_ceiling_coefficients(
    path: str | os.PathLike[str],
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``parse_ceiling_coefficients`` of a map file (docs/led_model.md)."""
    p = Path(path)
    return parse_ceiling_coefficients(_read(p, "ceiling map"), str(p))


def write_ceiling_csv(
    path: str | os.PathLike[str],
    ids: Any,
    xyz: Any,
    sigma: Any | None = None,
    k: Any | None = None,
    k_sigma: Any | None = None,
) -> None:
    """Write a ceiling map atomically (format of ``read_ceiling_csv``; floats repr-exact); with
    ``k`` and ``k_sigma`` (N,) the non-point LED coefficients and their 1-sigma (m)."""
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
    if (k is None) != (k_sigma is None):
        _fail(display, "k and k_sigma go together")
    if k is not None:
        k, k_sigma = np.asarray(k, dtype=float), np.asarray(k_sigma, dtype=float)
        if k.shape != ids.shape or k_sigma.shape != ids.shape:
            _fail(display, f"k {k.shape} and k_sigma {k_sigma.shape}: expected {ids.shape}")
        columns.update(k=k, sk=k_sigma)
    data, _ = _format_table(SCHEMAS["ceiling_map"], columns, display)
    atomic_write_bytes(path, data)


_COV_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_COV_NAMES = ("xx", "xy", "xz", "yy", "yz", "zz")


def _sym(cols: dict, prefix: str) -> np.ndarray:
    out = np.empty((len(cols["led_id"]), 3, 3))
    for (a, b), name in zip(_COV_PAIRS, _COV_NAMES):
        out[:, a, b] = out[:, b, a] = cols[f"{prefix}_{name}"]
    return out


def read_ceiling_covariance_csv(
    path: str | os.PathLike[str],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Read a map's covariance sidecar (schema ``ceiling_covariance``): (ids (N,), n_poses (N,),
    shape covariance (N, 3, 3) m², world-frame covariance (N, 3, 3) m²), in file order. A
    matrix that is not positive definite is refused with its line and field."""
    p = Path(path)
    display = str(p)
    cols = _parse_table(
        SCHEMAS["ceiling_covariance"],
        _split_lines(_read(p, "ceiling covariance"), display),
        display,
    )
    shape, world = _sym(cols, "shape"), _sym(cols, "world")
    for name, m in (("shape", shape), ("world", world)):
        ok = np.array([np.all(np.linalg.eigvalsh(x) > 0) for x in m], dtype=bool)
        if not ok.all():
            i = _first(~ok)
            _fail(display, "the covariance is not positive definite", i + 2, f"{name}_xx")
    return cols["led_id"].copy(), cols["n_poses"].copy(), shape, world


def write_ceiling_covariance_csv(
    path: str | os.PathLike[str], ids: Any, n_poses: Any, shape_cov: Any, world_cov: Any
) -> None:
    """Write a map's covariance sidecar atomically (format of ``read_ceiling_covariance_csv``)."""
    ids = np.asarray(ids)
    columns: dict[str, Any] = {"led_id": ids, "n_poses": np.asarray(n_poses, dtype=np.int64)}
    for prefix, cov in (("shape", np.asarray(shape_cov)), ("world", np.asarray(world_cov))):
        if cov.shape != (len(ids), 3, 3):
            _fail(str(path), f"{prefix} covariance {cov.shape}: expected ({len(ids)}, 3, 3)")
        for (a, b), name in zip(_COV_PAIRS, _COV_NAMES):
            columns[f"{prefix}_{name}"] = cov[:, a, b]
    data, _ = _format_table(SCHEMAS["ceiling_covariance"], columns, str(path))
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

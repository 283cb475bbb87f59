"""A command's inputs, read and checked the same way everywhere (the commands and ``hiball check``).

- Head models: ``read_head(path)``, ``dataset_head(ds)``, ``head_for(path, ds)``: a regular
  file, JSON, the head-model format (docs/head_model.md) and a valid camera for every view
  (``plausibility.check_head``).
- Ceiling maps: ``read_map(path)``: the map format (datasets/README.md) and
  ``plausibility.check_map``; ``read_map_sigma(choice, ceiling, map_ids)``: the per-LED sigma
  to weight sightings with (``ceiling_shape_sigma.csv`` beside the map, or a named file);
  ``read_map_uncertainty``: the same, preferring the full covariances and campaign pose counts
  of ``ceiling_covariance.csv``.
- A dataset's attachments: ``check_attachments(ds)`` validates each by its own schema.

Every error is a ``ValueError`` subclass with a one-line message naming the file and the field.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hiball_graph.head import HeadModel, head_from_bytes, load_head
from hiball_graph.plausibility import check_head, check_map, refuse_or_warnings

HEAD_ATTACHMENTS = ("head", "head_truth")
"""Attachments that hold a head model."""
MAP_ATTACHMENTS = ("ceiling", "reference_ceiling")
"""Attachments that hold a ceiling map (``reference_ceiling``: a truth dataset's reference map)."""


def _checked(model: HeadModel, source: str) -> HeadModel:
    refuse_or_warnings(check_head(model, source))
    return model


def read_head(path: str | os.PathLike[str]) -> HeadModel:
    """A head-model file, parsed and checked (``plausibility.check_head``)."""
    return _checked(load_head(path), str(path))


def dataset_head(ds, name: str = "head") -> HeadModel:
    """The head model attached to a loaded dataset (checksum, format, camera checks)."""
    if not ds.has_file(name):
        raise ValueError(f"{ds.path}: no {name}.json attachment; give --head FILE")
    source = str(ds.file_path(name))
    return _checked(head_from_bytes(ds.read_file(name), source), source)


def head_for(path: str | os.PathLike[str] | None, ds) -> tuple[HeadModel, str]:
    """(head model, where it came from): the file ``path`` if given, else the dataset's own."""
    if path:
        return read_head(path), str(path)
    return dataset_head(ds), str(ds.file_path("head"))


def read_map(
    path: str | os.PathLike[str], *, require_contiguous: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A ceiling-map CSV (ids, xyz m, sigma m or None), parsed and checked (``check_map``)."""
    from hiball_graph.dataset import read_ceiling_csv

    ids, xyz, sigma = read_ceiling_csv(path, require_contiguous=require_contiguous)
    refuse_or_warnings(check_map(xyz, sigma, str(path)))
    return ids, xyz, sigma


def read_map_coefficients(
    ceiling: str | os.PathLike[str], map_ids: np.ndarray
) -> np.ndarray | None:
    """The non-point LED coefficients k (M,) m of a map file, aligned with ``map_ids`` (the
    ids its ``read_map`` gave), or None when the map has none (point LEDs, docs/led_model.md)."""
    from hiball_graph.dataset import read_ceiling_coefficients

    found = read_ceiling_coefficients(ceiling)
    if found is None:
        return None
    ids, k, _ = found
    pos = {int(i): n for n, i in enumerate(ids)}
    return np.array([k[pos[int(i)]] for i in map_ids])


def read_map_sigma(
    choice: str, ceiling: str | os.PathLike[str], map_ids: np.ndarray
) -> tuple[np.ndarray | None, str]:
    """(per-LED sigma (M, 3) m aligned with ``map_ids``, or None; a line saying where it came
    from). ``choice``: 'none', 'auto' (``ceiling_shape_sigma.csv`` beside the map ``ceiling``,
    if present) or a map CSV path with sx, sy, sz columns (read and checked by ``read_map``)."""
    if choice == "none":
        return None, "not used (--led-sigma none)"
    if choice == "auto":
        candidate = Path(ceiling).with_name("ceiling_shape_sigma.csv")
        if not candidate.exists():
            return None, "not used (no ceiling_shape_sigma.csv beside the map)"
        choice = str(candidate)
    ids, _, sigma = read_map(choice)
    if sigma is None:
        raise ValueError(f"{choice}: has no sx, sy, sz columns to weight sightings with")
    pos = {int(i): k for k, i in enumerate(ids)}
    missing = [int(i) for i in map_ids if int(i) not in pos]
    if missing:
        raise ValueError(
            f"{choice}: {len(missing)} LEDs of the map are missing (e.g. {missing[0]})"
        )
    return sigma[
        [pos[int(i)] for i in map_ids]
    ], f"sightings weighted by the LED shape sigma of {choice}"


def read_map_uncertainty(
    choice: str, ceiling: str | os.PathLike[str], map_ids: np.ndarray
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None, str]:
    """(shape covariance (M, 3, 3) or None, shape sigma (M, 3) or None, campaign pose counts
    (M,) or None, where it came from), aligned with ``map_ids``. ``choice``: 'none'; 'auto'
    (``ceiling_covariance.csv`` beside the map if present: full covariances and pose counts;
    else ``ceiling_shape_sigma.csv``; else nothing); a covariance sidecar (a file whose header
    starts ``led_id,n_poses``) or a map CSV with sx, sy, sz."""
    from hiball_graph.dataset import read_ceiling_covariance_csv

    if choice == "auto":
        candidate = Path(ceiling).with_name("ceiling_covariance.csv")
        if candidate.exists():
            choice = str(candidate)
    is_cov = choice not in ("auto", "none") and _header(choice).startswith("led_id,n_poses")
    if not is_cov:
        sigma, source = read_map_sigma(choice, ceiling, map_ids)
        return None, sigma, None, source
    ids, n_poses, shape, _world = read_ceiling_covariance_csv(choice)
    pos = {int(i): k for k, i in enumerate(ids)}
    missing = [int(i) for i in map_ids if int(i) not in pos]
    if missing:
        raise ValueError(
            f"{choice}: {len(missing)} LEDs of the map are missing (e.g. {missing[0]})"
        )
    rows = [pos[int(i)] for i in map_ids]
    return shape[rows], None, n_poses[rows], f"LED shape covariance of {choice}"


def _header(path: str) -> str:
    """The first line of a text file ('' if it cannot be read: the reader says why later)."""
    try:
        with open(path, "rb") as f:
            return f.readline(256).decode("utf-8", "replace").strip()
    except OSError:
        return ""


def check_attachments(ds) -> list[str]:
    """Validate every attachment of a loaded dataset by its own schema (head models, ceiling
    maps; others are checked by their SHA-256 only). Returns one line per attachment; raises
    the error of the command that would read it."""
    from hiball_graph.dataset import parse_ceiling_csv

    lines = []
    for name in ds.manifest["files"]:
        path = ds.file_path(name)
        if name in HEAD_ATTACHMENTS:
            model = _checked(head_from_bytes(ds.read_file(name), str(path)), str(path))
            lines.append(f"  attachment {name} ({Path(path).name}): head model '{model.model}' OK")
        elif name in MAP_ATTACHMENTS:
            _ids, xyz, sigma = parse_ceiling_csv(ds.read_file(name), str(path))
            refuse_or_warnings(check_map(xyz, sigma, str(path)))
            lines.append(
                f"  attachment {name} ({Path(path).name}): ceiling map, {len(xyz)} LEDs OK"
            )
        else:
            ds.read_file(name)
            lines.append(f"  attachment {name} ({Path(path).name}): no schema, checksum OK")
    return lines

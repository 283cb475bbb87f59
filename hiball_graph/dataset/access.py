"""Typed accessors of loaded datasets used by every command: the head model to use, the truth
beside a measurement, the true poses of given pose ids and the true ceiling (reports only), and
a ceiling map's per-LED sigma file.

Part of the dataset format v1 (see ``hiball_graph.dataset`` and datasets/README.md). SI units;
rotations world_from_head as (P, 3, 3) matrices (files hold quaternions w, x, y, z).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from hiball_graph.dataset.maps import read_ceiling_csv
from hiball_graph.dataset.reader import Dataset, check_truth, load_dataset
from hiball_graph.geometry import rotation_from_quat
from hiball_graph.head import HeadModel, head_from_dict, load_head

__all__ = ["dataset_head", "map_sigma_beside", "truth_ceiling", "truth_dataset", "truth_poses"]


def dataset_head(
    dataset: Dataset, override: str | os.PathLike[str] | None = None, hint: str = "; give --head"
) -> tuple[HeadModel, str]:
    """(head model, where it came from): the ``override`` head.json if given, else the
    dataset's head.json attachment (checked against its manifest). ValueError without one (its
    message ends with ``hint``)."""
    if override:
        return load_head(override), str(override)
    if not dataset.has_file("head"):
        raise ValueError(f"{dataset.path}: no head.json attachment{hint}")
    source = str(dataset.file_path("head"))
    return head_from_dict(json.loads(dataset.read_file("head")), source), source


def truth_dataset(path: str | os.PathLike[str] | None, measurement: Dataset) -> Dataset | None:
    """The truth dataset at ``path`` checked against ``measurement`` (``check_truth``), or None
    without a path."""
    if path is None:
        return None
    truth = load_dataset(path, expected_kind="truth")
    check_truth(truth, measurement)
    return truth


def truth_poses(truth: Dataset, pose_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (P, 3, 3), t (P, 3)) world_from_head of ``pose_ids`` (P,) from a truth dataset's
    ``truth_poses`` table; ValueError naming the first pose id it lacks."""
    tp = truth.table("truth_poses")
    index = {int(p): i for i, p in enumerate(tp["pose_id"])}
    missing = [int(p) for p in pose_ids if int(p) not in index]
    if missing:
        raise ValueError(f"{truth.path}: truth_poses has no pose {missing[0]}")
    rows = np.array([index[int(p)] for p in pose_ids], dtype=np.int64)
    q = np.column_stack([tp["qw"], tp["qx"], tp["qy"], tp["qz"]])[rows]
    t = np.column_stack([tp["x"], tp["y"], tp["z"]])[rows]
    return rotation_from_quat(q).reshape(-1, 3, 3), t.reshape(-1, 3)


def truth_ceiling(truth: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """(LED ids (n,), positions (n, 3) m in W) of a truth dataset's ``truth_ceiling`` table."""
    tc = truth.table("truth_ceiling")
    return tc["led_id"], np.column_stack([tc["x"], tc["y"], tc["z"]])


def map_sigma_beside(
    choice: str, ceiling: str | os.PathLike[str], map_ids: np.ndarray
) -> tuple[np.ndarray | None, str]:
    """(per-LED sigma (M, 3) m aligned with ``map_ids``, or None; a line saying where it came
    from). ``choice``: 'none', 'auto' (``ceiling_shape_sigma.csv`` beside the map ``ceiling``,
    if present) or a map CSV path with sx, sy, sz columns."""
    if choice == "none":
        return None, "not used (--led-sigma none)"
    if choice == "auto":
        candidate = Path(ceiling).with_name("ceiling_shape_sigma.csv")
        if not candidate.exists():
            return None, "not used (no ceiling_shape_sigma.csv beside the map)"
        choice = str(candidate)
    ids, _, sigma = read_ceiling_csv(choice)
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

"""The truth of a measurement dataset, for reports (estimators never read it): the truth dataset
checked against the measurements, the true poses of given pose ids, the true ceiling.

Part of the dataset format v1 (see ``hiball_graph.dataset`` and datasets/README.md). SI units;
rotations world_from_head as (P, 3, 3) matrices (files hold quaternions w, x, y, z).
"""

from __future__ import annotations

import os

import numpy as np

from hiball_graph.dataset.reader import Dataset, check_truth, load_dataset
from hiball_graph.geometry import rotation_from_quat

__all__ = ["truth_ceiling", "truth_dataset", "truth_poses"]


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

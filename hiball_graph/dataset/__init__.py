"""Dataset format v1: one documented on-disk format for every measurement and truth set.

A dataset is a directory holding ``manifest.json`` and CSV tables (one header line, comma
separated, no comments), plus optional attachments (``head.json``...). The manifest names the
kind of data, the units and frames, and every file with its SHA-256 (and row count for tables);
the loader checks all of it and every value against the schemas of ``schemas.py``, and raises
``DatasetError`` naming the file, the 1-based line and the field. The full description, with a
table per schema, is ``datasets/README.md``; the schema tables in it are generated from
``SCHEMAS`` (``python -m hiball_graph.dataset --schema-markdown``) and a test keeps them in sync.

Frames and units (docs/system.md: frames): SI only (m, rad, s). World W is the ceiling frame; a pose is
``world_from_head`` (p_W = R p_H + t) stored as t = (x, y, z) in m and a unit quaternion
(qw, qx, qy, qz); (u, v) are normalized LEPD centroids in [-1, 1].

Truth apart (docs/system.md: defaults): a measurement dataset (kind campaign, validation, trajectory,
goniometer) never holds ground truth; truth is a separate dataset of kind "truth" whose
``metadata.measurement_dataset_id`` names the measurements' ``dataset_id``.

Writing is atomic: ``DatasetWriter`` validates everything in memory, writes a temporary sibling
directory, fsyncs it and renames it into place; ``atomic_write_bytes``/``atomic_write_text``
(re-exported from ``hiball_graph.fileio``) do the same for single files.
"""

from __future__ import annotations

from hiball_graph.dataset.maps import (
    main,
    parse_ceiling_coefficients,
    parse_ceiling_csv,
    read_ceiling_coefficients,
    read_ceiling_covariance_csv,
    read_ceiling_csv,
    resolve_dataset,
    schema_markdown,
    write_ceiling_covariance_csv,
    write_ceiling_csv,
)
from hiball_graph.dataset.reader import (
    Dataset,
    check_truth,
    load_dataset,
    validate_dataset,
)
from hiball_graph.dataset.schemas import (
    FORMAT_NAME,
    FORMAT_VERSION,
    KINDS,
    MANIFEST_NAME,
    MEASUREMENT_KINDS,
    SCHEMAS,
    Column,
    DatasetError,
    KindRule,
    TableSchema,
)
from hiball_graph.dataset.truth import truth_ceiling, truth_dataset, truth_poses
from hiball_graph.dataset.writer import (
    DatasetWriter,
)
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
    "parse_ceiling_coefficients",
    "parse_ceiling_csv",
    "read_ceiling_coefficients",
    "read_ceiling_covariance_csv",
    "read_ceiling_csv",
    "resolve_dataset",
    "schema_markdown",
    "truth_ceiling",
    "truth_dataset",
    "truth_poses",
    "validate_dataset",
    "write_ceiling_covariance_csv",
    "write_ceiling_csv",
]

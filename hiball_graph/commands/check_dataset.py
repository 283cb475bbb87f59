"""``hiball check DIR [DIR...]``: validate dataset directories (format v1, ``datasets/README.md``).

Each DIR is a dataset directory, or a simulation output ``OUT`` holding ``measurements/`` and
``truth/`` (both are checked, and the truth against its measurements). Prints each dataset's
summary and exits 0, or prints the first error, naming the file, the 1-based line and the field,
and exits 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = (
    "validate dataset directories (manifest, checksums, every value); exit 2 naming file/line/field"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "dirs",
        nargs="+",
        metavar="DIR",
        help="dataset directory, or OUT with measurements/ and truth/",
    )


def _expand(path: Path) -> list[Path]:
    from hiball_graph.dataset import MANIFEST_NAME

    if not (path / MANIFEST_NAME).exists():
        subs = [path / n for n in ("measurements", "truth") if (path / n / MANIFEST_NAME).exists()]
        if subs:
            return subs
    return [path]


def run(args: argparse.Namespace) -> int:
    from hiball_graph.dataset import DatasetError, check_truth, validate_dataset

    for d in args.dirs:
        paths = _expand(Path(d))
        try:
            loaded = [validate_dataset(p) for p in paths]
            if len(loaded) == 2 and loaded[1].kind == "truth":
                check_truth(loaded[1], loaded[0])
        except DatasetError as exc:
            print(f"hiball check: {exc}", file=sys.stderr)
            return 2
        for ds in loaded:
            print(ds.summary())
        if len(loaded) == 2 and loaded[1].kind == "truth":
            print(f"  {loaded[1].path} is the truth of {loaded[0].path}: OK")
    return 0

"""``hiball check DIR [DIR...]``: validate dataset directories (format v1, ``datasets/README.md``).

Each DIR is a dataset directory, or a simulation output holding ``measurements/`` and ``truth/``:
both are checked, and the truth against its measurements (the truth names the measurements'
dataset id, which carries the run's nonce). A truth dataset given alone is checked against the
measurements beside it, which must be there. Every table is checked against its schema, every
attachment by its own (a head model exactly as the commands read it, a ceiling map), and only
regular files inside the dataset directory are read (no FIFO, device or symbolic link out),
each at most ``fileio.MAX_INPUT_BYTES``. Prints each dataset's summary and exits 0, or prints
the first error, naming the file, the 1-based line and the field, and exits 2.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = (
    "validate dataset directories (manifest, checksums, every value and attachment); exit 2 "
    "naming file/line/field"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "dirs",
        nargs="+",
        metavar="DIR",
        help="dataset directory, or OUT with measurements/ and truth/",
    )


def _expand(path: Path) -> list[Path]:
    """The dataset directories to check for one DIR argument: DIR itself, or OUT's
    measurements/ and truth/ (a truth/ without its measurements/ is an error)."""
    from hiball_graph.dataset import MANIFEST_NAME, DatasetError

    if (path / MANIFEST_NAME).exists() or path.is_symlink():
        if path.name == "truth" and not (path.parent / "measurements").exists():
            return [path]  # a truth alone: checked as given
        if path.name == "truth":
            return [path.parent / "measurements", path]
        return [path]
    meas, truth = path / "measurements", path / "truth"
    if truth.exists() and not (meas / MANIFEST_NAME).exists():
        raise DatasetError(
            f"{meas}: missing (the measurements that {truth} is the truth of): "
            "this simulation output is incomplete"
        )
    subs = [p for p in (meas, truth) if (p / MANIFEST_NAME).exists()]
    return subs or [path]


def run(args: argparse.Namespace) -> int:
    from hiball_graph.dataset import check_truth, validate_dataset
    from hiball_graph.inputs import check_attachments

    for d in args.dirs:
        paths = _expand(Path(d))
        loaded = [validate_dataset(p) for p in paths]
        attachments = [check_attachments(ds) for ds in loaded]
        paired = len(loaded) == 2 and loaded[1].kind == "truth"
        if paired:
            check_truth(loaded[1], loaded[0])
        for ds, lines in zip(loaded, attachments):
            print(ds.summary())
            for line in lines:
                print(line)
        if paired:
            print(f"  {loaded[1].path} is the truth of {loaded[0].path}: OK")
    return 0

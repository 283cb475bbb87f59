"""Where simulations write: ``OUT/measurements`` and, apart, ``OUT/truth``, both or neither.

``simulation_output(out)`` yields a temporary sibling directory; the caller writes the two
datasets into it (with ``dataset.DatasetWriter``); on success the directory is renamed to ``out``
in one step, so an interrupted run leaves nothing behind.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

MEASUREMENTS = "measurements"
TRUTH = "truth"


@contextmanager
def simulation_output(out: str | os.PathLike[str], overwrite: bool = False) -> Iterator[Path]:
    """Temporary directory that becomes ``out`` when the block succeeds."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (use --overwrite to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        yield tmp
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, old / "x")
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise

"""Where simulations write: ``OUT/measurements`` and, apart, ``OUT/truth``, both or neither.

``simulation_output(out)`` checks OUT (``hiball_graph.output.prepare_output``: never over
anything that ``hiball simulate`` did not write, an earlier simulation only with ``overwrite``)
and yields a temporary sibling directory; the caller writes the two datasets into it (with
``dataset.DatasetWriter``); on success the directory is renamed to ``out`` in one step, so an
interrupted run leaves nothing behind and a truth is never paired with another run's
measurements. Dataset ids carry a run nonce (``hiball_graph.output.new_run_id``).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from hiball_graph.output import prepare_output, writing

MEASUREMENTS = "measurements"
TRUTH = "truth"
COMMAND = "simulate"


@contextmanager
def simulation_output(
    out: str | os.PathLike[str],
    overwrite: bool = False,
    inputs: Iterable[str | os.PathLike[str] | None] = (),
) -> Iterator[Path]:
    """Temporary directory that becomes ``out`` when the block succeeds."""
    inputs = list(inputs)
    target = prepare_output(out, COMMAND, overwrite=overwrite, inputs=inputs)
    with writing(target, inputs) as tmp:
        yield tmp

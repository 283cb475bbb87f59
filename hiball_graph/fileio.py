"""Files in and out: atomic writes (a crash or Ctrl-C never leaves a half-written file) and
guarded reads (regular files only, size-capped, optionally confined to a directory)."""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

MAX_INPUT_BYTES = 2 << 30
"""Largest input file read (2 GiB): a 60 s tracking stream is ~10 MB, a campaign ~5 MB."""


class InputFileError(ValueError):
    """An input file cannot be read safely; the message starts with its path."""


def read_regular_file(
    path: str | Path,
    what: str = "input file",
    *,
    within: str | Path | None = None,
    max_bytes: int = MAX_INPUT_BYTES,
) -> bytes:
    """Bytes of ``path`` if it is a regular file (not a FIFO, device, socket or directory) of at
    most ``max_bytes``; with ``within``, its real path (symlinks followed) must lie inside that
    directory. Raises ``InputFileError`` naming the file and ``what`` it is."""
    p = Path(path)
    if within is not None:
        root = os.path.realpath(within)
        real = os.path.realpath(p)
        if os.path.commonpath([root, real]) != root:
            raise InputFileError(
                f"{p}: a symbolic link out of {within} ({what}); a dataset reads only its own files"
            )
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise InputFileError(f"{p}: missing ({what})") from None
    except OSError as exc:
        raise InputFileError(f"{p}: cannot be read: {exc.strerror} ({what})") from None
    if stat.S_ISDIR(st.st_mode):
        raise InputFileError(f"{p}: is a directory, not a file ({what})")
    if not stat.S_ISREG(st.st_mode):
        kind = (
            "a FIFO"
            if stat.S_ISFIFO(st.st_mode)
            else "a device"
            if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
            else "a socket"
            if stat.S_ISSOCK(st.st_mode)
            else "not a regular file"
        )
        raise InputFileError(f"{p}: is {kind}, not a regular file ({what})")
    if st.st_size > max_bytes:
        raise InputFileError(
            f"{p}: {st.st_size} bytes, more than the {max_bytes} bytes an input may have ({what})"
        )
    try:
        with open(p, "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise InputFileError(f"{p}: cannot be read: {exc.strerror} ({what})") from None
    if len(data) > max_bytes:  # grew while being read
        raise InputFileError(f"{p}: more than {max_bytes} bytes ({what})")
    return data


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary sibling file, fsync and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Text (UTF-8) version of ``atomic_write_bytes``."""
    atomic_write_bytes(path, text.encode("utf-8"))


def json_safe(x):
    """A copy of a report made of dicts, lists, numbers and strings that strict JSON accepts:
    NaN and infinities become None, numpy scalars become Python numbers."""
    import math

    import numpy as np

    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x

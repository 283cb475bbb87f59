"""Output directories: written whole or not at all, never over anything hiball did not write.

Every command that writes (``simulate``, ``calibrate``, ``validate``, ``compare``, ``track``,
``intrinsics``, ``plan``) takes ``-o OUT``, and OUT is always a directory. The rules:

- ``prepare_output`` checks OUT before any work starts and raises ``OutputError`` (exit 2) when
  OUT is, holds or lies inside one of the command's inputs; when OUT is a file or a symbolic
  link; when OUT is a non-empty directory without a marker written by hiball; when the marker
  names another command; when it names the same command but ``--overwrite`` was not given; and
  when OUT holds entries that the marker does not list (``--overwrite`` replaces only what the
  same command wrote).
- ``writing(target)`` yields a fresh hidden sibling ``.OUT.hiball-tmp-XXXXXXXX`` holding the
  marker ``.hiball-output.json`` (command, program version, time, process, state). The command
  writes everything there; on success the marker lists the files, the target is checked again,
  and the sibling is renamed to OUT in one step (an earlier output of the same command is renamed
  aside first and deleted after). Signals are held during the renames. On any exception,
  Ctrl-C and SIGTERM included, the sibling is deleted and OUT is left as it was.
- After a ``kill -9`` only a hidden sibling remains; the next run on the same OUT deletes it
  if its marker says hiball wrote it and its process is gone, or if it is still empty (killed
  before its marker was written); a sibling left in the middle of a replacement is put back as
  OUT first.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import stat
import tempfile
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

MARKER_NAME = ".hiball-output.json"
MARKER_FORMAT = "hiball-output"
MARKER_VERSION = 1
_TMP = ".hiball-tmp-"
_OLD = ".hiball-old-"
_MARKER_MAX_BYTES = 1 << 20


class OutputError(ValueError):
    """``-o OUT`` cannot be used; the message names OUT and the reason."""


@dataclass(frozen=True)
class OutputTarget:
    """A checked output directory: ``path`` (absolute), the writing command, the option."""

    path: Path
    command: str
    overwrite: bool = False

    def __post_init__(self) -> None:
        if not self.command or not isinstance(self.command, str):
            raise ValueError("OutputTarget.command: a non-empty command name")
        object.__setattr__(self, "path", Path(os.path.abspath(self.path)))


def new_run_id(prefix: str) -> str:
    """``prefix`` plus a random run nonce (``-r`` and 8 hex digits): two runs never share an id,
    so a truth dataset can only be paired with the measurements written in the same run."""
    return f"{prefix}-r{secrets.token_hex(4)}"


def read_marker(directory: str | os.PathLike[str]) -> dict | None:
    """The marker of an output directory as a dict, or None when there is none or it is not
    one of ours (not a regular file, too large, not JSON, another format)."""
    p = Path(directory) / MARKER_NAME
    try:
        st = os.lstat(p)
        if not stat.S_ISREG(st.st_mode) or st.st_size > _MARKER_MAX_BYTES:
            return None
        m = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(m, dict) or m.get("format") != MARKER_FORMAT:
        return None
    if not isinstance(m.get("command"), str) or not isinstance(m.get("files", []), list):
        return None
    return m


def _legacy_simulation(out: Path, entries: set[str]) -> dict | None:
    """A simulation output written before markers existed (``measurements/`` and ``truth/``,
    each a hiball dataset, nothing else): treated as written by ``hiball simulate``."""
    if not entries or not entries <= {"measurements", "truth"}:
        return None
    for name in entries:
        p = out / name / "manifest.json"
        try:
            st = os.lstat(p)
            ok = stat.S_ISREG(st.st_mode) and st.st_size <= _MARKER_MAX_BYTES
            m = json.loads(p.read_text(encoding="utf-8")) if ok else None
        except (OSError, ValueError):
            return None
        if not isinstance(m, dict) or m.get("format") != "hiball-dataset":
            return None
    return {"format": MARKER_FORMAT, "command": "simulate", "files": sorted(entries)}


def _marker(command: str, state: str, files: list[str], inputs: list[str]) -> dict:
    from hiball_graph import __version__

    return {
        "format": MARKER_FORMAT,
        "version": MARKER_VERSION,
        "command": command,
        "hiball_graph": __version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "state": state,
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "inputs": inputs,
        "files": files,
    }


def _write_marker(directory: Path, marker: dict) -> None:
    path = directory / MARKER_NAME
    tmp = directory / f"{MARKER_NAME}.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(json.dumps(marker, indent=1) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _process_alive(marker: dict) -> bool:
    if marker.get("host") != socket.gethostname():
        return True  # cannot tell: leave it alone
    pid = marker.get("pid")
    if not isinstance(pid, int) or pid <= 0:
        return False
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def _clean_stale_siblings(out: Path) -> None:
    """Remove temporary siblings of ``out`` left by a killed run (only ours, only when their
    process is gone); put back an output that a killed replacement had moved aside."""
    parent = out.parent
    try:
        names = os.listdir(parent)
    except OSError:
        return
    for name in sorted(names):
        for tag in (_TMP, _OLD):
            if not name.startswith(f".{out.name}{tag}"):
                continue
            p = parent / name
            if p.is_symlink() or not p.is_dir():
                continue
            m = read_marker(p)
            if m is None:
                try:
                    inside = set(os.listdir(p))
                except OSError:
                    continue
                if inside <= {f"{MARKER_NAME}.tmp"}:  # killed before its marker was written
                    shutil.rmtree(p, ignore_errors=True)
                continue
            if _process_alive(m):
                continue
            if tag == _OLD and not os.path.lexists(out):
                os.rename(p, out)  # a replacement was killed between its two renames
            else:
                shutil.rmtree(p, ignore_errors=True)


def _check_inputs(out: Path, inputs: Iterable[str | os.PathLike[str] | None]) -> None:
    real_out = Path(os.path.realpath(out))
    for item in inputs:
        if item is None:
            continue
        real_in = Path(os.path.realpath(item))
        if real_in == real_out:
            raise OutputError(f"{out}: is an input of this command ({item}); give another -o")
        if real_out in real_in.parents:
            raise OutputError(
                f"{out}: contains the input {item}; an input is never an output, give another -o"
            )
        if real_in in real_out.parents:
            raise OutputError(
                f"{out}: lies inside the input {item}; an input is never an output, give another -o"
            )


def _check_state(out: Path, command: str, overwrite: bool) -> None:
    """Raise ``OutputError`` unless ``out`` is absent, an empty directory, or (with
    ``overwrite``) an output of ``command`` holding only what its marker lists."""
    if out.is_symlink():
        raise OutputError(f"{out}: is a symbolic link; -o names a directory to create")
    if not os.path.lexists(out):
        if os.path.lexists(out.parent) and not out.parent.is_dir():
            raise OutputError(f"{out.parent}: exists and is not a directory")
        return
    if not out.is_dir():
        raise OutputError(f"{out}: exists and is not a directory (-o names a directory)")
    try:
        entries = set(os.listdir(out))
    except OSError as exc:
        raise OutputError(f"{out}: cannot be listed ({exc.strerror})") from None
    if not entries:
        return
    m = read_marker(out) or _legacy_simulation(out, entries)
    if m is None:
        raise OutputError(
            f"{out}: not empty and not written by hiball (no {MARKER_NAME}); "
            "give a new or empty directory"
        )
    if m["command"] != command:
        raise OutputError(
            f"{out}: holds the output of `hiball {m['command']}`, not of `hiball {command}`; "
            "give another directory"
        )
    if not overwrite:
        raise OutputError(
            f"{out}: holds an earlier `hiball {command}` output (written {m.get('created', '?')});"
            " pass --overwrite to replace it"
        )
    foreign = sorted(entries - set(map(str, m.get("files", []))) - {MARKER_NAME})
    if foreign:
        raise OutputError(
            f"{out / foreign[0]}: not written by `hiball {command}` (its {MARKER_NAME} does not "
            "list it); --overwrite replaces only what hiball wrote: move it away first"
        )


def prepare_output(
    path: str | os.PathLike[str],
    command: str,
    *,
    overwrite: bool = False,
    inputs: Iterable[str | os.PathLike[str] | None] = (),
) -> OutputTarget:
    """Check ``-o path`` for ``command`` before any work (module docstring); returns the target.

    ``inputs`` are the files and directories the command reads: OUT may not equal, contain or
    lie inside any of them. Raises ``OutputError``.
    """
    if not str(path):
        raise OutputError("-o: an empty path")
    target = OutputTarget(Path(path), command, overwrite)
    _check_inputs(target.path, inputs)
    _clean_stale_siblings(target.path)
    _check_state(target.path, command, overwrite)
    return target


@contextmanager
def _signals_held() -> Iterator[None]:
    sigs = {signal.SIGINT, signal.SIGTERM}
    try:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    except (AttributeError, OSError, ValueError):  # pragma: no cover - not POSIX
        old = None
    try:
        yield
    finally:
        if old is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems cannot fsync a directory
        pass
    finally:
        os.close(fd)


def _install(tmp: Path, out: Path) -> None:
    if not os.path.lexists(out) or (out.is_dir() and not os.listdir(out)):
        os.rename(tmp, out)  # a new name, or over an empty directory
        _fsync_dir(out.parent)
        return
    old = out.parent / f".{out.name}{_OLD}{secrets.token_hex(4)}"
    os.rename(out, old)
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old, out)
        raise
    _fsync_dir(out.parent)
    shutil.rmtree(old, ignore_errors=True)


@contextmanager
def writing(
    target: OutputTarget, inputs: Iterable[str | os.PathLike[str] | None] = ()
) -> Iterator[Path]:
    """Yield a fresh temporary sibling of ``target.path``; on success move it into place whole.

    On any exception (KeyboardInterrupt and SIGTERM included) the sibling is removed and the
    target is untouched. ``inputs`` are recorded in the marker.
    """
    out = target.path
    recorded = [str(p) for p in inputs if p is not None]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}{_TMP}", dir=out.parent))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
        _write_marker(tmp, _marker(target.command, "writing", [], recorded))
        yield tmp
        files = sorted(e for e in os.listdir(tmp) if e != MARKER_NAME)
        _write_marker(tmp, _marker(target.command, "complete", files, recorded))
        _fsync_dir(tmp)
        with _signals_held():
            _check_state(out, target.command, target.overwrite)  # it may have changed meanwhile
            _install(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_output(
    path: str | os.PathLike[str],
    command: str,
    *,
    overwrite: bool = False,
    inputs: Iterable[str | os.PathLike[str] | None] = (),
):
    """``prepare_output`` then ``writing``: a context manager yielding the temporary directory."""
    inputs = list(inputs)
    return writing(prepare_output(path, command, overwrite=overwrite, inputs=inputs), inputs)


# -- outputs built in place over a long run (a capture, a recording, a live session) ----------
def start_working(
    target: OutputTarget, files: Iterable[str], inputs: Iterable[str | os.PathLike[str] | None] = ()
) -> Path:
    """Create (or keep) ``target.path`` as a working directory of ``target.command``: a
    directory whose files (``files``: e.g. a journal that must survive a crash, so it cannot
    live in a temporary sibling) grow in place while the command runs. Its marker, in state
    "working", lists ``files`` plus what the same command wrote there before (an earlier output
    being replaced with ``--overwrite`` stays until the new one is complete). Call after
    ``prepare_output``; finish with ``writing`` (the complete output replaces the directory
    whole) or ``finish_working``."""
    out = target.path
    out.mkdir(parents=True, exist_ok=True)
    old = read_marker(out)
    listed = set(files)
    if old is not None and old["command"] == target.command:
        listed |= set(map(str, old.get("files", [])))
    recorded = [str(p) for p in inputs if p is not None]
    _write_marker(out, _marker(target.command, "working", sorted(listed), recorded))
    _fsync_dir(out)
    return out


def working_state(path: str | os.PathLike[str], command: str) -> str | None:
    """The marker state ("working", "complete", ...) of an output of ``command``, else None."""
    m = read_marker(path)
    if m is None or m["command"] != command:
        return None
    return str(m.get("state", ""))


def finish_working(
    target: OutputTarget, inputs: Iterable[str | os.PathLike[str] | None] = ()
) -> None:
    """Mark a working directory complete, listing what it holds."""
    out = target.path
    files = sorted(e for e in os.listdir(out) if e != MARKER_NAME)
    recorded = [str(p) for p in inputs if p is not None]
    _write_marker(out, _marker(target.command, "complete", files, recorded))
    _fsync_dir(out)

"""Append-only journal: the crash-safe log an acquisition writes as it goes.

One record per line: ``<crc32 of the JSON, 8 hex digits> <JSON object>\\n``. A record is
written with a single ``write`` of the whole line, so after ``kill -9`` every record whose line
is complete is intact (the kernel has it even if the process never flushed again); ``sync``
(fsync) also protects them against a power loss and is called at natural boundaries (the end of
a bar station, every second of a recording). Floats go through ``json`` (Python's shortest
round-trip ``repr``), so a record reads back bit-exactly.

On reopening, ``Journal.open`` reads every complete record; a torn last line (the process died
while writing it) is cut off and reported, while damage anywhere else (a bad checksum, a line
that is not JSON) is an error naming the line: nothing is guessed.
"""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path

__all__ = ["Journal", "JournalError"]


class JournalError(ValueError):
    """A damaged journal (the message names the file and the line)."""


def _parse(path: Path, data: bytes) -> tuple[list[dict], int, bool]:
    """(records, length of the intact prefix in bytes, torn tail found)."""
    records = []
    pos = 0
    line_no = 0
    while pos < len(data):
        end = data.find(b"\n", pos)
        if end < 0:
            return records, pos, True  # torn last line
        line_no += 1
        line = data[pos:end]
        try:
            crc_text, body = line.split(b" ", 1)
            if int(crc_text, 16) != zlib.crc32(body) or len(crc_text) != 8:
                raise ValueError("checksum mismatch")
            rec = json.loads(body)
            if not isinstance(rec, dict) or "type" not in rec:
                raise ValueError("not a record")
        except ValueError as exc:
            raise JournalError(f"{path}, line {line_no}: damaged journal record ({exc})") from None
        records.append(rec)
        pos = end + 1
    return records, pos, False


class Journal:
    """An open journal for appending (use ``Journal.create`` or ``Journal.open``);
    ``records`` holds what was in the file when it was opened (appends are not kept in memory)."""

    def __init__(self, path: Path, records: list[dict], torn: bool) -> None:
        self.path = path
        self.records = records
        self.torn_tail = torn
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND)

    @classmethod
    def create(cls, path: str | Path, header: dict) -> Journal:
        """A new journal whose first record is ``header`` (refuses an existing file)."""
        path = Path(path)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        os.close(fd)
        j = cls(path, [], False)
        j.append({"type": "header", **header})
        j.sync()
        return j

    @classmethod
    def open(cls, path: str | Path) -> Journal:
        """Reopen an existing journal: read its records, cut a torn last line."""
        path = Path(path)
        data = path.read_bytes()
        records, intact, torn = _parse(path, data)
        if torn:
            with open(path, "r+b") as fh:
                fh.truncate(intact)
                fh.flush()
                os.fsync(fh.fileno())
        if not records or records[0].get("type") != "header":
            raise JournalError(f"{path}, line 1: not a journal (no header record)")
        return cls(path, records, torn)

    @staticmethod
    def read(path: str | Path) -> list[dict]:
        """The complete records of a journal, without modifying it."""
        path = Path(path)
        return _parse(path, path.read_bytes())[0]

    def append(self, record: dict) -> None:
        body = json.dumps(record, separators=(",", ":"), allow_nan=False).encode()
        line = b"%08x " % zlib.crc32(body) + body + b"\n"
        n = os.write(self._fd, line)
        if n != len(line):  # a short write to a regular file means the disk is full
            raise OSError(f"{self.path}: short write ({n} of {len(line)} bytes)")

    def sync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = -1

"""Open Sound Control 1.0 messages: a minimal encoder and decoder (no dependency).

OSC is what the pose stream speaks (docs/pose_stream.md): a message is an address pattern, a
type-tag string and big-endian arguments, each padded to a multiple of 4 bytes. Supported types:
``i`` int32, ``h`` int64, ``f`` float32, ``d`` float64, ``s`` string. (``h`` and ``d`` are the
OSC 1.0 "non-standard" types every common OSC library reads.)
"""

from __future__ import annotations

import struct

__all__ = ["decode_message", "encode_message"]

_FORMATS = {"i": ">i", "h": ">q", "f": ">f", "d": ">d"}


def _pad_string(s: str) -> bytes:
    b = s.encode("utf-8") + b"\0"
    return b + b"\0" * (-len(b) % 4)


def encode_message(address: str, types: str, *args) -> bytes:
    """One OSC message; ``types`` lists one tag per argument (e.g. "idfff")."""
    if not address.startswith("/"):
        raise ValueError(f"OSC address must start with '/', got {address!r}")
    if len(types) != len(args):
        raise ValueError(f"{len(types)} type tags for {len(args)} arguments")
    out = [_pad_string(address), _pad_string("," + types)]
    for tag, value in zip(types, args, strict=True):
        if tag == "s":
            out.append(_pad_string(str(value)))
        elif tag in _FORMATS:
            out.append(struct.pack(_FORMATS[tag], value))
        else:
            raise ValueError(f"unsupported OSC type tag {tag!r}")
    return b"".join(out)


def _read_string(data: bytes, pos: int) -> tuple[str, int]:
    end = data.index(b"\0", pos)
    return data[pos:end].decode("utf-8"), pos + ((end - pos) // 4 + 1) * 4


def decode_message(data: bytes) -> tuple[str, list]:
    """(address, arguments) of one OSC message; ValueError if malformed."""
    try:
        address, pos = _read_string(data, 0)
        tags, pos = _read_string(data, pos)
        if not tags.startswith(","):
            raise ValueError("type tags must start with ','")
        args = []
        for tag in tags[1:]:
            if tag == "s":
                s, pos = _read_string(data, pos)
                args.append(s)
            elif tag in _FORMATS:
                size = struct.calcsize(_FORMATS[tag])
                args.append(struct.unpack_from(_FORMATS[tag], data, pos)[0])
                pos += size
            else:
                raise ValueError(f"unsupported type tag {tag!r}")
    except (IndexError, struct.error, UnicodeDecodeError) as exc:
        raise ValueError(f"malformed OSC message ({exc})") from None
    if pos != len(data):
        raise ValueError(f"malformed OSC message ({len(data) - pos} trailing bytes)")
    return address, args

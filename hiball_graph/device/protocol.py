"""HBCP/1, the open controller protocol: packet layout, encoders, a resynchronizing decoder.

The controller (the CIB of thesis §2.2) sits between the PC, the head's six LEPDs and the LED
chain. Its vendor protocol is not public, so hiball-graph defines this one; the full
specification, with the reasons behind it, is docs/controller_protocol.md. This module is the
reference implementation: both the host driver (``device.controller``) and the simulated
controller use it, so the two cannot drift apart.

Every packet, in both directions, is little-endian::

    offset size field
    0      2    magic b"HB"
    2      1    protocol major version (1)
    3      1    packet type
    4      4    seq: host command number (host -> device) or device packet number
                (device -> host, +1 per packet, every type)
    8      2    payload length N (<= MAX_PAYLOAD)
    10     N    payload
    10+N   4    CRC-32 (IEEE 802.3, zlib.crc32) of bytes 0 .. 10+N-1

Units on the wire: LED current in 0.1 mA, integration time (the light phase t_on; each dark
phase is t_on / 2, thesis eq. 2.2) in microseconds, device time in microseconds since power-up,
photocurrents in ADC counts (0..65535).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np

__all__ = [
    "BURST_ENTRY_DTYPE",
    "FRAME_DTYPE",
    "HEADER_SIZE",
    "MAGIC",
    "MAX_PAYLOAD",
    "PROTOCOL_MAJOR",
    "PROTOCOL_MINOR",
    "DecodedPacket",
    "DeviceInfo",
    "PacketType",
    "Result",
    "Status",
    "StreamDecoder",
    "decode_hello_reply",
    "encode_packet",
]

MAGIC = b"HB"
PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 0
HEADER = struct.Struct("<2sBBIH")
HEADER_SIZE = HEADER.size  # 10
CRC_SIZE = 4
MAX_PAYLOAD = 4096
FULL_SCALE = 65535


class PacketType:
    """Packet types. Host -> device below 0x80, device -> host from 0x80."""

    HELLO = 0x01  # major u8, minor u8, reserved u16, host nonce u32
    LIGHT = 0x02  # led u16, current u16 (0.1 mA), on time u32 (us)
    SELECT = 0x03  # sensor mask u8, reserved u8
    READ = 0x04  # led u16, integration u16 (us), current u16 (0.1 mA), tag u32
    BURST = 0x05  # count u16, reserved u16, count x BURST_ENTRY_DTYPE
    ABORT = 0x06  # (empty): drop every queued reading
    STATUS = 0x07  # (empty)
    ACK = 0x80  # command seq u32, command type u8, result u8, reserved u16, value u32
    HELLO_REPLY = 0x81  # see DeviceInfo
    STATUS_REPLY = 0x82  # command seq u32, queued u32, frames u32, overruns u32, time u64
    FRAME = 0x90  # one DLD reading of one sensor, FRAME_DTYPE
    ERROR = 0x8F  # command seq u32 (0 if unknown), code u8, reserved u8 x 3


class Result:
    """ACK result codes."""

    OK = 0
    BAD_CRC = 1
    UNKNOWN_TYPE = 2
    BAD_ARGUMENT = 3
    QUEUE_FULL = 4
    VERSION = 5
    NOT_READY = 6


RESULT_NAMES = {
    Result.OK: "ok",
    Result.BAD_CRC: "bad CRC",
    Result.UNKNOWN_TYPE: "unknown packet type",
    Result.BAD_ARGUMENT: "bad argument",
    Result.QUEUE_FULL: "queue full",
    Result.VERSION: "unsupported protocol version",
    Result.NOT_READY: "no handshake yet",
}


class Status:
    """FRAME status bits (set by the controller; the host re-checks the raw currents itself)."""

    SATURATED = 0x01  # a phase of a current reached ADC full scale
    TOO_DARK = 0x02  # DLD signal sum below the controller's threshold on an axis
    NO_LED = 0x04  # the position-encoded counter ran past the end of the chain
    OVERRUN = 0x08  # the controller's output buffer overflowed before this frame
    CLAMPED = 0x10  # current or integration time clamped to the controller's limits


#: One burst entry (16 bytes): read LED ``led`` on the sensors of ``sensor_mask`` (bit k =
#: sensor k) ``repeat`` times back to back; frames carry ``tag`` and the repeat index.
BURST_ENTRY_DTYPE = np.dtype(
    [
        ("led", "<u2"),
        ("sensor_mask", "u1"),
        ("flags", "u1"),
        ("repeat", "<u2"),
        ("integration_us", "<u2"),
        ("current_ma10", "<u2"),
        ("reserved", "<u2"),
        ("tag", "<u4"),
    ]
)

#: FRAME payload (46 bytes): one DLD reading of one sensor. Phases are (x-, x+, y-, y+).
FRAME_DTYPE = np.dtype(
    [
        ("tag", "<u4"),
        ("repeat", "<u2"),
        ("led", "<u2"),
        ("sensor", "u1"),
        ("status", "u1"),
        ("integration_us", "<u2"),
        ("current_ma10", "<u2"),
        ("time_us", "<u8"),
        ("dark1", "<u2", (4,)),
        ("light", "<u2", (4,)),
        ("dark2", "<u2", (4,)),
    ]
)
FRAME_PACKET_SIZE = HEADER_SIZE + FRAME_DTYPE.itemsize + CRC_SIZE  # 60

_HELLO = struct.Struct("<BBHI")
_LIGHT = struct.Struct("<HHI")
_SELECT = struct.Struct("<BB")
_READ = struct.Struct("<HHHI")
_BURST_HEAD = struct.Struct("<HH")
_ACK = struct.Struct("<IBBHI")
_STATUS_REPLY = struct.Struct("<IIIIQ")
_ERROR = struct.Struct("<IB3x")
_HELLO_REPLY = struct.Struct("<IBBBBHHHHHHHHHHQ16s16s")


def encode_packet(ptype: int, seq: int, payload: bytes = b"") -> bytes:
    """One packet: header, payload, CRC-32."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    head = HEADER.pack(MAGIC, PROTOCOL_MAJOR, ptype, seq & 0xFFFFFFFF, len(payload))
    body = head + payload
    return body + struct.pack("<I", zlib.crc32(body))


def encode_hello(seq: int, nonce: int) -> bytes:
    return encode_packet(
        PacketType.HELLO, seq, _HELLO.pack(PROTOCOL_MAJOR, PROTOCOL_MINOR, 0, nonce)
    )


def encode_light(seq: int, led: int, current_ma10: int, on_us: int) -> bytes:
    return encode_packet(PacketType.LIGHT, seq, _LIGHT.pack(led, current_ma10, on_us))


def encode_select(seq: int, sensor_mask: int) -> bytes:
    return encode_packet(PacketType.SELECT, seq, _SELECT.pack(sensor_mask, 0))


def encode_read(seq: int, led: int, integration_us: int, current_ma10: int, tag: int) -> bytes:
    return encode_packet(PacketType.READ, seq, _READ.pack(led, integration_us, current_ma10, tag))


def encode_burst(seq: int, entries: np.ndarray) -> bytes:
    """A BURST command; ``entries`` is a BURST_ENTRY_DTYPE array (at most 255 entries)."""
    entries = np.ascontiguousarray(entries, dtype=BURST_ENTRY_DTYPE)
    return encode_packet(
        PacketType.BURST, seq, _BURST_HEAD.pack(len(entries), 0) + entries.tobytes()
    )


def decode_burst(payload: bytes) -> np.ndarray:
    """Entries of a BURST payload; ValueError if malformed."""
    if len(payload) < _BURST_HEAD.size:
        raise ValueError("burst payload too short")
    count, _ = _BURST_HEAD.unpack_from(payload)
    body = payload[_BURST_HEAD.size :]
    if len(body) != count * BURST_ENTRY_DTYPE.itemsize:
        raise ValueError(f"burst announces {count} entries but carries {len(body)} bytes")
    return np.frombuffer(body, dtype=BURST_ENTRY_DTYPE).copy()


def encode_ack(seq: int, cmd_seq: int, cmd_type: int, result: int, value: int = 0) -> bytes:
    return encode_packet(PacketType.ACK, seq, _ACK.pack(cmd_seq, cmd_type, result, 0, value))


def decode_ack(payload: bytes) -> tuple[int, int, int, int]:
    """(command seq, command type, result, value)."""
    cmd_seq, cmd_type, result, _, value = _ACK.unpack(payload)
    return cmd_seq, cmd_type, result, value


def encode_error(seq: int, cmd_seq: int, code: int) -> bytes:
    return encode_packet(PacketType.ERROR, seq, _ERROR.pack(cmd_seq, code))


def decode_error(payload: bytes) -> tuple[int, int]:
    return _ERROR.unpack(payload)


def encode_status_reply(
    seq: int, cmd_seq: int, queued: int, frames: int, overruns: int, time_us: int
) -> bytes:
    return encode_packet(
        PacketType.STATUS_REPLY,
        seq,
        _STATUS_REPLY.pack(cmd_seq, queued, frames & 0xFFFFFFFF, overruns, time_us),
    )


def decode_status_reply(payload: bytes) -> tuple[int, int, int, int, int]:
    """(command seq, queued readings, frames sent, overruns, device time us)."""
    return _STATUS_REPLY.unpack(payload)


@dataclass(frozen=True)
class DeviceInfo:
    """What the controller says about itself in its HELLO reply.

    Currents in mA, times in s (converted from the wire's 0.1 mA and us). ``n_leds`` is the
    chain length the controller counted at power-up (position encoding, thesis §2.3).
    ``cycle_overhead_s`` is the dead time of one DLD cycle beyond its three phases (2 t_on).
    """

    major: int
    minor: int
    n_sensors: int
    adc_bits: int
    n_leds: int
    max_burst: int
    nominal_current_ma: float
    max_current_ma: float
    min_current_ma: float
    nominal_integration_s: float
    min_integration_s: float
    max_integration_s: float
    cycle_overhead_s: float
    device_time_s: float
    serial: str
    firmware: str

    def cycle_s(self, integration_s: float) -> float:
        """Duration of one DLD cycle at light-phase integration time ``integration_s``."""
        return 2.0 * integration_s + self.cycle_overhead_s

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def encode_hello_reply(seq: int, cmd_seq: int, info: DeviceInfo) -> bytes:
    payload = _HELLO_REPLY.pack(
        cmd_seq,
        info.major,
        info.minor,
        info.n_sensors,
        info.adc_bits,
        info.n_leds,
        info.max_burst,
        round(info.nominal_current_ma * 10),
        round(info.max_current_ma * 10),
        round(info.min_current_ma * 10),
        round(info.nominal_integration_s * 1e6),
        round(info.min_integration_s * 1e6),
        round(info.max_integration_s * 1e6),
        round(info.cycle_overhead_s * 1e6),
        0,
        round(info.device_time_s * 1e6),
        info.serial.encode("ascii")[:16],
        info.firmware.encode("ascii")[:16],
    )
    return encode_packet(PacketType.HELLO_REPLY, seq, payload)


def decode_hello_reply(payload: bytes) -> tuple[int, DeviceInfo]:
    """(command seq, DeviceInfo) from a HELLO_REPLY payload; ValueError if malformed."""
    if len(payload) != _HELLO_REPLY.size:
        raise ValueError(f"HELLO reply of {len(payload)} bytes, expected {_HELLO_REPLY.size}")
    f = _HELLO_REPLY.unpack(payload)
    info = DeviceInfo(
        major=f[1],
        minor=f[2],
        n_sensors=f[3],
        adc_bits=f[4],
        n_leds=f[5],
        max_burst=f[6],
        nominal_current_ma=f[7] / 10,
        max_current_ma=f[8] / 10,
        min_current_ma=f[9] / 10,
        nominal_integration_s=f[10] / 1e6,
        min_integration_s=f[11] / 1e6,
        max_integration_s=f[12] / 1e6,
        cycle_overhead_s=f[13] / 1e6,
        device_time_s=f[15] / 1e6,
        serial=f[16].rstrip(b"\0").decode("ascii", "replace"),
        firmware=f[17].rstrip(b"\0").decode("ascii", "replace"),
    )
    return f[0], info


def encode_frames(first_seq: int, frames: np.ndarray) -> bytes:
    """FRAME packets for a FRAME_DTYPE array, seq = first_seq, first_seq + 1, ... (vectorized
    header and payload; one CRC per packet)."""
    n = len(frames)
    rec = np.empty(n, dtype=[("head", "V10"), ("payload", FRAME_DTYPE), ("crc", "<u4")])
    head = np.empty(
        n, dtype=[("magic", "S2"), ("ver", "u1"), ("type", "u1"), ("seq", "<u4"), ("len", "<u2")]
    )
    head["magic"] = MAGIC
    head["ver"] = PROTOCOL_MAJOR
    head["type"] = PacketType.FRAME
    head["seq"] = (np.arange(n, dtype=np.int64) + first_seq) & 0xFFFFFFFF
    head["len"] = FRAME_DTYPE.itemsize
    rec["head"] = head.view("V10")
    rec["payload"] = frames
    buf = bytearray(rec.tobytes())
    size = FRAME_PACKET_SIZE
    body = size - CRC_SIZE
    mv = memoryview(buf)
    crc = zlib.crc32
    pack = struct.pack_into
    for k in range(0, n * size, size):
        pack("<I", buf, k + body, crc(mv[k : k + body]))
    return bytes(buf)


@dataclass(frozen=True)
class DecodedPacket:
    """A packet that passed its CRC: type, seq, payload bytes."""

    ptype: int
    seq: int
    payload: bytes


class StreamDecoder:
    """Splits a byte stream into packets, resynchronizing after damage.

    ``feed(data)`` returns the complete packets found (in stream order). Bytes that do not start
    a valid packet (bad magic, version, length or CRC: a corrupted, truncated or spliced packet)
    are skipped one at a time until the next valid header; ``damaged`` counts such events (one
    per run of skipped bytes) and ``skipped_bytes`` their size. A packet never passes with a
    wrong CRC, so damage shows up downstream as a gap in the device's sequence numbers.
    ``flush()`` discards an incomplete tail (after a timeout) and reports it as damage.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.damaged = 0
        self.skipped_bytes = 0
        self._skipping = False

    def _skip(self, n: int) -> None:
        if not self._skipping:
            self.damaged += 1
            self._skipping = True
        self.skipped_bytes += n

    def feed(self, data: bytes) -> list[DecodedPacket]:
        buf = self._buf
        buf += data
        out: list[DecodedPacket] = []
        pos = 0
        n = len(buf)
        unpack = HEADER.unpack_from
        crc = zlib.crc32
        mv = memoryview(buf)
        try:
            while n - pos >= HEADER_SIZE:
                if buf[pos] != 0x48 or buf[pos + 1] != 0x42:  # b"HB"
                    nxt = buf.find(MAGIC, pos + 1)
                    step = (nxt if nxt >= 0 else n - 1) - pos
                    self._skip(step)
                    pos += step
                    continue
                _, ver, ptype, seq, length = unpack(buf, pos)
                if ver != PROTOCOL_MAJOR or length > MAX_PAYLOAD:
                    self._skip(1)
                    pos += 1
                    continue
                end = pos + HEADER_SIZE + length + CRC_SIZE
                if end > n:
                    break  # incomplete: wait for more bytes
                body_end = end - CRC_SIZE
                (want,) = struct.unpack_from("<I", buf, body_end)
                if crc(mv[pos:body_end]) != want:
                    self._skip(1)
                    pos += 1
                    continue
                out.append(DecodedPacket(ptype, seq, bytes(mv[pos + HEADER_SIZE : body_end])))
                self._skipping = False
                pos = end
        finally:
            mv.release()
        del buf[:pos]
        return out

    def flush(self) -> None:
        """Drop an incomplete tail (counted as damage)."""
        if self._buf:
            self._skip(len(self._buf))
            self._buf.clear()
        self._skipping = False

    @property
    def pending_bytes(self) -> int:
        return len(self._buf)


def frames_from_payloads(payloads: list[bytes]) -> np.ndarray:
    """FRAME_DTYPE array from FRAME payloads (ValueError if any has the wrong size)."""
    size = FRAME_DTYPE.itemsize
    for p in payloads:
        if len(p) != size:
            raise ValueError(f"FRAME payload of {len(p)} bytes, expected {size}")
    if not payloads:
        return np.zeros(0, dtype=FRAME_DTYPE)
    return np.frombuffer(b"".join(payloads), dtype=FRAME_DTYPE).copy()

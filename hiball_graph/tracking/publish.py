"""Pose sinks of the live loop: the OSC stream to applications, and a CSV file of the poses.

``OscPoseStream`` sends every pose as one OSC message in one UDP datagram (docs/pose_stream.md):

    /hiball/pose  ,idfffffffffffffi
        seq (int32: +1 per pose), t (float64, device time s),
        x y z (float32, m, W), qw qx qy qz (float32, world_from_head),
        sigma_x sigma_y sigma_z (float32, m, W axes), sigma_rx sigma_ry sigma_rz (float32, rad,
        head axes), flags (int32: 1 initializing, 2 first pose after a gap)
    /hiball/gap   ,ddsi  t_start, t_end (float64, s; NaN unknown), cause (string), lost (int32)

UDP is connectionless: a subscriber that is slow, absent or restarted never blocks or slows the
tracker (a send to nobody costs ~5 us); the datagram (~80 bytes) never fragments. Send errors
(e.g. "connection refused" echoed by the local stack) are counted, never raised.

``PoseCsv`` appends one line per pose to a CSV file (the columns of ``hiball track``'s
poses.csv plus seq and flags), line-buffered so that it holds everything up to a crash.
"""

from __future__ import annotations

import math
import socket
import struct
from pathlib import Path

import numpy as np

from hiball_graph.device.controller import Gap
from hiball_graph.osc import encode_message
from hiball_graph.tracking.common import PoseEstimate

__all__ = [
    "GAP_ADDRESS",
    "POSE_ADDRESS",
    "OscPoseStream",
    "PoseCsv",
    "StatusLine",
    "parse_endpoint",
    "quaternion",
]

POSE_ADDRESS = "/hiball/pose"
POSE_TYPES = "id" + "f" * 13 + "i"
GAP_ADDRESS = "/hiball/gap"
GAP_TYPES = "ddsi"


def parse_endpoint(text: str, default_port: int = 9000) -> tuple[str, int]:
    """'HOST:PORT', 'HOST' or ':PORT' -> (host, port); ValueError if malformed."""
    host, _, port = text.rpartition(":") if ":" in text else (text, "", "")
    host = host or "127.0.0.1"
    try:
        p = int(port) if port else default_port
    except ValueError:
        raise ValueError(f"--osc {text!r}: expected HOST:PORT") from None
    if not 0 < p < 65536:
        raise ValueError(f"--osc {text!r}: port must be 1..65535")
    return host, p


def quaternion(R) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z), w >= 0, of one rotation matrix (scalar Shepperd; the
    vectorized ``geometry.quat_from_rotation`` costs ~100 us on a single matrix)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = R.tolist()
    tr = m00 + m11 + m22
    if tr >= max(m00, m11, m22):
        s = 2.0 * math.sqrt(max(1.0 + tr, 1e-300))
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 1e-300))
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 >= m22:
        s = 2.0 * math.sqrt(max(1.0 - m00 + m11 - m22, 1e-300))
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 - m00 - m11 + m22, 1e-300))
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    n = math.sqrt(sum(c * c for c in q))
    sign = 1.0 if q[0] >= 0 else -1.0
    return tuple(sign * c / n for c in q)


_POSE_BODY = struct.Struct(">id" + "f" * 13 + "i")  # the arguments of POSE_TYPES, big-endian
_POSE_HEAD = encode_message(POSE_ADDRESS, POSE_TYPES, 0, 0.0, *([0.0] * 13), 0)[: -_POSE_BODY.size]


def pose_message(seq: int, e: PoseEstimate, flags: int) -> bytes:
    """The /hiball/pose message of one estimate: the constant address and type tags, then the
    arguments packed in one call (the same bytes as ``osc.encode_message``, ~4x faster)."""
    q = quaternion(e.R)
    p, sp, sr = e.p, e.sigma_p, e.sigma_r
    return _POSE_HEAD + _POSE_BODY.pack(
        seq & 0x7FFFFFFF,
        float(e.t),
        float(p[0]),
        float(p[1]),
        float(p[2]),
        *q,
        float(sp[0]),
        float(sp[1]),
        float(sp[2]),
        float(sr[0]),
        float(sr[1]),
        float(sr[2]),
        int(flags),
    )


class OscPoseStream:
    """Poses and gaps as OSC over UDP to ``(host, port)`` (module docstring)."""

    network = True  # the live loop publishes here first and takes the latency after it

    def __init__(self, host: str, port: int) -> None:
        self.address = (host, port)
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sent = 0
        self.errors = 0

    def _send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.address)
            self.sent += 1
        except OSError:
            self.errors += 1

    def pose(self, seq: int, estimate: PoseEstimate, flags: int) -> None:
        self._send(pose_message(seq, estimate, flags))

    def gap(self, gap: Gap) -> None:
        self._send(
            encode_message(
                GAP_ADDRESS,
                GAP_TYPES,
                float(gap.t_start_s),
                float(gap.t_end_s),
                gap.cause,
                int(gap.lost),
            )
        )

    def close(self) -> None:
        self.sock.close()


class PoseCsv:
    """poses.csv written as the poses come (module docstring)."""

    COLUMNS = (
        "seq,t,x,y,z,qw,qx,qy,qz,sigma_x_m,sigma_y_m,sigma_z_m,sigma_rx_rad,sigma_ry_rad,"
        "sigma_rz_rad,status,flags"
    )

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.fh = open(self.path, "w", buffering=1, encoding="utf-8")
        self.fh.write(self.COLUMNS + "\n")

    def pose(self, seq: int, e: PoseEstimate, flags: int) -> None:
        q = quaternion(e.R)
        vals = [e.t, *e.p, *q, *e.sigma_p, *e.sigma_r]
        self.fh.write(f"{seq}," + ",".join(repr(float(v)) for v in vals) + f",{e.status},{flags}\n")

    def gap(self, gap: Gap) -> None:
        pass

    def close(self) -> None:
        self.fh.close()


class StatusLine:
    """One line a second on a text stream (stderr): device time, position, 1-sigma, poses/s and
    gaps, so a live run can be watched in a terminal."""

    def __init__(self, stream, period_s: float = 1.0) -> None:
        import time

        self.stream = stream
        self.period = period_s
        self._clock = time.perf_counter
        self._next = self._clock() + period_s
        self._since = None  # time of the last line (rate over the poses since)
        self._poses = 0
        self._gaps = 0
        self._last: PoseEstimate | None = None

    def pose(self, seq: int, e: PoseEstimate, flags: int) -> None:
        self._poses += 1
        self._last = e
        now = self._clock()
        if self._since is None:
            self._since = now
        if now >= self._next:
            p = e.p
            rate = self._poses / (now - self._since) if now > self._since else 0.0
            print(
                f"t {e.t:8.2f} s  head at ({p[0]:+.4f}, {p[1]:+.4f}, {p[2]:+.4f}) m  "
                f"sigma {1e3 * float(np.linalg.norm(e.sigma_p)):.2f} mm  {rate:5.0f} poses/s  "
                f"{self._gaps} gaps  [{e.status}]",
                file=self.stream,
                flush=True,
            )
            self._next = now + self.period
            self._since = now
            self._poses = 0

    def gap(self, gap: Gap) -> None:
        self._gaps += 1

    def close(self) -> None:
        pass

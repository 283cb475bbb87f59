"""Host side of HBCP/1: handshake, commands, and a stream of checked frames with every fault
reported (docs/controller_protocol.md).

``Controller`` runs over any ``Transport``. It submits readings (``submit``: BURST commands,
pipelined, each reading request with a tag) and ``poll`` returns what arrived: the good frames
in device order, the requests that finished (complete, or with frames missing and why), and
``Gap`` records for everything that went wrong on the way. Nothing is dropped silently:

- corrupted or truncated packets fail their CRC; the decoder resynchronizes and the device
  sequence number shows how many packets were lost ("corrupt" if damage was seen, else "lost");
- out-of-order packets wait in a small reorder buffer (``reorder_window`` packets or
  ``reorder_wait_s``) and are delivered in order; a packet older than the ones delivered is a
  duplicate ("duplicate", nothing lost, the copy is discarded) or arrived after its gap was
  declared ("late", discarded: its reading was already reported missing, so keeping it would
  duplicate a record that the caller may have retried);
- a request whose frames stop coming while the device has moved on to later requests (the
  device executes requests in order) finishes with the count of frames missing;
- no packet for ``timeout_s`` while readings are pending: "timeout" (the device queue is
  aborted, pending requests finish incomplete);
- the transport disconnects (unplug, power loss): "disconnected"; the controller reopens the
  transport (up to ``reconnect_s``), repeats the handshake and continues. A controller that lost
  power restarts its clock: device times are made continuous across the outage by an offset
  (the host time elapsed is added), so sighting times never go backwards.

Device times (``Frames.time_s``) are in seconds on this continuous device timeline; host times
(``arrival_s``, ``Gap.host_time_s``) are ``time.perf_counter`` seconds.
"""

from __future__ import annotations

import struct
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from hiball_graph.device import protocol as P
from hiball_graph.device.transport import (
    Transport,
    TransportDisconnected,
    TransportError,
    TransportTimeout,
)

__all__ = [
    "Controller",
    "ControllerError",
    "DeviceLost",
    "Exposure",
    "Frames",
    "Gap",
    "PollResult",
    "RequestResult",
]

_READ_SIZE = 1 << 14
_frame_time_us = struct.Struct("<Q").unpack_from  # FRAME payload offset 14: time_us
_HALF = 1 << 31


class ControllerError(RuntimeError):
    """The controller refused or cannot be talked to (handshake failure, protocol version)."""


class DeviceLost(ControllerError):
    """The device disconnected and did not come back within the reconnect time."""


@dataclass(frozen=True)
class Exposure:
    """LED current (mA) and light-phase integration time (s) of a reading."""

    current_ma: float
    integration_s: float

    def __post_init__(self) -> None:
        if not (self.current_ma >= 0 and self.integration_s > 0):
            raise ValueError(f"bad exposure {self}")

    @property
    def wire(self) -> tuple[int, int]:
        """(current in 0.1 mA, integration in us) as sent."""
        return round(self.current_ma * 10), round(self.integration_s * 1e6)


@dataclass(frozen=True)
class Gap:
    """Readings missing from the output (or a discarded copy, ``lost`` = 0), with the cause.

    t_start_s / t_end_s: device times (s) of the last good frame before and the first good
    frame after, NaN when unknown; host_time_s when it was detected; lost: frames missing;
    tags: the requests affected (when known); detail: free text; led, view: the reading's, when
    the gap is one reading (-1 otherwise).
    """

    cause: str
    t_start_s: float
    t_end_s: float
    host_time_s: float
    lost: int
    tags: tuple[int, ...] = ()
    detail: str = ""
    led: int = -1
    view: int = -1


@dataclass(frozen=True)
class Frames:
    """Good frames in device order: data (FRAME_DTYPE), seq (N,) device packet numbers,
    time_s (N,) device time on the continuous timeline, arrival_s (N,) host time read."""

    data: np.ndarray
    seq: np.ndarray
    time_s: np.ndarray
    arrival_s: np.ndarray

    def __len__(self) -> int:
        return len(self.data)

    @staticmethod
    def empty() -> Frames:
        z = np.zeros(0)
        return Frames(np.zeros(0, dtype=P.FRAME_DTYPE), np.zeros(0, np.uint32), z, z.copy())


@dataclass(frozen=True)
class RequestResult:
    """A finished request: its entry, the frames received for it (ordered by repeat then
    sensor), frames missing and why (cause empty if complete)."""

    tag: int
    entry: np.void
    frames: Frames
    missing: int
    cause: str = ""

    @property
    def complete(self) -> bool:
        return self.missing == 0


@dataclass
class PollResult:
    frames: Frames
    done: list[RequestResult] = field(default_factory=list)
    gaps: list[Gap] = field(default_factory=list)


@dataclass
class _Pending:
    entry: np.void
    expected: int
    keep: bool
    parts: list = field(default_factory=list)
    received: int = 0


def _popcount(mask: int) -> int:
    return bin(int(mask)).count("1")


class Controller:
    """An HBCP/1 session over a transport (module docstring)."""

    def __init__(
        self,
        transport: Transport,
        timeout_s: float = 0.5,
        reconnect_s: float = 10.0,
        reorder_window: int = 64,
        reorder_wait_s: float = 0.02,
        clock=time.perf_counter,
    ) -> None:
        self.transport = transport
        self.timeout_s = timeout_s
        self.reconnect_s = reconnect_s
        self.reorder_window = reorder_window
        self.reorder_wait_s = reorder_wait_s
        self.clock = clock
        self.info: P.DeviceInfo | None = None
        self.counters = {
            "frames": 0,
            "duplicates": 0,
            "reordered": 0,
            "late": 0,
            "lost": 0,
            "damaged": 0,
            "timeouts": 0,
            "disconnects": 0,
            "unknown_tag": 0,
        }
        self._cmd_seq = 0
        self._tag = 0
        self._decoder = P.StreamDecoder()
        self._damage_seen = 0
        self._expected: int | None = None
        self._held: dict[int, tuple[P.DecodedPacket, float]] = {}
        self._recent: deque[int] = deque(maxlen=8192)
        self._recent_set: set[int] = set()
        self._pending: dict[int, _Pending] = {}
        self._order: deque[int] = deque()
        self._last_packet_host = clock()
        self._time_offset_s = 0.0
        self._last_time_s = float("nan")
        self._last_dev_s = 0.0
        self._out_frames: list[tuple[P.DecodedPacket, float]] = []
        self._gaps: list[Gap] = []
        self._done: list[RequestResult] = []
        self._unacked: dict[int, tuple[int, tuple[int, ...]]] = {}
        self._open_gaps: list[tuple[int, int]] = []  # (index in _gaps, frame index after it)
        self._loss_cause = "lost"

    # -- session -----------------------------------------------------------------------------
    def connect(self, attempts: int = 3) -> P.DeviceInfo:
        """Handshake: ABORT whatever a previous session left queued, HELLO, wait for the reply
        (``timeout_s`` per attempt). Checks the protocol major version."""
        last = "no reply"
        for _ in range(attempts):
            self._decoder = P.StreamDecoder()
            self._expected = None
            self._held.clear()
            try:
                self._send(P.encode_packet(P.PacketType.ABORT, self._next_cmd()))
                nonce = self._cmd_seq * 7919 & 0xFFFFFFFF
                hello_seq = self._next_cmd()
                self._send(P.encode_hello(hello_seq, nonce))
                deadline = self.clock() + self.timeout_s
                while self.clock() < deadline:
                    try:
                        data = self.transport.read(_READ_SIZE, max(deadline - self.clock(), 1e-3))
                    except TransportTimeout:
                        break
                    for pkt in self._decoder.feed(data):
                        if pkt.ptype == P.PacketType.ACK:
                            cmd, _ctype, result, _ = P.decode_ack(pkt.payload)
                            if cmd == hello_seq and result != P.Result.OK:
                                raise ControllerError(
                                    f"{self.transport.description}: HELLO refused: "
                                    f"{P.RESULT_NAMES.get(result, result)}"
                                )
                        if pkt.ptype != P.PacketType.HELLO_REPLY:
                            continue  # leftovers of an earlier session
                        cmd, info = P.decode_hello_reply(pkt.payload)
                        if cmd != hello_seq:
                            continue
                        if info.major != P.PROTOCOL_MAJOR:
                            raise ControllerError(
                                f"{self.transport.description} speaks HBCP/{info.major}, "
                                f"this host HBCP/{P.PROTOCOL_MAJOR}"
                            )
                        self._expected = (pkt.seq + 1) & 0xFFFFFFFF
                        self._recent.clear()
                        self._recent_set.clear()
                        self.info = info
                        self._last_packet_host = self.clock()
                        self._damage_seen = self._decoder.damaged
                        return info
            except TransportDisconnected:
                raise
            except TransportError as exc:
                last = str(exc)
        raise ControllerError(f"{self.transport.description}: handshake failed ({last})")

    def close(self) -> None:
        try:
            self._send(P.encode_packet(P.PacketType.ABORT, self._next_cmd()))
        except TransportError:
            pass
        self.transport.close()

    def _next_cmd(self) -> int:
        self._cmd_seq = (self._cmd_seq + 1) & 0xFFFFFFFF
        return self._cmd_seq

    def _send(self, data: bytes) -> None:
        self.transport.write(data, self.timeout_s)

    # -- commands ------------------------------------------------------------------------------
    def light(self, led: int, current_ma: float, on_s: float) -> None:
        """Light one LED (chain position ``led``) for ``on_s`` seconds (to find it on the ceiling)."""
        self._command(
            P.encode_light(self._next_cmd(), led, round(current_ma * 10), round(on_s * 1e6))
        )

    def select_sensors(self, mask: int) -> None:
        """Sensors used by READ (bit k = sensor k)."""
        self._command(P.encode_select(self._next_cmd(), mask))

    def _command(self, packet: bytes) -> None:
        cmd = self._cmd_seq
        self._unacked[cmd] = (packet[3], ())
        self._send(packet)
        deadline = self.clock() + self.timeout_s
        while cmd in self._unacked and self.clock() < deadline:
            self.poll(min(0.01, max(deadline - self.clock(), 1e-3)))
        if cmd in self._unacked:
            del self._unacked[cmd]
            raise ControllerError(f"{self.transport.description}: no ACK for command {cmd}")

    def new_entries(self, n: int) -> np.ndarray:
        """A zeroed BURST_ENTRY_DTYPE array of n entries to fill (tags are set by submit)."""
        return np.zeros(n, dtype=P.BURST_ENTRY_DTYPE)

    def submit(self, entries: np.ndarray, keep_frames: bool = False) -> np.ndarray:
        """Queue reading requests (BURST commands of at most ``info.max_burst`` entries); sets
        and returns their tags. With ``keep_frames`` a request's frames are also collected into
        its ``RequestResult`` (static capture); otherwise they only stream out of ``poll``."""
        if self.info is None:
            raise ControllerError("submit before connect")
        entries = np.array(entries, dtype=P.BURST_ENTRY_DTYPE, copy=True)
        tags = np.arange(self._tag + 1, self._tag + 1 + len(entries), dtype=np.int64)
        self._tag += len(entries)
        entries["tag"] = tags
        step = max(1, min(self.info.max_burst, 255))
        for a in range(0, len(entries), step):
            chunk = entries[a : a + step]
            cmd = self._next_cmd()
            for e in chunk:
                tag = int(e["tag"])
                self._pending[tag] = _Pending(
                    e, int(e["repeat"]) * _popcount(e["sensor_mask"]), keep_frames
                )
                self._order.append(tag)
            self._unacked[cmd] = (P.PacketType.BURST, tuple(int(t) for t in chunk["tag"]))
            try:
                self._send(P.encode_burst(cmd, chunk))
            except TransportDisconnected:
                self._on_disconnect()
                break
            except TransportTimeout:
                self._fail_pending("timeout", "write timed out")
                break
        if not self._pending:
            self._last_packet_host = self.clock()
        return tags

    @property
    def pending(self) -> int:
        """Requests not finished yet."""
        return len(self._pending)

    def abort(self) -> None:
        """Drop the device's queue; pending requests finish incomplete ("aborted")."""
        try:
            self._send(P.encode_packet(P.PacketType.ABORT, self._next_cmd()))
        except TransportError:
            pass
        self._fail_pending("aborted", "aborted by the host")

    # -- receiving -----------------------------------------------------------------------------
    def poll(self, timeout_s: float) -> PollResult:
        """Read what is available (waiting up to ``timeout_s`` for the first bytes) and return
        frames, finished requests and gaps (module docstring)."""
        now = self.clock()
        try:
            data = self.transport.read(_READ_SIZE, timeout_s)
            self._ingest(data, self.clock())
        except TransportTimeout:
            pass
        except TransportDisconnected:
            self._on_disconnect()
        now = self.clock()
        self._check_reorder(now, force=False)
        if self._pending and now - self._last_packet_host > self.timeout_s:
            self.counters["timeouts"] += 1
            self._decoder.flush()
            self._check_reorder(now, force=True)
            try:
                self._send(P.encode_packet(P.PacketType.ABORT, self._next_cmd()))
            except TransportError:
                pass
            self._fail_pending("timeout", f"no data for {now - self._last_packet_host:.3f} s")
            self._last_packet_host = now
        return self._collect()

    def _ingest(self, data: bytes, arrival: float) -> None:
        packets = self._decoder.feed(data)
        if packets:
            self._last_packet_host = arrival
        for pkt in packets:
            self._sequence(pkt, arrival)
        self._check_reorder(arrival, force=False)

    def _sequence(self, pkt: P.DecodedPacket, arrival: float) -> None:
        exp = self._expected
        if exp is None:
            return  # no session yet
        d = (pkt.seq - exp) & 0xFFFFFFFF
        if d == 0:
            self._accept(pkt, arrival)
            nxt = self._expected
            if nxt in self._held:
                self.counters["reordered"] += 1
                self._gap("reordered", 0, detail=f"packet {pkt.seq} arrived after later ones")
            while nxt in self._held:
                held, t = self._held.pop(nxt)
                self._accept(held, t)
                nxt = self._expected
        elif d < _HALF:
            if pkt.seq in self._held:
                self.counters["duplicates"] += 1
                self._gap("duplicate", 0, detail=f"packet {pkt.seq} received twice")
            else:
                self._held[pkt.seq] = (pkt, arrival)
        else:
            if pkt.seq in self._recent_set:
                self.counters["duplicates"] += 1
                self._gap("duplicate", 0, detail=f"packet {pkt.seq} received twice")
            else:
                self.counters["late"] += 1
                self._gap("late", 0, detail=f"packet {pkt.seq} arrived after its gap")

    def _check_reorder(self, now: float, force: bool) -> None:
        while self._held:
            oldest = min(self._held.values(), key=lambda x: x[1])[1]
            if not (
                force or len(self._held) > self.reorder_window or now - oldest > self.reorder_wait_s
            ):
                return
            exp = self._expected
            first = min(self._held, key=lambda s: (s - exp) & 0xFFFFFFFF)
            lost = (first - exp) & 0xFFFFFFFF
            damaged = self._decoder.damaged > self._damage_seen
            self._damage_seen = self._decoder.damaged
            self.counters["lost"] += lost
            self._loss_cause = "corrupt" if damaged else "lost"
            self._gap(
                self._loss_cause,
                lost,
                detail=f"device packets {exp}..{(first - 1) & 0xFFFFFFFF} missing",
            )
            self._expected = first
            while self._expected in self._held:
                held, t = self._held.pop(self._expected)
                self._accept(held, t)

    def _accept(self, pkt: P.DecodedPacket, arrival: float) -> None:
        self._expected = (pkt.seq + 1) & 0xFFFFFFFF
        if len(self._recent) == self._recent.maxlen:
            self._recent_set.discard(self._recent[0])
        self._recent.append(pkt.seq)
        self._recent_set.add(pkt.seq)
        t = pkt.ptype
        if t == P.PacketType.FRAME:
            self._out_frames.append((pkt, arrival))
            if len(pkt.payload) == P.FRAME_DTYPE.itemsize:
                self._last_time_s = _frame_time_us(pkt.payload, 14)[0] * 1e-6 + self._time_offset_s
        elif t == P.PacketType.ACK:
            cmd, _ctype, result, _value = P.decode_ack(pkt.payload)
            sent = self._unacked.pop(cmd, None)
            if sent is not None and result != P.Result.OK:
                tags = sent[1]
                for tag in tags:
                    self._finish(tag, "refused", f"controller: {P.RESULT_NAMES.get(result)}")
        elif t == P.PacketType.ERROR:
            cmd, code = P.decode_error(pkt.payload)
            sent = self._unacked.pop(cmd, None)
            for tag in sent[1] if sent else ():
                self._finish(tag, "refused", f"controller error {P.RESULT_NAMES.get(code, code)}")
            if sent is None:
                self._gap("refused", 0, detail=f"controller error {code} for command {cmd}")

    def _finish(self, tag: int, cause: str, detail: str = "", report: bool = True) -> int:
        """Close a request; returns its missing frames."""
        p = self._pending.pop(tag, None)
        if p is None:
            return 0
        missing = p.expected - p.received
        frames = self._frames_of(p.parts) if p.keep else Frames.empty()
        self._done.append(RequestResult(tag, p.entry, frames, missing, cause if missing else ""))
        # Losses seen in the packet sequence were reported there; the others are reported here.
        if report and missing and cause not in ("lost", "corrupt"):
            self._gap(cause, missing, (tag,), detail)
        return missing

    def _fail_pending(self, cause: str, detail: str, report: bool = True) -> tuple[list, int]:
        """Close every pending request, with one gap record for all of them (unless
        ``report`` is False); returns (their tags, frames missing)."""
        self._flush_frames()
        tags = list(self._order)
        missing = sum(self._finish(tag, cause, detail, report=False) for tag in tags)
        self._order.clear()
        if missing and report:
            self._gap(cause, missing, tuple(tags), f"{detail}; {len(tags)} requests cut short")
        return tags, missing

    def _on_disconnect(self) -> None:
        """Transport gone: report, reopen, handshake again, keep the timeline continuous."""
        self.counters["disconnects"] += 1
        t_lost = self.clock()
        self._flush_frames()
        tags, missing = self._fail_pending("disconnected", "device disconnected", report=False)
        last_s = self._last_time_s
        try:
            self.transport.reopen(self.reconnect_s)
            info = self.connect()
        except (TransportError, ControllerError) as exc:
            raise DeviceLost(f"{self.transport.description}: lost ({exc})") from exc
        outage = self.clock() - t_lost
        base = last_s if np.isfinite(last_s) else 0.0
        # New device clock restarts: continue the timeline after the outage.
        self._time_offset_s = base + outage - info.device_time_s
        self._last_dev_s = info.device_time_s
        self._gap(
            "disconnected",
            missing,
            tuple(tags),
            f"device away for {outage:.3f} s, reconnected ({self.transport.description}); "
            f"{len(tags)} requests cut short",
            t_start=last_s,
            t_end=base + outage,
        )
        self._last_packet_host = self.clock()

    def _gap(
        self,
        cause: str,
        lost: int,
        tags: tuple[int, ...] = (),
        detail: str = "",
        t_start: float | None = None,
        t_end: float | None = None,
    ) -> None:
        """Record a gap; without ``t_end`` it gets the time of the next good frame."""
        gap = Gap(
            cause,
            self._last_time_s if t_start is None else t_start,
            float("nan") if t_end is None else t_end,
            self.clock(),
            int(lost),
            tuple(int(t) for t in tags),
            detail,
        )
        if t_end is None and lost > 0:
            self._open_gaps.append((len(self._gaps), len(self._out_frames)))
        self._gaps.append(gap)

    def _frames_of(self, parts: list) -> Frames:
        if not parts:
            return Frames.empty()
        return Frames(
            np.concatenate([p.data for p in parts]),
            np.concatenate([p.seq for p in parts]),
            np.concatenate([p.time_s for p in parts]),
            np.concatenate([p.arrival_s for p in parts]),
        )

    def _flush_frames(self) -> Frames:
        """Turn accepted FRAME packets into ``Frames`` and credit them to their requests."""
        if not self._out_frames:
            return Frames.empty()
        pkts = self._out_frames
        self._out_frames = []
        data = P.frames_from_payloads([p.payload for p, _ in pkts])
        seq = np.array([p.seq for p, _ in pkts], dtype=np.uint32)
        arrival = np.array([a for _, a in pkts])
        dev_s = data["time_us"] * 1e-6
        time_s = dev_s + self._time_offset_s
        frames = Frames(data, seq, time_s, arrival)
        self.counters["frames"] += len(data)
        # credit to requests; a frame of a later request closes the earlier ones
        tags = data["tag"].tolist()
        keep = None
        n = len(tags)
        b = 0
        while b < n:
            a = b
            tag = tags[a]
            b = a + 1
            while b < n and tags[b] == tag:
                b += 1
            p = self._pending.get(tag)
            if p is None:  # its request already finished (aborted, timed out): not passed on
                if keep is None:
                    keep = np.ones(n, dtype=bool)
                keep[a:b] = False
                self.counters["unknown_tag"] += b - a
                self._gap("late", 0, (tag,), f"{b - a} frames of a finished request discarded")
                continue
            while self._order and self._order[0] != tag:
                earlier = self._order.popleft()
                self._finish(earlier, self._loss_cause, "device moved on to later requests")
            p.received += b - a
            if p.keep:
                p.parts.append(Frames(data[a:b], seq[a:b], time_s[a:b], arrival[a:b]))
            if p.received >= p.expected:
                if self._order and self._order[0] == tag:
                    self._order.popleft()
                self._finish(tag, "")
        if len(time_s):
            self._last_time_s = float(time_s[-1])
            still_open = []
            for gi, fi in self._open_gaps:
                if fi < len(time_s):
                    self._gaps[gi] = replace(self._gaps[gi], t_end_s=float(time_s[fi]))
                else:
                    still_open.append((gi, 0))
            self._open_gaps = still_open
        if keep is not None:
            frames = Frames(data[keep], seq[keep], time_s[keep], arrival[keep])
        return frames

    def _collect(self) -> PollResult:
        frames = self._flush_frames()
        # Gaps still waiting for their end time stay until a frame arrives (or 1 s passes).
        now = self.clock()
        hold = {gi for gi, _ in self._open_gaps if now - self._gaps[gi].host_time_s < 1.0}
        ready = [g for i, g in enumerate(self._gaps) if i not in hold]
        kept = [g for i, g in enumerate(self._gaps) if i in hold]
        remap = {gi: k for k, gi in enumerate(sorted(hold))}
        self._open_gaps = [(remap[gi], fi) for gi, fi in self._open_gaps if gi in hold]
        out = PollResult(frames, self._done, ready)
        self._done, self._gaps = [], kept
        return out

    def drain(self) -> PollResult:
        """Everything still held: reorder buffer, open gaps (with unknown end times)."""
        self._check_reorder(self.clock(), force=True)
        frames = self._flush_frames()
        out = PollResult(frames, self._done, self._gaps)
        self._done, self._gaps, self._open_gaps = [], [], []
        return out

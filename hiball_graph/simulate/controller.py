"""The simulated controller's firmware: HBCP/1 commands in, timed DLD readings and replies out.

It speaks the protocol of ``hiball_graph.device.protocol`` (the same encoder and decoder as the
host) and takes its readings from a world (``simulate.device_world``). One DLD cycle takes
2 t_on + overhead of device time (dark1 t_on/2, light t_on, dark2 t_on/2; thesis eq. 2.2); a
cycle reads every sensor of its mask at once and yields one FRAME per sensor, time-stamped at
the middle of the light phase.

Clocks: with ``realtime`` the device time is the host's ``perf_counter`` since power-on and a
frame becomes readable only once its cycle has ended (a live device at 2,000 readings/s);
otherwise the time is virtual and advances by each cycle as the host reads (tests and captures
run as fast as the CPU allows). The world's own clock never restarts; the device clock restarts
at every power-on (after an unplug), as a real controller's would.

The output FIFO holds ``fifo_frames`` frames; a realtime device whose host does not read fast
enough drops frames (their sequence numbers are used up) and flags the next one OVERRUN.
Faults (``simulate.faults``) are applied to the outgoing packets.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

from hiball_graph.device import protocol as P
from hiball_graph.simulate.device_world import Readout
from hiball_graph.simulate.faults import FaultPlan

__all__ = ["SimController", "default_info"]


def default_info(n_leds: int, serial: str) -> P.DeviceInfo:
    """The simulated controller's fixed properties (device time filled in at HELLO)."""
    return P.DeviceInfo(
        major=P.PROTOCOL_MAJOR,
        minor=P.PROTOCOL_MINOR,
        n_sensors=6,
        adc_bits=16,
        n_leds=n_leds,
        max_burst=255,
        nominal_current_ma=100.0,
        max_current_ma=400.0,
        min_current_ma=5.0,
        nominal_integration_s=200e-6,
        min_integration_s=50e-6,
        max_integration_s=1600e-6,
        cycle_overhead_s=100e-6,
        device_time_s=0.0,
        serial=serial,
        firmware="hiball-sim 1.0",
    )


class SimController:
    """Firmware state machine (module docstring)."""

    def __init__(
        self,
        world,
        serial: str = "SIM-0",
        realtime: bool = False,
        faults: FaultPlan | None = None,
        fifo_frames: int = 4096,
        queue_limit: int = 1 << 22,  # frames
        fault_seed: int = 0,
        clock=time.perf_counter,
    ) -> None:
        self.world = world
        self.realtime = realtime
        self.clock = clock
        self.info = default_info(world.layout.n_leds, serial)
        self.faults = list((faults or FaultPlan()).faults)
        self._fault_rng = np.random.default_rng(fault_seed)
        self.fifo_bytes = fifo_frames * P.FRAME_PACKET_SIZE
        self.queue_limit = queue_limit
        self.dark_threshold = 1000.0
        self._t0 = clock()
        self._phys_virtual_us = 0.0  # world time in virtual mode (never restarts)
        self.stall_until = 0.0
        self.emitted = 0  # packets sent since the simulation began (fault positions)
        self.unplug_request: float | None = None
        self.stats = {"frames": 0, "overruns": 0, "power_ons": 0, "faults": []}
        self.power_on()

    # -- power / clocks ----------------------------------------------------------------------
    def power_on(self, off_s: float = 0.0) -> None:
        """Fresh power-up after ``off_s`` seconds without power: empty queue and FIFO, sequence
        0, device clock 0. The world's time goes on (in virtual mode it moves on by ``off_s``:
        the head kept moving while the controller was off)."""
        if not self.realtime and hasattr(self, "_epoch_phys_us"):
            self._phys_virtual_us = self._epoch_phys_us + self._vnow_us + off_s * 1e6
        self._decoder = P.StreamDecoder()
        self._seq = 0
        self._sched: deque[list] = deque()  # [due us (n,), frames (n,), next index]
        self._queued = 0
        self._fifo = bytearray()
        self._held: bytes | None = None
        self._overrun = False
        self._mask = 1
        self._ready = False
        self._uid = 0
        if self.realtime:
            self._epoch_host = self.clock()
        self._epoch_phys_us = self._phys_now_us()
        self._vnow_us = 0.0
        self._busy_until_us = 0.0
        self.stats["power_ons"] += 1

    def _phys_now_us(self) -> float:
        if self.realtime:
            return (self.clock() - self._t0) * 1e6
        return self._phys_virtual_us

    def device_now_us(self) -> float:
        if self.realtime:
            return (self.clock() - self._epoch_host) * 1e6
        return self._vnow_us

    # -- host -> device ------------------------------------------------------------------------
    def receive(self, data: bytes) -> None:
        """Bytes written by the host to the OUT endpoint."""
        for pkt in self._decoder.feed(bytes(data)):
            self._command(pkt)

    def _reply(self, packet_fn, *args) -> None:
        self._emit_packet(packet_fn(self._seq, *args))
        self._seq = (self._seq + 1) & 0xFFFFFFFF

    def _ack(self, pkt: P.DecodedPacket, result: int, value: int = 0) -> None:
        self._reply(P.encode_ack, pkt.seq, pkt.ptype, result, value)

    def _command(self, pkt: P.DecodedPacket) -> None:
        T = P.PacketType
        if pkt.ptype == T.HELLO:
            major = pkt.payload[0] if pkt.payload else 0
            if major != P.PROTOCOL_MAJOR:
                self._ack(pkt, P.Result.VERSION)
                return
            self._ready = True
            info = P.DeviceInfo(
                **{**self.info.__dict__, "device_time_s": self.device_now_us() * 1e-6}
            )
            self._reply(P.encode_hello_reply, pkt.seq, info)
            return
        if pkt.ptype == T.ABORT:
            cancelled = self._queued
            self._sched.clear()
            self._queued = 0
            self._busy_until_us = self.device_now_us()
            self._ack(pkt, P.Result.OK, cancelled)
            return
        if not self._ready:
            self._ack(pkt, P.Result.NOT_READY)
            return
        if pkt.ptype == T.STATUS:
            self._reply(
                P.encode_status_reply,
                pkt.seq,
                self._queued,
                self.stats["frames"],
                self.stats["overruns"],
                int(self.device_now_us()),
            )
        elif pkt.ptype == T.LIGHT:
            led = int.from_bytes(pkt.payload[:2], "little")
            self._ack(pkt, P.Result.OK if led < self.info.n_leds else P.Result.BAD_ARGUMENT)
        elif pkt.ptype == T.SELECT:
            mask = pkt.payload[0] if pkt.payload else 0
            if not 0 < mask < 64:
                self._ack(pkt, P.Result.BAD_ARGUMENT)
                return
            self._mask = mask
            self._ack(pkt, P.Result.OK)
        elif pkt.ptype == T.READ:
            led, integ, cur, tag = np.frombuffer(pkt.payload, dtype="<u2,<u2,<u2,<u4")[0]
            e = np.zeros(1, dtype=P.BURST_ENTRY_DTYPE)
            e["led"], e["sensor_mask"], e["repeat"] = led, self._mask, 1
            e["integration_us"], e["current_ma10"], e["tag"] = integ, cur, tag
            self._enqueue(pkt, e)
        elif pkt.ptype == T.BURST:
            try:
                entries = P.decode_burst(pkt.payload)
            except ValueError:
                self._ack(pkt, P.Result.BAD_ARGUMENT)
                return
            bad = (entries["sensor_mask"] == 0) | (entries["sensor_mask"] >= 64)
            bad |= entries["repeat"] == 0
            if bad.any():
                self._ack(pkt, P.Result.BAD_ARGUMENT)
                return
            self._enqueue(pkt, entries)
        else:
            self._ack(pkt, P.Result.UNKNOWN_TYPE)

    def _enqueue(self, pkt: P.DecodedPacket, entries: np.ndarray) -> None:
        """Schedule the entries' cycles after the ones already queued and compute their readings
        now (the world is deterministic, so a reading can be computed before its time); they
        are released as their cycles end."""
        bits = (entries["sensor_mask"].astype(np.int64)[:, None] >> np.arange(6)) & 1
        n_frames = int((entries["repeat"].astype(np.int64) * bits.sum(axis=1)).sum())
        if self._queued + n_frames > self.queue_limit:
            self._ack(pkt, P.Result.QUEUE_FULL)
            return
        start = max(self._busy_until_us, self.device_now_us())
        due, frames = self._compute(entries, start)
        self._busy_until_us = float(due[-1]) if len(due) else start
        self._sched.append([due, frames, 0])
        self._queued += n_frames
        self._ack(pkt, P.Result.OK, len(entries))

    # -- cycles ----------------------------------------------------------------------------------
    def _compute(self, entries: np.ndarray, start_us: float) -> tuple[np.ndarray, np.ndarray]:
        """Frames (FRAME_DTYPE) of every cycle of ``entries`` run back to back from ``start_us``
        and the device time (us) each becomes available (the end of its cycle)."""
        info = self.info
        integ_req = entries["integration_us"].astype(float)
        cur_req = entries["current_ma10"].astype(float) / 10
        integ = np.clip(integ_req, info.min_integration_s * 1e6, info.max_integration_s * 1e6)
        cur = np.where(cur_req > 0, np.clip(cur_req, info.min_current_ma, info.max_current_ma), 0.0)
        clamped = (integ != integ_req) | (cur != cur_req)
        rep = entries["repeat"].astype(np.int64)
        ent = np.repeat(np.arange(len(entries)), rep)  # entry of each cycle
        first = np.cumsum(rep) - rep
        rep_idx = np.arange(len(ent)) - first[ent]
        cycle = 2.0 * integ[ent] + info.cycle_overhead_s * 1e6
        end = start_us + np.cumsum(cycle)
        begin = end - cycle
        masks = entries["sensor_mask"].astype(np.int64)[ent]
        bits = (masks[:, None] >> np.arange(6)) & 1  # (cycles, 6)
        cyc, sensor = np.nonzero(bits)  # one frame per (cycle, sensor), in cycle order
        e = ent[cyc]
        uids = self._uid + 1 + np.arange(len(entries))
        self._uid += len(entries)
        led = entries["led"].astype(np.int64)[e]
        on_chain = led < info.n_leds
        t_dev = begin[cyc] + integ[e]  # middle of the light phase
        nominal = (np.abs(cur[e] - info.nominal_current_ma) < 1e-9) & (
            np.abs(integ[e] - info.nominal_integration_s * 1e6) < 1e-6
        )
        readout = Readout(
            led=np.where(on_chain, led, 0),
            sensor=sensor,
            intensity=np.where(on_chain, cur[e] / info.nominal_current_ma, 0.0),
            integration_scale=integ[e] / (info.nominal_integration_s * 1e6),
            time_s=(t_dev + self._epoch_phys_us) * 1e-6,
            burst=uids[e],
            repeat=rep_idx[cyc],
            length=rep[e],
            nominal=nominal,
        )
        raw = self.world.readings(readout)  # (n, 3, 4)
        n = len(led)
        frames = np.zeros(n, dtype=P.FRAME_DTYPE)
        frames["tag"] = entries["tag"][e]
        frames["repeat"] = rep_idx[cyc]
        frames["led"] = led
        frames["sensor"] = sensor
        frames["integration_us"] = np.round(integ[e])
        frames["current_ma10"] = np.round(cur[e] * 10)
        frames["time_us"] = np.round(t_dev)
        frames["dark1"], frames["light"], frames["dark2"] = raw[:, 0], raw[:, 1], raw[:, 2]
        m = raw[:, 1].astype(float) - (raw[:, 0].astype(float) + raw[:, 2]) / 2
        dark = (m[:, 0] + m[:, 1] < self.dark_threshold) | (m[:, 2] + m[:, 3] < self.dark_threshold)
        sat = raw.reshape(n, 12).max(axis=1) >= 65535
        status = np.where(sat, P.Status.SATURATED, 0) | np.where(dark, P.Status.TOO_DARK, 0)
        status |= np.where(~on_chain, P.Status.NO_LED, 0)
        status |= np.where(clamped[e], P.Status.CLAMPED, 0)
        frames["status"] = status
        return end[cyc], frames

    def _release(self, until_us: float, max_frames: int) -> None:
        """Send the computed frames whose cycles have ended by ``until_us`` (at most
        ``max_frames``), in order."""
        out = []
        n = 0
        while self._sched and n < max_frames:
            item = self._sched[0]
            due, frames, pos = item
            k = int(np.searchsorted(due, until_us, side="right"))
            k = min(k, pos + max_frames - n)
            if k <= pos:
                break
            out.append(frames[pos:k])
            n += k - pos
            if not self.realtime:
                self._vnow_us = max(self._vnow_us, float(due[k - 1]))
            item[2] = k
            if k == len(due):
                self._sched.popleft()
        if not out:
            return
        frames = np.concatenate(out) if len(out) > 1 else out[0].copy()
        self._queued -= len(frames)
        if not self.realtime:
            self._phys_virtual_us = self._epoch_phys_us + self._vnow_us
        self._apply_saturation_faults(frames)
        self._emit_frame_packets(frames)

    def _next_due_us(self) -> float | None:
        if not self._sched:
            return None
        due, _frames, pos = self._sched[0]
        return float(due[pos])

    def _apply_saturation_faults(self, frames: np.ndarray) -> None:
        lo, hi = self.emitted, self.emitted + len(frames)
        for f in list(self.faults):
            if f.kind == "saturate" and f.at_packet < hi:
                k = max(f.at_packet - lo, 0)
                frames["light"][k, 1] = 65535
                self.faults.remove(f)
                self.stats["faults"].append(("saturate", lo + k))

    def _emit_frame_packets(self, frames: np.ndarray) -> None:
        n = len(frames)
        size = P.FRAME_PACKET_SIZE
        if self.realtime and len(self._fifo) + n * size > self.fifo_bytes:
            room = max(0, (self.fifo_bytes - len(self._fifo)) // size)
            dropped = n - room
            self.stats["overruns"] += dropped
            self._seq = (self._seq + dropped) & 0xFFFFFFFF  # dropped frames used their numbers
            frames = frames[dropped:]
            self._overrun = True
            n = len(frames)
            if n == 0:
                return
        if self._overrun:
            frames["status"][0] |= P.Status.OVERRUN
            self._overrun = False
        data = P.encode_frames(self._seq, frames)
        self._seq = (self._seq + n) & 0xFFFFFFFF
        self.stats["frames"] += n
        hit = [f for f in self.faults if f.kind != "saturate" and f.at_packet < self.emitted + n]
        if not hit and self._held is None:
            self._fifo += data
            self.emitted += n
            return
        for k in range(n):
            self._emit_packet(data[k * size : (k + 1) * size])

    def _emit_packet(self, packet: bytes) -> None:
        """Queue one outgoing packet, applying the transport faults due at it. Faults count
        the packets emitted since the simulation began (``emitted``; not reset by a power
        cycle, unlike the sequence numbers)."""
        at = self.emitted
        self.emitted += 1
        for f in list(self.faults):
            if f.kind == "saturate" or f.at_packet > at:
                continue
            self.faults.remove(f)
            self.stats["faults"].append((f.kind, at))
            if f.kind == "corrupt":
                b = bytearray(packet)
                i = int(self._fault_rng.integers(len(b)))
                b[i] ^= 1 << int(self._fault_rng.integers(8))
                packet = bytes(b)
            elif f.kind == "truncate":
                packet = packet[: int(self._fault_rng.integers(1, len(packet)))]
            elif f.kind == "drop":
                return
            elif f.kind == "duplicate":
                self._fifo += packet
            elif f.kind == "reorder":
                if self._held is not None:
                    self._fifo += self._held
                self._held = packet
                return
            elif f.kind == "stall":
                self.stall_until = self.clock() + f.duration_s
                if not self.realtime:  # the controller's clock runs on while its USB is stuck
                    self._vnow_us += f.duration_s * 1e6
                    self._busy_until_us = max(self._busy_until_us, self._vnow_us)
                    self._phys_virtual_us = self._epoch_phys_us + self._vnow_us
            elif f.kind == "unplug":
                self.unplug_request = f.duration_s
        self._fifo += packet
        if self._held is not None and packet is not self._held:
            self._fifo += self._held
            self._held = None

    # -- device -> host ----------------------------------------------------------------------------
    def transmit(self, max_bytes: int, timeout_s: float) -> bytes | None:
        """Up to ``max_bytes`` for the IN endpoint, waiting up to ``timeout_s``; None: timeout."""
        deadline = self.clock() + timeout_s
        frames_wanted = max(1, max_bytes // P.FRAME_PACKET_SIZE)
        while True:
            now = self.clock()
            if self.unplug_request is not None:
                return None  # the backend handles the unplug
            if now < self.stall_until:
                time.sleep(max(0.0, min(self.stall_until, deadline) - now))
                if self.clock() >= deadline:
                    return None
                continue
            if len(self._fifo) < max_bytes:
                until = self.device_now_us() if self.realtime else float("inf")
                self._release(until, frames_wanted)
            if self._fifo:
                out = bytes(self._fifo[:max_bytes])
                del self._fifo[:max_bytes]
                return out
            if self.unplug_request is not None or now >= deadline:
                return None
            due = self._next_due_us()
            if self.realtime and due is not None:
                wake = due * 1e-6 + self._epoch_host
                time.sleep(max(0.0, min(wake, deadline) - self.clock()))
            else:
                # nothing queued: a short wait (virtual mode does not spin for the whole timeout)
                time.sleep(min(max(deadline - now, 0.0), 0.005 if self.realtime else 0.002))
                if not self.realtime:
                    return None

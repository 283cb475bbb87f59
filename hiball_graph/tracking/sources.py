"""Where live sightings come from: a controller (closed loop) or a recording (replay).

``DeviceSource`` drives a controller the way the HiBall's host does (thesis §2.4.2): it keeps a
few readings in flight and chooses each from the latest pose estimate extrapolated to the time
the reading will be taken, with SCAAT's rule (a random view among those that see an LED, the
least recently used LED of that view). States:

- ``acquire``: no pose. One sweep of the whole ceiling (every LED once, all six sensors) and
  ``tracking.acquisition.acquire_pose`` (the head must be still for the sweep: 1.4 s for 2,800
  LEDs). Until it succeeds, "not found" gaps are reported and the sweep repeats.
- ``track``: readings chosen inside ``track_limit`` of each view's sensor square.
- ``search``: after a disconnection, a timeout or ``dark_streak`` dark readings in a row, the
  LEDs are chosen from a wider square (``search_limit``) around the extrapolated pose, among the
  (LED, sensor) pairs that only one view can explain (so that an answer cannot come through
  another lens), and every answer is passed on with that view; the tracker re-initializes from
  them. Back to ``track`` at its first tracking estimate, to ``acquire`` after
  ``search_timeout_s`` (the head must then be held still again).

Each read is announced (``FramesRead``: the frames' device times) before its sightings follow,
so that the live loop can publish predicted poses at once (``run_live(predict=True)``). Each
sighting carries, besides the host time its read returned (``arrival_s``), an estimate of when
its frame was ready on the controller (``ready_s``): its device time plus the smallest
host-minus-device clock difference seen so far (the lower envelope of arrival - device time,
allowed to rise by ``clock_drift`` per second for a device clock slightly slower than the
host's; reset after a disconnection), i.e. when it would have arrived had the host been reading.
A host busy elsewhere leaves frames waiting unread; ``arrival_s`` does not see that wait,
``ready_s`` does. The same measure guards the latency: when the host falls behind (a read's
oldest frame waited more than ``max_unread_s``), fewer readings are kept in flight, so that
what the controller measures is processed while it is fresh rather than queued (a host that
cannot keep up then takes fewer readings per second instead of ever older ones); the limit
grows back while reads come promptly.

Every reading that comes back unusable is reported: saturated ones (and, while tracking, those
that saw nothing) as ``Gap`` records; the automatic exposure (``device.exposure``, integration
time kept at nominal so the rate holds) adapts the pair's LED current. Transport faults come
from the controller as gaps too.

``ReplaySource`` plays a trajectory dataset, at its own pace (``realtime``: each sighting is
released at its recorded time) or as fast as possible; when the dataset holds the raw DLD
phases, each sighting is recomputed from them by the same conversion as a live frame
(``device.readings.frame_readings``), and the recorded gaps are replayed too.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from hiball_graph import lepd
from hiball_graph.ceiling import CeilingLayout
from hiball_graph.device import protocol as P
from hiball_graph.device.controller import Controller, Gap
from hiball_graph.device.exposure import ExposureControl, ExposureOptions
from hiball_graph.device.readings import frame_reading_one, frame_readings
from hiball_graph.geometry import so3_exp
from hiball_graph.head import VIEW_SENSOR, HeadModel, project
from hiball_graph.tracking.acquisition import acquire_pose
from hiball_graph.tracking.common import LedMap, PoseEstimate, Sighting
from hiball_graph.tracking.live import FramesRead, LiveSighting
from hiball_graph.visibility import build_index, visible_sightings

__all__ = ["DeviceSource", "DeviceSourceOptions", "ReplaySource"]


@dataclass(frozen=True)
class DeviceSourceOptions:
    inflight: int = 48  # readings queued on the device at most (24 ms at 2,000/s)
    # latency guard: when the frames of a read had waited longer than this unread (the host
    # busy: arrival - ready), fewer readings are kept in flight (down to ``inflight_min``), and
    # more again (up to ``inflight``) while reads come promptly; None: always ``inflight``
    max_unread_s: float | None = 0.003
    inflight_min: int = 16
    group: int = 16  # readings chosen and sent together (one BURST command)
    track_limit: float = 0.75
    search_limit: float = 1.6
    cache_margin: float = 0.3  # the cached visible set extends this far beyond the limit
    refresh_s: float = 0.025  # re-predict the cached visible set this often (device time)
    dark_streak: int = 25
    search_timeout_s: float = 1.0
    search_reach_m: float = 0.3  # estimates farther than this from the searched pose are ignored
    exposure: ExposureOptions = field(default_factory=ExposureOptions)
    seed: int = 0
    clock_drift: float = 1e-4  # s/s the host-minus-device clock difference may rise


class DeviceSource:
    """Closed-loop sightings from a connected ``Controller`` (module docstring)."""

    def __init__(
        self,
        controller: Controller,
        model: HeadModel,
        leds: LedMap,
        layout: CeilingLayout,
        options: DeviceSourceOptions | None = None,
        lepd_config: lepd.LepdConfig | None = None,
    ) -> None:
        self.c = controller
        self.model = model
        self.leds = leds
        self.layout = layout
        self.o = options or DeviceSourceOptions()
        self.cfg = lepd_config or lepd.LepdConfig()
        info = controller.info
        self.nominal_integration = info.nominal_integration_s
        self.cycle_s = info.cycle_s(info.nominal_integration_s)
        self.exposure = ExposureControl(info, self.o.exposure)
        self.index = build_index(leds.positions, layout)
        self.rng = np.random.default_rng(self.o.seed)
        self.last_used = np.full(len(leds.positions), -np.inf)
        self.state = "acquire"
        self.counters = {
            "acquisitions": 0,
            "searches": 0,
            "dark": 0,
            "saturated": 0,
            "sweeps": 0,
            "rejected_estimates": 0,
            "inflight_cuts": 0,  # times the latency guard cut the readings in flight
        }
        self._est: PoseEstimate | None = None
        self._tags: dict[int, tuple[int, int]] = {}
        self._t_dev = 0.0  # device time of the latest frame
        self._cache_t = -math.inf
        self._cache: list[tuple[int, np.ndarray]] = []
        self._cache_state = ""
        self._dark_run = 0
        self._search_since = 0.0
        self._stopped = False
        self._offset = math.inf  # lower envelope of arrival - device time, s
        self._offset_at = 0.0  # host time it was last updated
        self.inflight = self.o.inflight  # the latency guard's current limit

    def _guard(self, unread_s: float) -> None:
        """The latency guard (``DeviceSourceOptions.max_unread_s``): a read whose oldest frame
        waited longer than the bound cuts the readings in flight by a group; a prompt one
        (under half the bound) adds one back."""
        bound = self.o.max_unread_s
        if bound is None:
            return
        if unread_s > bound:
            if self.inflight > self.o.inflight_min:
                self.counters["inflight_cuts"] += 1
            self.inflight = max(self.o.inflight_min, self.inflight - self.o.group)
        elif unread_s < 0.5 * bound:
            self.inflight = min(self.o.inflight, self.inflight + 1)

    def _ready_times(self, f) -> np.ndarray:
        """Host times the frames ``f`` were ready on the controller (module docstring)."""
        a = float(f.arrival_s.max())
        seen = float(np.min(f.arrival_s - f.time_s))
        if math.isfinite(self._offset):
            self._offset = min(self._offset + self.o.clock_drift * (a - self._offset_at), seen)
        else:
            self._offset = seen
        self._offset_at = a
        return np.minimum(f.time_s + self._offset, f.arrival_s)

    # -- SightingSource -----------------------------------------------------------------------
    def feedback(self, estimate: PoseEstimate) -> None:
        if self.state == "search" and self._est is not None:
            # a restarting tracker's first poses must agree with the prediction being searched
            # around (within the search's reach) before they steer the choice of LEDs
            _R, p = self._predicted_pose(estimate.t)
            if np.linalg.norm(np.asarray(estimate.p) - p) > self.o.search_reach_m:
                self.counters["rejected_estimates"] += 1
                return
        self._est = estimate
        if estimate.status == "tracking" and self.state == "search":
            self.state = "track"
            self._cache_t = -math.inf

    def stop(self) -> None:
        self._stopped = True

    def events(self) -> Iterator[LiveSighting | Gap | FramesRead]:
        while not self._stopped:
            if self.state == "acquire":
                yield from self._acquire()
            else:
                yield from self._step()

    # -- acquisition ---------------------------------------------------------------------------
    def _acquire(self) -> Iterator[Gap]:
        self.counters["sweeps"] += 1
        n = len(self.leds.positions)
        e = self.c.new_entries(n)
        e["led"] = np.arange(n)
        e["sensor_mask"] = 0x3F
        e["repeat"] = 1
        cur, integ = self.exposure.nominal.wire
        e["current_ma10"], e["integration_us"] = cur, integ
        self.c.submit(e)
        parts = []
        while self.c.pending and not self._stopped:
            r = self.c.poll(0.05)
            yield from r.gaps
            if len(r.frames):
                self._ready_times(r.frames)
                parts.append(r.frames)
        r = self.c.drain()
        yield from r.gaps
        if len(r.frames):
            parts.append(r.frames)
        if self._stopped:
            return
        data = np.concatenate([p.data for p in parts]) if parts else np.zeros(0, P.FRAME_DTYPE)
        times = np.concatenate([p.time_s for p in parts]) if parts else np.zeros(0)
        fr = frame_readings(data, self.cfg, self.nominal_integration)
        ok = fr.valid & (np.abs(fr.u) <= 1) & (np.abs(fr.v) <= 1)
        found = None
        if ok.sum() >= 10:
            found = acquire_pose(
                self.model,
                self.leds.positions,
                data["led"][ok].astype(np.int64),
                data["sensor"][ok].astype(np.int64),
                np.column_stack([fr.u[ok], fr.v[ok]]),
            )
        t_end = float(times[-1]) if len(times) else self._t_dev
        self._t_dev = max(self._t_dev, t_end)
        if found is None:
            yield Gap(
                "not_found",
                float(times[0]) if len(times) else math.nan,
                t_end,
                time.perf_counter(),
                0,
                (),
                f"sweep: {int(ok.sum())} detections, no pose; "
                "hold the head still under the ceiling",
            )
            return
        self.counters["acquisitions"] += 1
        z = np.zeros(3)
        self._est = PoseEstimate(t_end, found.R, found.t, z, z, z, z, "init")
        self.state = "track"  # the head was still for the sweep: its pose is good
        self._cache_t = -math.inf
        self._dark_run = 0

    # -- tracking ---------------------------------------------------------------------------------
    def _predicted_pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        e = self._est
        dt = min(max(t - e.t, 0.0), 1.0)
        R = e.R @ so3_exp(np.asarray(e.omega) * dt) if dt > 0 else e.R
        return R, e.p + np.asarray(e.v) * dt

    def _refresh(self, t: float) -> None:
        """Cache, per view, the LEDs within the limit plus a margin of the pose predicted at t,
        with their projections at t and their rates of change (from the pose 5 ms later):
        ``_choose`` extrapolates them to each reading's time."""
        limit = self._limit() + self.o.cache_margin
        R, p = self._predicted_pose(t)
        vis = visible_sightings(
            self.model, R, p, self.leds.positions, self.layout, limit=limit, index=self.index
        )
        groups = []
        if len(vis) and self.state != "track":
            # keep the (LED, sensor) pairs that a single view predicts: unambiguous answers
            key = vis.led_ids * 6 + VIEW_SENSOR[vis.views]
            _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
            vis = _subset(vis, counts[inv] == 1)
        if len(vis):
            dt = 0.005
            R1, p1 = self._predicted_pose(t + dt)
            with np.errstate(divide="ignore", invalid="ignore"):
                uv1 = project(self.model, vis.views, R1, p1, self.leds.positions[vis.led_ids]).uv
            rate = np.nan_to_num((uv1 - vis.uv) / dt)
            starts = np.flatnonzero(np.r_[True, vis.views[1:] != vis.views[:-1]])
            ends = np.r_[starts[1:], len(vis)]
            groups = [
                (int(vis.views[a]), vis.led_ids[a:b], vis.uv[a:b], rate[a:b])
                for a, b in zip(starts, ends, strict=True)
            ]
        self._cache = groups
        self._cache_t = t
        self._cache_state = self.state

    def _limit(self) -> float:
        """Sensor half-width to choose in: ``track_limit``; while searching ``search_limit``,
        growing to twice that over ``search_timeout_s`` (the prediction ages)."""
        if self.state == "track":
            return self.o.track_limit
        age = max(self._t_dev - self._search_since, 0.0) / self.o.search_timeout_s
        return self.o.search_limit * (1.0 + min(age, 1.0))

    def _choose(self, t: float) -> tuple[int, int] | None:
        """SCAAT's choice at reading time t: a random view among those with LEDs in the cache,
        then its least recently used LED whose projection, extrapolated to t, falls inside the
        limit (the next view if none does)."""
        if t - self._cache_t > self.o.refresh_s or self._cache_state != self.state:
            self._refresh(t)
        if not self._cache:
            return None
        dt = t - self._cache_t
        lim = self._limit()
        n = len(self._cache)
        first = int(self.rng.integers(n))
        for k in range(n):
            view, leds, uv0, rate = self._cache[(first + k) % n]
            uv = uv0 + rate * dt
            r = np.abs(uv).max(axis=1)
            inside = np.flatnonzero(r <= lim)
            if len(inside) == 0:
                continue
            if self.state == "track":
                j = inside[np.argmin(self.last_used[leds[inside]])]
            else:  # searching: the LED most likely in view, not read in the last 50 ms
                recent = self.last_used[leds[inside]] > t - 0.05
                j = inside[np.argmin(r[inside] + 10.0 * recent)]
            led = int(leds[j])
            self.last_used[led] = t
            return led, view
        return None

    def _fill(self) -> None:
        if self.inflight - self.c.pending < self.o.group:
            return
        picks = []
        for k in range(self.inflight - self.c.pending):
            t = self._t_dev + (self.c.pending + k + 1) * self.cycle_s
            pick = self._choose(t)
            if pick is None:
                break
            picks.append(pick)
        if not picks:
            if self.state == "track":
                self._enter_search()
            else:
                self.state = "acquire"
            return
        e = self.c.new_entries(len(picks))
        for i, (led, view) in enumerate(picks):
            sensor = int(VIEW_SENSOR[view])
            cur, integ = self.exposure.get(led, sensor).wire
            e[i]["led"], e[i]["sensor_mask"], e[i]["repeat"] = led, 1 << sensor, 1
            e[i]["current_ma10"], e[i]["integration_us"] = cur, integ
        tags = self.c.submit(e)
        for tag, pick in zip(tags.tolist(), picks, strict=True):
            self._tags[tag] = pick

    def _enter_search(self) -> None:
        if self.state != "search":
            self.counters["searches"] += 1
            self.state = "search"
            self._search_since = self._t_dev
            self._cache_t = -math.inf

    def _step(self) -> Iterator[LiveSighting | Gap]:
        self._fill()
        r = self.c.poll(0.02)
        for g in r.gaps:
            for tag in g.tags:
                self._tags.pop(tag, None)
            if g.cause in ("disconnected", "timeout"):
                self._enter_search()
            if g.cause == "disconnected":
                self._offset = math.inf  # the device clock restarts at power-on
            yield g
        for d in r.done:
            if not d.complete:
                self._tags.pop(d.tag, None)
        f = r.frames
        if len(f):
            tags = f.data["tag"].tolist()
            times = f.time_s.tolist()
            arrivals = f.arrival_s.tolist()
            ready_a = self._ready_times(f)
            self._guard(float(f.arrival_s.max() - ready_a.min()))
            ready = ready_a.tolist()
            seqs = f.seq.tolist()
            yield FramesRead(tuple(times), max(arrivals), tuple(ready))
            for i, tag in enumerate(tags):
                pick = self._tags.pop(tag, None)
                if pick is None:
                    continue
                led, view = pick
                t = times[i]
                self._t_dev = t
                rec = f.data[i]
                u, v, signal, valid, sat, peak, sigma = frame_reading_one(
                    rec, self.cfg, self.nominal_integration
                )
                sensor = int(VIEW_SENSOR[view])
                bg = 0.5 * (float(rec["dark1"][0]) + float(rec["dark2"][0]))
                self.exposure.update(led, sensor, peak, signal, sat, bg)
                if valid and abs(u) <= 1.0 and abs(v) <= 1.0:
                    self._dark_run = 0
                    yield LiveSighting(
                        Sighting(t, led, view, u, v, sigma), arrivals[i], rec, seqs[i], ready[i]
                    )
                    continue
                if sat:
                    self.counters["saturated"] += 1
                    yield Gap(
                        "saturated",
                        t,
                        t,
                        time.perf_counter(),
                        1,
                        (tag,),
                        "saturated reading rejected",
                        led,
                        view,
                    )
                    continue
                self.counters["dark"] += 1
                self._dark_run += 1
                if self.state == "track":
                    yield Gap(
                        "not_seen",
                        t,
                        t,
                        time.perf_counter(),
                        1,
                        (tag,),
                        "predicted in view, nothing seen",
                        led,
                        view,
                    )
                    if self._dark_run >= self.o.dark_streak:
                        self._enter_search()
        if self.state == "search" and self._t_dev - self._search_since > self.o.search_timeout_s:
            self.state = "acquire"


class ReplaySource:
    """Sightings of a trajectory dataset, optionally at their recorded pace (module docstring)."""

    def __init__(
        self,
        dataset,
        realtime: bool = False,
        clock=time.perf_counter,
        lepd_config: lepd.LepdConfig | None = None,
    ) -> None:
        from hiball_graph.tracking.recording import read_frames_log, read_gaps

        self.realtime = realtime
        self.clock = clock
        self._stopped = False
        tab = dataset.table("trajectory_sightings")
        self.t = np.asarray(tab["t"], dtype=float)
        self.led = np.asarray(tab["led_id"], dtype=np.int64)
        self.view = np.asarray(tab["view"], dtype=np.int64)
        u, v, sigma = tab["u"], tab["v"], tab["sigma"]
        self.raw = None
        self.seq = np.full(len(self.t), -1, dtype=np.int64)
        if dataset.has_table("dld_readings"):
            self.raw = _frames_from_table(dataset.table("dld_readings"), len(self.t))
            log = read_frames_log(dataset)
            nominal = None
            if log is not None:
                for k in ("current_ma10", "integration_us", "status", "time_us"):
                    self.raw[k] = log[k]
                self.seq = log["seq"]
                nominal = float(
                    dataset.metadata.get("device", {}).get("nominal_integration_s", 200e-6)
                )
            fr = frame_readings(self.raw, lepd_config, nominal)
            u, v = np.clip(fr.u, -1, 1), np.clip(fr.v, -1, 1)
            sigma = np.where(np.isfinite(fr.sigma), fr.sigma, sigma)
        self.u = np.asarray(u, dtype=float)
        self.v = np.asarray(v, dtype=float)
        self.sigma = np.asarray(sigma, dtype=float)
        self.gaps = read_gaps(dataset)

    def feedback(self, estimate: PoseEstimate) -> None:
        pass

    def stop(self) -> None:
        self._stopped = True

    def events(self) -> Iterator[LiveSighting | Gap]:
        gaps = sorted(self.gaps, key=lambda g: g.t_start_s if math.isfinite(g.t_start_s) else -1)
        gi = 0
        t0 = self.t[0] if len(self.t) else 0.0
        start = self.clock()
        t_l, led_l, view_l = self.t.tolist(), self.led.tolist(), self.view.tolist()
        u_l, v_l, s_l, seq_l = (
            self.u.tolist(),
            self.v.tolist(),
            self.sigma.tolist(),
            self.seq.tolist(),
        )
        for i in range(len(t_l)):
            if self._stopped:
                return
            t = t_l[i]
            while gi < len(gaps) and (
                not math.isfinite(gaps[gi].t_start_s) or gaps[gi].t_start_s <= t
            ):
                yield gaps[gi]
                gi += 1
            if self.realtime:
                wait = start + (t - t0) - self.clock()
                if wait > 0:
                    time.sleep(wait)
            arrival = self.clock()
            raw = self.raw[i] if self.raw is not None else None
            yield LiveSighting(
                Sighting(t, led_l[i], view_l[i], u_l[i], v_l[i], s_l[i]), arrival, raw, seq_l[i]
            )
        yield from gaps[gi:]


def _subset(vis, keep: np.ndarray):
    from hiball_graph.visibility import Sightings

    return Sightings(
        vis.pose_index[keep], vis.led_ids[keep], vis.views[keep], vis.uv[keep], vis.depth[keep]
    )


def _frames_from_table(tab, n: int) -> np.ndarray:
    """FRAME_DTYPE records (n,) from a dld_readings table with one reading per sighting."""
    frames = np.zeros(n, dtype=P.FRAME_DTYPE)
    sid = np.asarray(tab["sighting_id"], dtype=np.int64)
    phase = np.asarray(tab["phase"])
    for name in ("dark1", "light", "dark2"):
        m = phase == name
        vals = np.column_stack([tab[c][m] for c in lepd.CHANNELS]).astype(np.uint16)
        frames[name][sid[m]] = vals
    frames["sensor"] = 0
    frames["integration_us"] = 200
    frames["current_ma10"] = 1000
    return frames

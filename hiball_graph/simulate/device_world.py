"""The physical world behind the simulated controller: where the head is, what each sensor
sees when an LED is lit, and the raw DLD phases it reports (thesis §2.2-2.3).

Two worlds, both built from the simulator's own truth (truth first, seeded streams):

- ``StaticWorld``: a bar campaign (``simulate.static.static_truth``). A simulated operator
  mounts the head at pose i (``mount``); a reading of LED j on sensor s sees light if the
  simulator's visibility has LED j through a view of sensor s from pose i. The first burst of
  ``n_readings`` readings of such a sighting at the nominal exposure returns exactly the raw
  readings ``hiball simulate campaign`` averages for it (the same 'lepd' random stream,
  regenerated chunk by chunk as the simulator draws it), so a capture through the device
  reproduces the simulator's dataset to the last bit. Any other reading (another exposure, a
  repeat, a probe) draws fresh noise from the world's own 'device' stream.
- ``MotionWorld``: the hand-held motion of ``simulate.trajectory`` (same seed, same ceiling and
  motion), held still for ``hold_s`` seconds at power-on so that the tracker can acquire, then
  started smoothly (``motion_time``); a reading is taken from the pose at its time.

LEDs that are not points (``simulate.led_emission``): the static world inherits them from its
truth (its sightings were found on the apparent points); the motion world takes each LED's
coefficient ``led_k`` (and the axis term) and projects the apparent point seen from the lens
centre at the reading's pose, held to the usable square as the trajectory simulator does.

A sensor sees an LED only through a view whose visibility test passes (in front, inside the
usable square, inside the LED's emission cone, as in ``hiball_graph.visibility``); otherwise the
light phase holds only background (the reading is "too dark"). Sensor 0, for instance, can be
reached by six lenses; their fields are far apart (in the 41,429 sightings of a 22-position
campaign checked, seed 3, no LED reached one sensor through two lenses at once); should it
happen, the first view found is used.

LED current enters as the relative intensity current / nominal current, integration time as
``integration_scale`` = t_on / nominal t_on (``lepd.simulate_dld_readings``).
"""

from __future__ import annotations

import numpy as np

from hiball_graph import lepd
from hiball_graph.ceiling import CeilingLayout
from hiball_graph.head import VIEW_LENS, VIEW_SENSOR, HeadModel, nominal_head
from hiball_graph.visibility import seen_among

__all__ = ["MotionWorld", "Readout", "StaticWorld", "views_of_sensor"]

_DEFAULT_CHUNK_READINGS = 1 << 18  # as lepd.measure_sightings


def views_of_sensor() -> list[np.ndarray]:
    """The views (lens, sensor) whose light lands on each sensor."""
    return [np.flatnonzero(VIEW_SENSOR == s) for s in range(6)]


class Readout:
    """A batch of readings to simulate (arrays (N,)): led, sensor, intensity (relative),
    integration_scale, time_s (device), burst (entry id), repeat index, burst length,
    nominal (exposure is the nominal one)."""

    def __init__(
        self, led, sensor, intensity, integration_scale, time_s, burst, repeat, length, nominal
    ) -> None:
        self.led = np.asarray(led, dtype=np.int64)
        self.sensor = np.asarray(sensor, dtype=np.int64)
        self.intensity = np.asarray(intensity, dtype=float)
        self.integration_scale = np.asarray(integration_scale, dtype=float)
        self.time_s = np.asarray(time_s, dtype=float)
        self.burst = np.asarray(burst, dtype=np.int64)
        self.repeat = np.asarray(repeat, dtype=np.int64)
        self.length = np.asarray(length, dtype=np.int64)
        self.nominal = np.asarray(nominal, dtype=bool)

    def __len__(self) -> int:
        return len(self.led)


def _fresh(
    u: np.ndarray,
    v: np.ndarray,
    distance: np.ndarray,
    intensity: np.ndarray,
    readout: Readout,
    rows: np.ndarray,
    rng: np.random.Generator,
    cfg: lepd.LepdConfig,
    out: np.ndarray,
) -> None:
    """Fill out[rows] (N, 3, 4) with single readings (u, v, distance, intensity given for
    ``rows``), grouped by integration scale."""
    tau = readout.integration_scale[rows]
    for t in np.unique(tau):
        sel = rows[tau == t]
        m = tau == t
        raw = lepd.simulate_dld_readings(
            np.clip(u[m], -1, 1),
            np.clip(v[m], -1, 1),
            distance[m],
            intensity[m],
            1,
            rng,
            cfg,
            integration_scale=float(t),
        )
        out[sel, 0] = raw.dark1[:, :, 0].T
        out[sel, 1] = raw.light[:, :, 0].T
        out[sel, 2] = raw.dark2[:, :, 0].T


class StaticWorld:
    """A static campaign's world (module docstring). ``truth`` is a ``static.StaticTruth``."""

    def __init__(self, truth, device_rng: np.random.Generator) -> None:
        self.truth = truth
        o = truth.options
        self.cfg = o.lepd_config
        self.n_readings = o.n_readings
        self.intensity = o.intensity
        self.layout: CeilingLayout = o.layout
        self.rng = device_rng
        self.pose: int = -1  # -1: the head is not mounted (no LED is seen)
        seen = truth.seen
        self.n_poses = len(truth.true_t)
        key = (seen.pose_index * self.layout.n_leds + seen.led_ids) * 6 + VIEW_SENSOR[seen.views]
        order = np.argsort(key, kind="stable")
        self._keys = key[order]
        self._index = order
        self._chunk = max(1, _DEFAULT_CHUNK_READINGS // max(1, self.n_readings))
        self._states = [truth.rngs["lepd"].bit_generator.state]
        self._cached: tuple[int, lepd.DldReadings] | None = None
        self._served: dict[int, int] = {}

    def mount(self, pose: int) -> None:
        """The operator mounts the head at campaign pose ``pose`` (-1: takes it off)."""
        if not -1 <= pose < self.n_poses:
            raise ValueError(f"pose {pose} outside 0..{self.n_poses - 1}")
        self.pose = int(pose)

    def _lookup(self, led: np.ndarray, sensor: np.ndarray) -> np.ndarray:
        """Sighting index in ``truth.seen`` of (current pose, led, sensor), or -1."""
        if self.pose < 0:
            return np.full(len(led), -1, dtype=np.int64)
        key = (self.pose * self.layout.n_leds + led) * 6 + sensor
        pos = np.searchsorted(self._keys, key)
        pos = np.minimum(pos, len(self._keys) - 1)
        hit = self._keys[pos] == key
        return np.where(hit, self._index[pos], -1)

    def _precomputed(self, k: int) -> lepd.DldReadings:
        """The simulator's raw readings of chunk ``k`` (regenerated from the 'lepd' stream)."""
        if self._cached is not None and self._cached[0] == k:
            return self._cached[1]
        seen_u, seen_v = self.truth.uv_true[:, 0], self.truth.uv_true[:, 1]
        n = len(seen_u)
        gen = np.random.Generator(np.random.PCG64())
        while len(self._states) <= k:  # walk forward, recording each chunk's starting state
            c = len(self._states) - 1
            gen.bit_generator.state = self._states[c]
            self._chunk_readings(c, gen, seen_u, seen_v, n)
            self._states.append(gen.bit_generator.state)
        gen.bit_generator.state = self._states[k]
        raw = self._chunk_readings(k, gen, seen_u, seen_v, n)
        self._cached = (k, raw)
        return raw

    def _chunk_readings(self, c, gen, u, v, n) -> lepd.DldReadings:
        sl = slice(c * self._chunk, min((c + 1) * self._chunk, n))
        d = self.truth.distance
        i = np.full(n, self.intensity)
        # the same broadcasting as lepd.measure_sightings: arrays (N,)
        return lepd.simulate_dld_readings(
            u[sl], v[sl], d[sl], i[sl], self.n_readings, gen, self.cfg
        )

    def readings(self, r: Readout) -> np.ndarray:
        """Raw phases (N, 3, 4) uint16 (dark1, light, dark2 x x-, x+, y-, y+)."""
        n = len(r)
        out = np.empty((n, 3, 4), dtype=np.uint16)
        k = self._lookup(r.led, r.sensor)
        use_pre = np.zeros(n, dtype=bool)
        for i in np.flatnonzero((k >= 0) & r.nominal & (r.length == self.n_readings)):
            owner = self._served.setdefault(int(k[i]), int(r.burst[i]))
            use_pre[i] = owner == r.burst[i]
        for i in np.flatnonzero(use_pre):
            kk = int(k[i])
            raw = self._precomputed(kk // self._chunk)
            j = kk % self._chunk
            rep = int(r.repeat[i])
            out[i, 0] = raw.dark1[:, j, rep]
            out[i, 1] = raw.light[:, j, rep]
            out[i, 2] = raw.dark2[:, j, rep]
        rest = np.flatnonzero(~use_pre)
        if len(rest):
            kr = k[rest]
            lit = kr >= 0
            u = np.zeros(len(rest))
            v = np.zeros(len(rest))
            d = np.ones(len(rest))
            u[lit] = self.truth.uv_true[kr[lit], 0]
            v[lit] = self.truth.uv_true[kr[lit], 1]
            d[lit] = self.truth.distance[kr[lit]]
            intensity = np.where(lit, r.intensity[rest], 0.0)  # nothing reaches a dark sensor
            _fresh(u, v, d, intensity, r, rest, self.rng, self.cfg, out)
        return out


class MotionWorld:
    """A moving head under a simulated real ceiling (module docstring)."""

    def __init__(
        self,
        motion,
        leds_true: np.ndarray,
        layout: CeilingLayout,
        device_rng: np.random.Generator,
        hold_s: float = 2.0,
        model: HeadModel | None = None,
        cfg: lepd.LepdConfig | None = None,
        distortion=None,
        led_k: np.ndarray | None = None,
        led_normal_m: float = 0.0,
    ) -> None:
        self.motion = motion
        self.leds_true = np.asarray(leds_true, dtype=float)
        self.layout = layout
        self.rng = device_rng
        self.hold_s = float(hold_s)
        self.ramp_s = 1.0
        self.model = model or nominal_head()
        self.cfg = cfg or lepd.LepdConfig()
        # the true head's distortion (``head_truth.Distortion``; None: none, then the model's
        # correction tables, if any, map ideal to measured), as ``trajectory.simulate_stream``
        self.distortion = None if distortion is None or distortion.is_identity else distortion
        self._views = views_of_sensor()
        self.led_k = None if led_k is None else np.asarray(led_k, dtype=float)
        self.led_normal_m = float(led_normal_m)
        if self.led_k is not None and self.led_k.shape != (len(self.leds_true),):
            raise ValueError("MotionWorld.led_k: one coefficient per LED")

    def motion_time(self, t: np.ndarray) -> np.ndarray:
        """Time in the motion for world time t: still before ``hold_s``, then a smooth start
        over ``ramp_s`` (the motion's clock accelerates with a smoothstep rate, so velocity and
        acceleration stay continuous), then the motion at its own pace."""
        u = np.clip((np.asarray(t, dtype=float) - self.hold_s) / self.ramp_s, 0.0, None)
        early = self.ramp_s * (u**3 - u**4 / 2)
        late = self.ramp_s * (u - 0.5)
        return np.where(u < 1.0, early, late)

    def motion_rate(self, t: np.ndarray) -> np.ndarray:
        """d(motion time)/dt at world time t (0 while held, 1 after the ramp)."""
        u = np.clip((np.asarray(t, dtype=float) - self.hold_s) / self.ramp_s, 0.0, 1.0)
        return 3 * u**2 - 2 * u**3

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True world_from_head (R (N,3,3), p (N,3)) at device times t."""
        tm = self.motion_time(np.atleast_1d(t))
        return self.motion.rotation(tm), self.motion.position(tm)[0]

    def readings(self, r: Readout) -> np.ndarray:
        n = len(r)
        out = np.empty((n, 3, 4), dtype=np.uint16)
        if n == 0:
            return out
        R, p = self.pose(r.time_s)
        # every view of the requested sensor is a candidate
        cand_row = np.concatenate([np.full(len(self._views[s]), i) for i, s in enumerate(r.sensor)])
        cand_view = np.concatenate([self._views[s] for s in r.sensor])
        seen = seen_among(
            self.model, R[cand_row], p[cand_row], self.leds_true, r.led[cand_row], cand_view
        )
        u = np.zeros(n)
        v = np.zeros(n)
        d = np.ones(n)
        lit = np.zeros(n, dtype=bool)
        rows = cand_row[seen.pose_index]
        # first view per request wins (two lenses onto one sensor do not happen in practice)
        first = np.unique(rows, return_index=True)[1]
        rows, views = rows[first], seen.views[first]
        uv = seen.uv[first]
        if self.led_k is not None and len(rows):
            rows, views, uv = self._apparent(R, p, r.led, rows, views)
        if self.distortion is not None:
            uv = self.distortion.apply(views, uv) if len(views) else uv
        elif self.model.tables:
            lens_W = np.einsum("nij,nj->ni", R[rows], self.model.view_centres[views]) + p[rows]
            dist = np.linalg.norm(self.leds_true[r.led[rows]] - lens_W, axis=1)
            uv = self.model.measured_from_ideal(views, uv, dist)
        lens_W = (
            np.einsum("nij,nj->ni", R[rows], self.model.lens_centres[VIEW_LENS[views]]) + p[rows]
        )
        u[rows], v[rows] = uv[:, 0], uv[:, 1]
        d[rows] = np.linalg.norm(self.leds_true[r.led[rows]] - lens_W, axis=1)
        lit[rows] = True
        intensity = np.where(lit, r.intensity, 0.0)
        _fresh(u, v, d, intensity, r, np.arange(n), self.rng, self.cfg, out)
        return out

    def _apparent(self, R, p, led, rows, views):
        """The seen requests (rows, views) with the ideal (u, v) of their LEDs' apparent points
        (module docstring); those whose apparent point leaves the usable square go dark."""
        from hiball_graph.head import project
        from hiball_graph.simulate.led_emission import apparent_truth

        ids = led[rows]
        lens_W = np.einsum("nij,nj->ni", R[rows], self.model.view_centres[views]) + p[rows]
        axis = np.array([0.0, 0.0, -1.0])
        a = apparent_truth(self.leds_true[ids], lens_W, axis, self.led_k[ids], self.led_normal_m)
        pr = project(self.model, views, R[rows], p[rows], a)
        ok = (pr.depth > 0) & np.all(np.abs(pr.uv) <= self.model.usable_limit, axis=1)
        return rows[ok], views[ok], pr.uv[ok]

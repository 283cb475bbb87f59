"""Static acquisition of a bar campaign through a controller (thesis §4.2.3), crash-safe.

At each station of the plan (bar position, station, orientation, in the thesis's order):

1. the operator mounts the head (``Operator.mount``: a prompt for a person, instant for the
   simulated rig);
2. the head's pose is estimated: the LEDs the nominal map puts in view of the expected pose
   (the plan's station on a nominal bar, or the previous pose) are probed with one reading each,
   over a widened sensor square so that a misplaced tripod is still found; the answers are
   attributed to the view that predicted them and resected (robust), twice. (The thesis averaged
   1,000 tracker poses here; this pose only serves to find the LEDs in view, and the pose written
   to the dataset is computed from the final averaged sightings, as below.)
3. the LEDs in view of that pose, on a square slightly larger than the usable one, are probed
   once; the automatic exposure (``device.exposure``) settles each responding (LED, sensor) pair;
4. each responding pair is read ``n_readings`` times back to back (one burst) and averaged
   exactly as the simulator does (``device.readings.average_burst``): saturated and too-dark
   readings are rejected, and a sighting with too few valid readings is rejected (and logged);
5. the pose guess is the pose solved from the station's averaged sightings on the nominal map
   (what a vendor tracker reports, as the simulator writes it).

Every result is appended to a journal (``device.journal``) as it is obtained: a station begins
with a ``pose_start`` record, then one record per sighting and per gap, and ends with a
``pose_end`` record carrying its pose guess; the journal is fsynced at every station end. After
``kill -9`` or an unplug that does not come back, rerunning with ``resume=True`` keeps every
complete station and measures the interrupted one again from its start (the head may have been
moved; its earlier records stay in the journal, superseded by the new attempt). ``finalize``
turns the journal into the normal dataset format (kind ``campaign``).

Faults: lost, corrupted, duplicated or late frames, timeouts and disconnections are detected by
the controller; a burst or probe that lost frames is read again (up to ``retries`` times); every
fault is a ``gap`` record (time, cause, LED, view) and ends up in the dataset's ``gaps.csv``.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from hiball_graph import lepd
from hiball_graph.ceiling import CeilingLayout, nominal_map
from hiball_graph.device.controller import Controller, Gap
from hiball_graph.device.exposure import ExposureControl, ExposureOptions
from hiball_graph.device.journal import Journal
from hiball_graph.device.readings import average_burst, frame_readings
from hiball_graph.geometry import quat_from_rotation, rot_z
from hiball_graph.head import VIEW_SENSOR, HeadModel, head_from_dict, head_to_dict
from hiball_graph.resection import resect
from hiball_graph.visibility import build_index, visible_sightings

__all__ = [
    "JOURNAL_NAME",
    "CaptureError",
    "CaptureOptions",
    "PromptOperator",
    "StaticCapture",
    "Station",
    "check_resumable",
    "finalize_capture",
    "journal_state",
    "make_header",
    "plan_stations",
    "write_gaps_csv",
]

JOURNAL_NAME = "capture.journal"
JOURNAL_FORMAT = "hiball-capture-journal"
ORIENTATIONS_DEG = (0, 90, 180, 270)
N_STATIONS = 4
SEARCH_SIGMA = 0.05  # sensor units: sightings of the pose search against the nominal map
GAP_COLUMNS = ("t_start", "t_end", "cause", "lost", "pose_id", "led_id", "view", "detail")


class CaptureError(RuntimeError):
    """The capture cannot go on (a station whose pose cannot be found, a device lost)."""


@dataclass(frozen=True)
class CaptureOptions:
    """Settings of a static capture (module docstring)."""

    n_readings: int = 100
    exposure: ExposureOptions = field(
        default_factory=lambda: ExposureOptions(max_integration_s=800e-6)
    )
    search_limit: float = 1.6  # half-width (sensor units) of the square probed around the prior
    final_limit: float = 1.15  # ... around the estimated pose
    cone_half_angle_rad: float = math.radians(75.0)  # the LEDs' 65 deg + the map's tolerance
    min_search_sightings: int = 6
    retries: int = 3
    bar_spacing_m: float = 0.25
    min_valid_readings: int = 10

    def __post_init__(self) -> None:
        if self.n_readings < 2:
            raise ValueError("n_readings must be >= 2 (the sample sigma needs two readings)")
        if not (0.8 <= self.final_limit <= self.search_limit):
            raise ValueError("need 0.8 <= final_limit <= search_limit")


@dataclass(frozen=True)
class Station:
    """One head pose of the plan and the pose a nominal bar would give it (the search prior)."""

    pose_id: int
    bar_position: int
    station: int
    orientation_deg: int
    prior_R: np.ndarray
    prior_t: np.ndarray

    def to_dict(self) -> dict:
        return {
            "pose_id": self.pose_id,
            "bar_position": self.bar_position,
            "station": self.station,
            "orientation_deg": self.orientation_deg,
            "prior_R": np.asarray(self.prior_R).reshape(-1).tolist(),
            "prior_t": np.asarray(self.prior_t).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Station:
        return cls(
            int(d["pose_id"]),
            int(d["bar_position"]),
            int(d["station"]),
            int(d["orientation_deg"]),
            np.array(d["prior_R"], dtype=float).reshape(3, 3),
            np.array(d["prior_t"], dtype=float),
        )


def station_x(spacing_m: float) -> np.ndarray:
    """Station positions along the bar, m (centred), as the bar's known lengths are defined."""
    return (np.arange(N_STATIONS) - (N_STATIONS - 1) / 2.0) * spacing_m


def bar_lengths(spacing_m: float) -> list[tuple[int, int, float]]:
    """(station_a, station_b, known distance m) for every station pair of a nominal bar."""
    x = station_x(spacing_m)
    return [
        (a, b, float(abs(x[b] - x[a]))) for a in range(N_STATIONS) for b in range(a + 1, N_STATIONS)
    ]


def plan_stations(placements: np.ndarray, spacing_m: float = 0.25) -> list[Station]:
    """The 16 stations of each bar placement (x, y, yaw, z) (thesis order: orientation 0 at
    stations 1-4, then 90, 180, 270), with the pose of a perfect bar as the prior."""
    out = []
    x = station_x(spacing_m)
    for k, (px, py, yaw, z) in enumerate(np.asarray(placements, dtype=float)):
        R_wb = rot_z(yaw)
        for orient in ORIENTATIONS_DEG:
            for s in range(N_STATIONS):
                R = R_wb @ rot_z(np.radians(orient))
                t = np.array([px, py, z]) + R_wb @ np.array([x[s], 0.0, 0.0])
                out.append(Station(len(out), k, s, orient, R, t))
    return out


class PromptOperator:
    """A person: told on stderr where to mount the head, confirms with Enter on stdin."""

    def __init__(self, stream_in=None, stream_out=None) -> None:
        self.stdin = stream_in or sys.stdin
        self.stdout = stream_out or sys.stderr

    def mount(self, pose_id: int, bar_position: int, station: int, orientation_deg: int) -> None:
        print(
            f"mount the head: bar position {bar_position}, station {station + 1}, orientation "
            f"{orientation_deg} deg (pose {pose_id}); press Enter when it is steady",
            file=self.stdout,
            flush=True,
        )
        if not self.stdin.readline():
            raise CaptureError("no operator input (end of input): capture paused")

    def unmount(self) -> None:
        pass


def _gap_record(g: Gap, pose: int, attempt: int, led: int = -1, view: int = -1) -> dict:
    return {
        "type": "gap",
        "pose": pose,
        "attempt": attempt,
        "cause": g.cause,
        "t0": g.t_start_s if np.isfinite(g.t_start_s) else None,
        "t1": g.t_end_s if np.isfinite(g.t_end_s) else None,
        "lost": g.lost,
        "led": led,
        "view": view,
        "detail": g.detail,
    }


class StaticCapture:
    """Runs a campaign through a connected ``Controller`` (module docstring)."""

    def __init__(
        self,
        controller: Controller,
        operator,
        head: HeadModel,
        layout: CeilingLayout,
        stations: list[Station],
        journal: Journal,
        options: CaptureOptions | None = None,
        lepd_config: lepd.LepdConfig | None = None,
        progress=None,
    ) -> None:
        self.c = controller
        self.operator = operator
        self.head = head
        self.layout = layout
        self.stations = stations
        self.journal = journal
        self.options = options or CaptureOptions()
        self.cfg = lepd_config or lepd.LepdConfig(
            min_valid_readings=self.options.min_valid_readings
        )
        self.nominal = nominal_map(layout)
        self.index = build_index(self.nominal, layout)
        self.exposure = ExposureControl(controller.info, self.options.exposure)
        self.progress = progress or (lambda msg: None)
        self._pose = -1
        self._attempt = 0
        self.counts = {"sightings": 0, "rejected": 0, "retries": 0, "gaps": 0}

    # -- journal helpers -------------------------------------------------------------------------
    def _log_gaps(self, gaps: list[Gap], tag_info: dict | None = None) -> None:
        for g in gaps:
            led = view = -1
            if tag_info and g.tags:
                led, view = tag_info.get(g.tags[0], (-1, -1))
            self.journal.append(_gap_record(g, self._pose, self._attempt, led, view))
            self.counts["gaps"] += 1

    # -- device I/O ------------------------------------------------------------------------------
    def _read(self, pairs: list[tuple[int, int, int]], repeat: int) -> dict:
        """Read (led, view) pairs ``repeat`` times each (one burst per pair, on the view's
        sensor) at their current exposures; retry requests that lost frames. Returns
        {(led, view): (frames, exposure)} for the complete ones."""
        todo = list(pairs)
        out: dict = {}
        for attempt in range(self.options.retries + 1):
            if not todo:
                break
            if attempt:
                self.counts["retries"] += len(todo)
            e = self.c.new_entries(len(todo))
            exposures = []
            for i, (led, view) in enumerate(todo):
                ex = self.exposure.get(led, int(VIEW_SENSOR[view]))
                exposures.append(ex)
                cur, integ = ex.wire
                e[i]["led"], e[i]["sensor_mask"], e[i]["repeat"] = (
                    led,
                    1 << int(VIEW_SENSOR[view]),
                    repeat,
                )
                e[i]["current_ma10"], e[i]["integration_us"] = cur, integ
            tags = self.c.submit(e, keep_frames=True)
            info = {int(t): todo[i] for i, t in enumerate(tags)}
            by_tag = {int(t): i for i, t in enumerate(tags)}
            failed = []
            while self.c.pending:
                r = self.c.poll(0.05)
                self._log_gaps(r.gaps, info)
                for d in r.done:
                    i = by_tag.get(d.tag)
                    if i is None:
                        continue
                    if d.complete:
                        out[todo[i]] = (d.frames, exposures[i])
                    else:
                        failed.append(todo[i])
            r = self.c.drain()
            self._log_gaps(r.gaps, info)
            todo = failed
        for led, view in todo:
            self.journal.append(
                {
                    "type": "gap",
                    "pose": self._pose,
                    "attempt": self._attempt,
                    "cause": "abandoned",
                    "t0": None,
                    "t1": None,
                    "lost": repeat,
                    "led": led,
                    "view": view,
                    "detail": f"no complete reading after {self.options.retries} retries",
                }
            )
            self.counts["gaps"] += 1
        return out

    def _probe(self, pairs: list[tuple[int, int]]) -> dict:
        """One reading per (led, view); the exposure settles (up to 3 re-reads). Returns
        {(led, view): (u, v, sigma)} for pairs with a valid reading inside the sensor."""
        seen: dict = {}
        todo = list(pairs)
        for _ in range(4):
            if not todo:
                break
            got = self._read(todo, 1)
            again = []
            for (led, view), (frames, _ex) in got.items():
                fr = frame_readings(frames.data, self.cfg, self.c.info.nominal_integration_s)
                sensor = int(VIEW_SENSOR[view])
                bg = float(np.mean(frames.data["dark1"][0]))
                changed = self.exposure.update(
                    led, sensor, float(fr.peak[0]), float(fr.signal[0]), bool(fr.saturated[0]), bg
                )
                if fr.saturated[0]:
                    t = float(frames.time_s[0])
                    self.journal.append(
                        {
                            "type": "gap",
                            "pose": self._pose,
                            "attempt": self._attempt,
                            "cause": "saturated",
                            "t0": t,
                            "t1": t,
                            "lost": 1,
                            "led": led,
                            "view": view,
                            "detail": "probe reading saturated"
                            + ("; exposure lowered, read again" if changed else ""),
                        }
                    )
                    self.counts["gaps"] += 1
                if fr.valid[0] and abs(fr.u[0]) <= 1 and abs(fr.v[0]) <= 1 and not changed:
                    seen[(led, view)] = (float(fr.u[0]), float(fr.v[0]), float(fr.sigma[0]))
                elif changed:
                    again.append((led, view))
            todo = again
        return seen

    # -- pose search -------------------------------------------------------------------------------
    def _candidates(self, R, t, limit: float) -> list[tuple[int, int]]:
        vis = visible_sightings(
            self.head,
            R,
            t,
            self.nominal,
            self.layout,
            limit=limit,
            index=self.index,
            emission_half_angle_rad=self.options.cone_half_angle_rad,
        )
        # one candidate per (LED, sensor): the view whose prediction is nearest the centre
        best: dict = {}
        for led, view, uv in zip(vis.led_ids.tolist(), vis.views.tolist(), vis.uv, strict=True):
            key = (led, int(VIEW_SENSOR[view]))
            score = float(np.max(np.abs(uv)))
            if key not in best or score < best[key][1]:
                best[key] = (view, score)
        return sorted((led, v) for (led, _s), (v, _) in best.items())

    def _estimate_pose(self, R0: np.ndarray, t0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        o = self.options
        R, t = R0, t0
        for limit in (o.search_limit, o.final_limit):
            for widen in (1.0, 2.0):
                pairs = self._candidates(R, t, limit * widen)
                seen = self._probe(pairs)
                if len(seen) >= o.min_search_sightings:
                    break
            if len(seen) < o.min_search_sightings:
                raise CaptureError(
                    f"pose {self._pose}: only {len(seen)} LEDs answered around the expected pose; "
                    "is the head mounted where the plan says?"
                )
            keys = sorted(seen)
            views = np.array([v for _, v in keys])
            leds = np.array([led for led, _ in keys])
            uv = np.array([seen[k][:2] for k in keys])
            # weighted by the nominal map's tolerance (~10 mm at ~1.5 m = 0.05 sensor units),
            # which dominates the reading noise here
            sig = np.full(len(keys), SEARCH_SIGMA)
            res = resect(self.head, views, uv, sig, self.nominal[leds], initial=(R, t), huber_k=3.0)
            if not res.converged:
                raise CaptureError(f"pose {self._pose}: pose search failed ({res.message})")
            R, t = np.asarray(res.R), np.asarray(res.t)
        return R, t

    # -- one station ---------------------------------------------------------------------------------
    def _station(self, st: Station, prior: tuple[np.ndarray, np.ndarray]) -> tuple:
        o = self.options
        self.operator.mount(st.pose_id, st.bar_position, st.station, st.orientation_deg)
        R, t = self._estimate_pose(*prior)
        pairs = self._candidates(R, t, o.final_limit)
        seen = self._probe(pairs)
        bursts = self._read(sorted(seen), o.n_readings)
        rows = []
        for (led, view), (frames, ex) in sorted(
            bursts.items(), key=lambda kv: (kv[0][1], kv[0][0])
        ):
            order = np.argsort(frames.data["repeat"], kind="stable")
            data = frames.data[order]
            avg = average_burst(data, self.cfg)
            n_bad = o.n_readings - int(avg.n_used[0])
            t_first = float(frames.time_s[order][0])
            if n_bad:
                sat = int(
                    np.count_nonzero(
                        np.max(np.stack([data["dark1"], data["light"], data["dark2"]]), axis=(0, 2))
                        >= self.cfg.full_scale
                    )
                )
                cause = "saturated" if sat else "rejected"
                self.journal.append(
                    {
                        "type": "gap",
                        "pose": st.pose_id,
                        "attempt": self._attempt,
                        "cause": cause,
                        "t0": t_first,
                        "t1": float(frames.time_s[order][-1]),
                        "lost": n_bad,
                        "led": led,
                        "view": view,
                        "detail": f"{n_bad} of {o.n_readings} readings rejected ({sat} saturated)",
                    }
                )
                self.counts["gaps"] += 1
            ok = bool(avg.valid[0]) and abs(avg.u[0]) <= 1.0 and abs(avg.v[0]) <= 1.0
            if not ok:
                self.counts["rejected"] += 1
                continue
            rec = {
                "type": "sighting",
                "pose": st.pose_id,
                "attempt": self._attempt,
                "led": led,
                "view": view,
                "u": float(avg.u[0]),
                "v": float(avg.v[0]),
                "su": float(avg.sem_u[0]),
                "sv": float(avg.sem_v[0]),
                "n": int(avg.n_used[0]),
                "current_ma": ex.current_ma,
                "integration_s": ex.integration_s,
                "t": t_first,
            }
            self.journal.append(rec)
            rows.append(rec)
            self.counts["sightings"] += 1
        if len(rows) < 4:
            raise CaptureError(
                f"pose {st.pose_id}: only {len(rows)} sightings, cannot solve its pose"
            )
        views = np.array([r["view"] for r in rows], dtype=np.int64)
        leds = np.array([r["led"] for r in rows], dtype=np.int64)
        uv = np.array([[r["u"], r["v"]] for r in rows])
        sem = np.array([[r["su"], r["sv"]] for r in rows])
        # the vendor-tracker stand-in, exactly as the simulator computes it
        res = resect(self.head, views, uv, sem, self.nominal[leds], max_iter=50)
        if not np.all(np.isfinite(res.t)):
            raise CaptureError(f"pose {st.pose_id}: pose from the sightings failed ({res.message})")
        self.journal.append(
            {
                "type": "pose_end",
                "pose": st.pose_id,
                "attempt": self._attempt,
                "R": np.asarray(res.R).reshape(-1).tolist(),
                "t": np.asarray(res.t).tolist(),
                "n_sightings": len(rows),
            }
        )
        self.journal.sync()
        return np.asarray(res.R), np.asarray(res.t)

    def run(self, done: set[int], attempts: dict[int, int]) -> dict:
        """Measure every station not in ``done`` (pose ids committed by an earlier run)."""
        start = time.perf_counter()
        for st in self.stations:
            if st.pose_id in done:
                continue
            self._pose = st.pose_id
            self._attempt = attempts.get(st.pose_id, -1) + 1
            self.journal.append(
                {
                    "type": "pose_start",
                    "pose": st.pose_id,
                    "attempt": self._attempt,
                    "station": st.to_dict(),
                }
            )
            # prior: the station's pose on a nominal bar at the plan's placement
            self._station(st, (st.prior_R, st.prior_t))
            self.progress(
                f"pose {st.pose_id + 1}/{len(self.stations)}: {self.counts['sightings']} "
                f"sightings so far, {self.counts['gaps']} gap records "
                f"({time.perf_counter() - start:.0f} s)"
            )
        self.operator.unmount()
        return dict(self.counts)


# -- resume and finalize --------------------------------------------------------------------------
def journal_state(records: list[dict]) -> tuple[dict, set[int], dict[int, int]]:
    """(header, committed pose ids, last attempt per pose) of a journal's records."""
    header = records[0]
    done: set[int] = set()
    attempts: dict[int, int] = {}
    for r in records[1:]:
        if r["type"] == "pose_start":
            attempts[r["pose"]] = max(attempts.get(r["pose"], -1), r["attempt"])
            done.discard(r["pose"])
        elif r["type"] == "pose_end":
            done.add(r["pose"])
    return header, done, attempts


def make_header(
    dataset_id: str,
    created_by: str,
    head: HeadModel,
    layout: CeilingLayout,
    stations: list[Station],
    options: CaptureOptions,
    device: dict,
) -> dict:
    head_json = json.dumps(head_to_dict(head), indent=1)
    return {
        "format": JOURNAL_FORMAT,
        "version": 1,
        "dataset_id": dataset_id,
        "created_by": created_by,
        "layout": layout.to_dict(),
        "head_json": head_json,
        "head_sha256": hashlib.sha256(head_json.encode()).hexdigest(),
        "options": {
            **{k: v for k, v in asdict(options).items() if k != "exposure"},
            "exposure": asdict(options.exposure),
        },
        "stations": [s.to_dict() for s in stations],
        "device": device,
    }


def check_resumable(header: dict, new: dict, path: Path) -> None:
    """The journal must describe the same capture (plan, layout, head, readings)."""
    if header.get("format") != JOURNAL_FORMAT or header.get("version") != 1:
        raise ValueError(f"{path}, line 1: not a {JOURNAL_FORMAT} v1 journal")
    for key in ("layout", "head_sha256", "stations"):
        if header.get(key) != new.get(key):
            raise ValueError(
                f"{path}, line 1, field '{key}': differs from this capture's; resume with the "
                "same plan, layout and head model"
            )
    if header["options"]["n_readings"] != new["options"]["n_readings"]:
        raise ValueError(f"{path}, line 1, field 'options.n_readings': differs from --readings")


def write_gaps_csv(path: Path, gaps: list[dict]) -> None:
    """gaps.csv: one row per gap record (empty field = unknown)."""
    from hiball_graph.fileio import atomic_write_text

    atomic_write_text(path, gaps_csv_text(gaps))


def _cell(x) -> str:
    if x is None:
        return ""
    if isinstance(x, float):
        return repr(x) if np.isfinite(x) else ""
    s = str(x)
    if any(c in s for c in ',"\n'):
        s = '"' + s.replace('"', '""').replace("\n", " ") + '"'
    return s


def gaps_csv_text(gaps: list[dict]) -> str:
    lines = [",".join(GAP_COLUMNS)]
    for g in gaps:
        lines.append(
            ",".join(
                _cell(v)
                for v in (
                    g.get("t0"),
                    g.get("t1"),
                    g["cause"],
                    g["lost"],
                    g.get("pose", -1),
                    g.get("led", -1),
                    g.get("view", -1),
                    g.get("detail", ""),
                )
            )
        )
    return "\n".join(lines) + "\n"


def finalize_capture(journal_path: Path, out: Path, overwrite: bool = False) -> dict:
    """Write the campaign dataset ``out`` from a complete journal; returns a summary."""
    from hiball_graph.dataset import DatasetWriter

    records = Journal.read(journal_path)
    header, done, attempts = journal_state(records)
    stations = [Station.from_dict(s) for s in header["stations"]]
    missing = [s.pose_id for s in stations if s.pose_id not in done]
    if missing:
        raise CaptureError(
            f"{journal_path}: {len(missing)} stations not measured yet: resume first"
        )
    final = {p: attempts[p] for p in done}
    sightings = [
        r for r in records if r["type"] == "sighting" and final.get(r["pose"]) == r["attempt"]
    ]
    sightings.sort(key=lambda r: (r["pose"], r["view"], r["led"]))
    ends = {
        r["pose"]: r
        for r in records
        if r["type"] == "pose_end" and final.get(r["pose"]) == r["attempt"]
    }
    gaps = [r for r in records if r["type"] == "gap"]
    layout = CeilingLayout.from_dict(header["layout"])
    head_from_dict(json.loads(header["head_json"]), f"{journal_path} header")  # validates
    nominal = nominal_map(layout)
    n = len(sightings)
    col = lambda k, dt=float: np.array([r[k] for r in sightings], dtype=dt)  # noqa: E731
    pose_ids = np.array([s.pose_id for s in stations])
    R = np.array([np.array(ends[p]["R"]).reshape(3, 3) for p in pose_ids])
    t = np.array([ends[p]["t"] for p in pose_ids])
    q = quat_from_rotation(R)
    spacing = header["options"]["bar_spacing_m"]
    a, b, length = zip(*bar_lengths(spacing), strict=True)
    metadata = {
        "n_leds": layout.n_leds,
        "layout": layout.to_dict(),
        "n_readings": header["options"]["n_readings"],
        "bar_spacing_m": spacing,
        "initial_poses": "resection of each pose's averaged sightings on the nominal map",
        "capture": {
            "device": header["device"],
            "options": header["options"],
            "gaps": len(gaps),
            "rejected_sightings": sum(1 for g in gaps if g["cause"] == "rejected"),
            "stations_remeasured": sum(1 for p in final.values() if p > 0),
        },
    }
    with DatasetWriter(
        out, "campaign", header["dataset_id"], header["created_by"], overwrite=overwrite
    ) as w:
        w.set_metadata(metadata)
        w.add_table(
            "sightings",
            {
                "sighting_id": np.arange(n),
                "pose_id": col("pose", np.int64),
                "led_id": col("led", np.int64),
                "view": col("view", np.int64),
                "u": col("u"),
                "v": col("v"),
                "sigma_u": col("su"),
                "sigma_v": col("sv"),
                "n_readings": col("n", np.int64),
            },
        )
        w.add_table(
            "poses",
            {
                "pose_id": pose_ids,
                "bar_position": np.array([s.bar_position for s in stations]),
                "station": np.array([s.station for s in stations]),
                "orientation_deg": np.array([s.orientation_deg for s in stations]),
                "x": t[:, 0],
                "y": t[:, 1],
                "z": t[:, 2],
                "qw": q[:, 0],
                "qx": q[:, 1],
                "qy": q[:, 2],
                "qz": q[:, 3],
            },
        )
        w.add_table(
            "bar",
            {"station_a": np.array(a), "station_b": np.array(b), "length_m": np.array(length)},
        )
        w.add_table(
            "nominal_ceiling",
            {
                "led_id": np.arange(layout.n_leds),
                "x": nominal[:, 0],
                "y": nominal[:, 1],
                "z": nominal[:, 2],
            },
        )
        w.add_file("head", header["head_json"].encode(), "head.json")
        log = ["sighting_id,pose_id,led_id,view,t,current_ma,integration_s"]
        for i, r in enumerate(sightings):
            log.append(
                f"{i},{r['pose']},{r['led']},{r['view']},{r['t']!r},{r['current_ma']!r},"
                f"{r['integration_s']!r}"
            )
        w.add_file("capture_log", ("\n".join(log) + "\n").encode(), "capture_log.csv")
        if gaps:
            w.add_file("gaps", gaps_csv_text(gaps).encode(), "gaps.csv")
    return {"sightings": n, "poses": len(stations), "gaps": len(gaps), **metadata["capture"]}

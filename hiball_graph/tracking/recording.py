"""Recording a live stream into a trajectory dataset, crash-safe (``hiball record``).

``Recorder`` is a sighting sink of the live loop: every sighting (with its raw DLD phases, device
packet number, device time and exposure) and every gap goes to an append-only journal
(``device.journal``; fsynced every second) as it happens. ``finalize_recording`` turns the
journal into the normal dataset format, kind ``trajectory``:

- ``trajectory_sightings`` (t = device time, s) and ``dld_readings`` (the three phases of each
  sighting's reading), ``nominal_ceiling``, the head model (``head.json``) and the map the live
  tracker used (``ceiling.csv``);
- attachment ``frames.csv``: per sighting the device packet number, device time (us), LED current
  (0.1 mA), integration time (us) and the controller's status bits;
- attachment ``gaps.csv``: every gap (columns as for a capture, docs/controller_protocol.md).

After a crash the journal still holds every complete record; ``finalize_recording`` of that
journal gives the dataset up to the crash (``hiball record --finalize OUT``).
"""

from __future__ import annotations

import csv
import io
import math
import time
from pathlib import Path

import numpy as np

from hiball_graph import lepd
from hiball_graph.ceiling import CeilingLayout, nominal_map
from hiball_graph.device.controller import Gap
from hiball_graph.device.journal import Journal
from hiball_graph.tracking.live import LiveSighting

__all__ = [
    "JOURNAL_NAME",
    "Recorder",
    "finalize_recording",
    "make_header",
    "read_frames_log",
    "read_gaps",
]

JOURNAL_NAME = "record.journal"
JOURNAL_FORMAT = "hiball-record-journal"
FRAME_LOG_COLUMNS = ("sighting_id", "seq", "time_us", "current_ma10", "integration_us", "status")


def _gap_record(g: Gap) -> dict:
    return {
        "type": "gap",
        "cause": g.cause,
        "t0": g.t_start_s if math.isfinite(g.t_start_s) else None,
        "t1": g.t_end_s if math.isfinite(g.t_end_s) else None,
        "lost": g.lost,
        "pose": -1,
        "led": g.led,
        "view": g.view,
        "detail": g.detail,
    }


class Recorder:
    """Sighting sink writing the journal (module docstring)."""

    def __init__(self, journal: Journal, sync_every_s: float = 1.0) -> None:
        self.journal = journal
        self.sync_every_s = sync_every_s
        self._next_sync = time.monotonic() + sync_every_s
        self.n = 0

    @classmethod
    def create(cls, out: Path, header: dict) -> Recorder:
        out.mkdir(parents=True, exist_ok=True)
        return cls(
            Journal.create(out / JOURNAL_NAME, {"format": JOURNAL_FORMAT, "version": 1, **header})
        )

    def sighting(self, ls: LiveSighting) -> None:
        s = ls.sighting
        rec = {
            "type": "s",
            "t": s.t,
            "led": s.led_id,
            "view": s.view,
            "u": s.u,
            "v": s.v,
            "sg": s.sigma,
            "seq": ls.seq,
        }
        if ls.raw is not None:
            f = ls.raw
            rec["raw"] = [*f["dark1"].tolist(), *f["light"].tolist(), *f["dark2"].tolist()]
            rec["tus"] = int(f["time_us"])
            rec["cur"] = int(f["current_ma10"])
            rec["int"] = int(f["integration_us"])
            rec["st"] = int(f["status"])
        self.journal.append(rec)
        self.n += 1
        now = time.monotonic()
        if now >= self._next_sync:
            self.journal.sync()
            self._next_sync = now + self.sync_every_s

    def gap(self, g: Gap) -> None:
        self.journal.append(_gap_record(g))

    def close(self) -> None:
        self.journal.close()


def finalize_recording(journal_path: Path, out: Path, overwrite: bool = False) -> dict:
    """Write the trajectory dataset ``out`` from a recording journal; returns a summary."""
    from hiball_graph.dataset import DatasetWriter
    from hiball_graph.device.capture import gaps_csv_text

    records = Journal.read(journal_path)
    header = records[0]
    if header.get("format") != JOURNAL_FORMAT:
        raise ValueError(f"{journal_path}, line 1: not a {JOURNAL_FORMAT} journal")
    rows = [r for r in records if r["type"] == "s"]
    gaps = [r for r in records if r["type"] == "gap"]
    if not rows:
        raise ValueError(f"{journal_path}: no sightings were recorded")
    # sightings are recorded in device order; keep t non-decreasing (the format's rule)
    rows.sort(key=lambda r: r["t"])
    n = len(rows)
    layout = CeilingLayout.from_dict(header["layout"])
    nominal = nominal_map(layout)
    col = lambda k, dt=float: np.array([r[k] for r in rows], dtype=dt)  # noqa: E731
    has_raw = all("raw" in r for r in rows)
    with DatasetWriter(
        out, "trajectory", header["dataset_id"], header["created_by"], overwrite=overwrite
    ) as w:
        w.add_table(
            "trajectory_sightings",
            {
                "sighting_id": np.arange(n),
                "t": col("t"),
                "led_id": col("led", np.int64),
                "view": col("view", np.int64),
                "u": col("u"),
                "v": col("v"),
                "sigma": col("sg"),
            },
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
        if has_raw:
            raw = np.array([r["raw"] for r in rows], dtype=np.int64).reshape(n, 3, 4)
            cols = {
                "sighting_id": np.repeat(np.arange(n), 3),
                "reading": np.zeros(3 * n, dtype=np.int64),
                "phase": np.tile(np.array(["dark1", "light", "dark2"]), n),
            }
            flat = raw.reshape(3 * n, 4)
            for k, ch in enumerate(lepd.CHANNELS):
                cols[ch] = flat[:, k]
            w.add_table("dld_readings", cols)
            buf = io.StringIO()
            buf.write(",".join(FRAME_LOG_COLUMNS) + "\n")
            for i, r in enumerate(rows):
                buf.write(f"{i},{r['seq']},{r['tus']},{r['cur']},{r['int']},{r['st']}\n")
            w.add_file("frames", buf.getvalue().encode(), "frames.csv")
        w.add_file("head", header["head_json"].encode(), "head.json")
        if header.get("ceiling_csv"):
            w.add_file("ceiling", header["ceiling_csv"].encode(), "ceiling.csv")
        if gaps:
            w.add_file("gaps", gaps_csv_text(gaps).encode(), "gaps.csv")
        w.set_metadata(
            layout=layout.to_dict(),
            n_leds=layout.n_leds,
            raw_dld_available=has_raw,
            device=header.get("device", {}),
            recording=header.get("recording", {}),
            gaps=len(gaps),
        )
    return {
        "sightings": n,
        "gaps": len(gaps),
        "raw": has_raw,
        "span_s": rows[-1]["t"] - rows[0]["t"],
    }


def read_frames_log(dataset) -> np.ndarray | None:
    """frames.csv of a recorded dataset as a structured array (None if absent)."""
    if not dataset.has_file("frames"):
        return None
    text = dataset.read_file("frames").decode()
    reader = csv.reader(io.StringIO(text))
    head = next(reader)
    if tuple(head) != FRAME_LOG_COLUMNS:
        raise ValueError(f"{dataset.file_path('frames')}, line 1: unexpected columns {head}")
    data = np.array([[int(x) for x in row] for row in reader], dtype=np.int64).reshape(-1, 6)
    out = np.zeros(len(data), dtype=[(c, "<i8") for c in FRAME_LOG_COLUMNS])
    for k, c in enumerate(FRAME_LOG_COLUMNS):
        out[c] = data[:, k]
    return out


def read_gaps(dataset) -> list[Gap]:
    """gaps.csv of a dataset as Gap records ([] if absent)."""
    from hiball_graph.device.capture import GAP_COLUMNS

    if not dataset.has_file("gaps"):
        return []
    text = dataset.read_file("gaps").decode()
    reader = csv.reader(io.StringIO(text))
    head = next(reader)
    if tuple(head) != GAP_COLUMNS:
        raise ValueError(f"{dataset.file_path('gaps')}, line 1: unexpected columns {head}")
    out = []
    for n, row in enumerate(reader, start=2):
        try:
            t0 = float(row[0]) if row[0] else math.nan
            t1 = float(row[1]) if row[1] else math.nan
            out.append(
                Gap(row[2], t0, t1, math.nan, int(row[3]), (), row[7], int(row[5]), int(row[6]))
            )
        except (ValueError, IndexError) as exc:
            raise ValueError(f"{dataset.file_path('gaps')}, line {n}: {exc}") from None
    return out


def make_header(
    dataset_id: str,
    created_by: str,
    head_json: str,
    layout: CeilingLayout,
    ceiling_csv: str | None,
    device: dict,
    recording: dict,
) -> dict:
    return {
        "dataset_id": dataset_id,
        "created_by": created_by,
        "head_json": head_json,
        "layout": layout.to_dict(),
        "ceiling_csv": ceiling_csv,
        "device": device,
        "recording": recording,
    }

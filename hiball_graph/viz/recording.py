"""Rerun recordings of the reports: where they go (a file, a live viewer, both) and the pieces
every report shares (rerun 0.41; the only module besides the per-report ones that calls rerun).

``Recording(app_id, blueprint, live=None, record=True)`` opens a ``rerun.RecordingStream``
whose sinks are a private temporary file (``record``) and, with ``live``, a viewer: started by
``rerun.spawn`` (``LiveViewer("spawn")``) or an already running one reached over gRPC
(``LiveViewer("connect", url)``; ``rerun`` listens on ``rerun+http://127.0.0.1:9876/proxy`` by
default). The report logs as the work proceeds, so a live viewer shows it happening;
``save(path)`` flushes and moves the complete file to ``path`` (never a half file), ``close()``
drops it. The blueprint (the viewer's layout) is sent with the recording: it is stored in the
file and shown by the viewer when it opens it.

Also: ``view_annotations`` (class ids = views, labelled "view 07: lens 2 -> sensor 3") and
``markdown_table``.
"""

from __future__ import annotations

import os
import shutil
import socket
import tempfile
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

import numpy as np

__all__ = ["DEFAULT_URL", "LiveViewer", "Recording", "markdown_table", "view_annotations"]

DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
_SCHEMES = ("rerun", "rerun+http", "rerun+https")


@dataclass(frozen=True)
class LiveViewer:
    """A viewer to stream to while the work proceeds: ``mode`` "spawn" (start one, port 9876)
    or "connect" (``url``, default ``DEFAULT_URL``)."""

    mode: str
    url: str = DEFAULT_URL

    def __post_init__(self) -> None:
        if self.mode not in ("spawn", "connect"):
            raise ValueError(f"LiveViewer.mode: {self.mode!r} is not 'spawn' or 'connect'")
        u = urlparse(self.url)
        if u.scheme not in _SCHEMES or u.path != "/proxy" or not u.hostname:
            raise ValueError(
                f"viewer URL {self.url!r}: expected rerun+http://HOST:PORT/proxy "
                "(schemes rerun://, rerun+http://, rerun+https://)"
            )

    @property
    def address(self) -> tuple[str, int]:
        u = urlparse(self.url)
        default = 443 if u.scheme == "rerun+https" else 9876
        return u.hostname or "127.0.0.1", u.port or default

    def reachable(self, timeout_s: float = 2.0) -> bool:
        """A TCP connection to the viewer's address opens."""
        try:
            with socket.create_connection(self.address, timeout=timeout_s):
                return True
        except OSError:
            return False


def check_live(live: LiveViewer | None) -> None:
    """Refuse ``--connect URL`` before any work when nothing listens there (ValueError)."""
    if live is not None and live.mode == "connect" and not live.reachable():
        raise ValueError(f"--connect {live.url}: no rerun viewer or server listening there")


class Recording:
    """A rerun recording being made (module docstring). Use as a context manager: leaving it
    without ``save`` drops the file."""

    def __init__(
        self,
        application_id: str,
        blueprint=None,
        live: LiveViewer | None = None,
        record: bool = True,
    ) -> None:
        import rerun as rr

        self._dir = tempfile.mkdtemp(prefix="hiball-rrd-") if record else None
        self._file = None if self._dir is None else Path(self._dir) / "recording.rrd"
        self.live = live
        self.rec = rr.RecordingStream(application_id)
        sinks = []
        if self._file is not None:
            sinks.append(rr.FileSink(str(self._file)))
        if live is not None:
            if live.mode == "spawn":
                rr.spawn(port=live.address[1], connect=False, recording=self.rec)
            sinks.append(rr.GrpcSink(live.url))
        self.sinks = tuple(type(s).__name__ for s in sinks)
        if sinks:
            self.rec.set_sinks(*sinks, default_blueprint=blueprint)
        if blueprint is not None and live is not None:
            rr.send_blueprint(blueprint, recording=self.rec)  # show it now, not only on reset
        self._open = True

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _finish(self) -> None:
        if self._open:
            self._open = False
            try:
                self.rec.flush(timeout_sec=30.0)
            except RuntimeError:  # a live viewer gone: the file sink is still complete
                pass
            self.rec.disconnect()

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Finish the recording and move the file to ``path`` (through a hidden sibling)."""
        self._finish()
        if self._file is None:
            raise ValueError("Recording(record=False) has no file to save")
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp")
        shutil.copyfile(self._file, tmp)
        os.replace(tmp, path)
        return path

    def close(self) -> None:
        """Finish the recording and drop the temporary file."""
        self._finish()
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None


def view_annotations():
    """AnnotationContext: class id v = view v, labelled with its lens and sensor."""
    import rerun as rr

    from hiball_graph.head import VIEWS

    return rr.AnnotationContext(
        [
            rr.ClassDescription(
                info=rr.AnnotationInfo(id=v, label=f"view {v:02d}: lens {lens} -> sensor {sensor}")
            )
            for v, (lens, sensor) in enumerate(VIEWS)
        ]
    )


def markdown_table(header: list[str], rows: list[list]) -> str:
    """A markdown table (floats with 3 significant digits)."""

    def cell(x) -> str:
        if isinstance(x, float | np.floating):
            return "-" if not np.isfinite(x) else f"{x:.3g}"
        return str(x).replace("|", "/")

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


def log_head(rec, entity: str, head, boresight_m: float = 0.05) -> None:
    """Static drawing of a head model in its own frame H under ``entity`` (m): lens centres,
    each view's boresight from its lens (``boresight_m`` long, class id = view) and each sensor
    as a square in place: on its face at the nominal sensor distance along the calibrated
    sensor axis, edges along its calibrated u and v axes (nominal half-width)."""
    import rerun as rr

    from hiball_graph.head import HALF_WIDTH_M, N_VIEWS, SENSOR_DISTANCE_M

    rec.log(
        f"{entity}/lenses",
        rr.Points3D(
            head.lens_centres, radii=0.002, labels=[f"lens {k}" for k in range(6)], colors=[0, 0, 0]
        ),
        static=True,
    )
    axis = head.view_rotations[:, 2, :]  # camera z (boresight) in H
    rec.log(
        f"{entity}/boresights",
        rr.Arrows3D(
            origins=head.view_centres,
            vectors=boresight_m * axis,
            class_ids=np.arange(N_VIEWS),
            radii=0.0005,
        ),
        static=True,
    )
    R = head.sensor_rotations  # camera_from_head: rows are the sensor's u, v, normal in H
    c = -SENSOR_DISTANCE_M * R[:, 2, :]
    u, v = HALF_WIDTH_M * R[:, 0, :], HALF_WIDTH_M * R[:, 1, :]
    squares = [
        np.array([ci - ui - vi, ci + ui - vi, ci + ui + vi, ci - ui + vi, ci - ui - vi])
        for ci, ui, vi in zip(c, u, v)
    ]
    rec.log(
        f"{entity}/sensors",
        rr.LineStrips3D(squares, radii=0.0003, labels=[f"sensor {s}" for s in range(6)]),
        static=True,
    )
    rec.log(
        f"{entity}/sensor_axes",
        rr.Arrows3D(
            origins=np.repeat(c, 2, axis=0),
            vectors=np.stack([u, v], axis=1).reshape(-1, 3) * 1.5,
            colors=np.tile([[220, 40, 40], [40, 180, 40]], (6, 1)),
            radii=0.0002,
        ),
        static=True,
    )

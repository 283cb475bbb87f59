"""Watching a live track in the rerun viewer (the live tracker's rerun calls live here).

``LivePoseView`` is a pose sink of the live loop. It streams to the viewer ``--spawn`` starts or
the one ``--connect URL`` reaches (``viz.recording.LiveViewer``) and/or records to a file, logs
the map once (static) and then, at most ``rate_hz`` times a second, the head pose
(``world/head``, a transform with axes), a short trail (``world/trail``), the reported 1-sigma
(``plots/sigma_mm``, ``plots/sigma_deg``) on the timeline ``device_time`` (s), and gaps as
text (``events/gaps``). Rate-limited so that the viewer never slows the tracker (each log call
costs tens of microseconds).
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

from hiball_graph.viz.recording import Recording

__all__ = ["LivePoseView"]


class LivePoseView:
    """Pose sink for the rerun viewer (module docstring)."""

    def __init__(
        self,
        leds: np.ndarray,
        live=None,
        save: str | None = None,
        rate_hz: float = 30.0,
        trail: int = 300,
    ) -> None:
        import rerun as rr

        self.rr = rr
        self.recording = Recording("hiball_live", live=live, record=save is not None)
        self.save_path = save
        self.rec = self.recording.rec
        rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True, recording=self.rec)
        rr.log("world/head", rr.TransformAxes3D(0.15), static=True, recording=self.rec)
        rr.log(
            "world/leds",
            rr.Points3D(np.asarray(leds, dtype=np.float32), radii=0.004, colors=[255, 180, 40]),
            static=True,
            recording=self.rec,
        )
        self.period = 1.0 / rate_hz
        self._next = 0.0
        self._trail: deque = deque(maxlen=trail)
        self.logged = 0

    def pose(self, seq: int, e, flags: int) -> None:
        now = time.perf_counter()
        if now < self._next:
            return
        self._next = now + self.period
        rr, rec = self.rr, self.rec
        from hiball_graph.tracking.publish import quaternion

        q = quaternion(e.R)
        rr.set_time("device_time", duration=float(e.t), recording=rec)
        rr.log(
            "world/head",
            rr.Transform3D(
                translation=np.asarray(e.p, dtype=float),
                quaternion=rr.Quaternion(xyzw=[q[1], q[2], q[3], q[0]]),
            ),
            recording=rec,
        )
        self._trail.append(np.asarray(e.p, dtype=np.float32))
        if len(self._trail) > 1:
            rr.log(
                "world/trail", rr.LineStrips3D([np.array(self._trail)], radii=0.002), recording=rec
            )
        rr.log("plots/sigma_mm", rr.Scalars(float(np.linalg.norm(e.sigma_p)) * 1e3), recording=rec)
        rr.log(
            "plots/sigma_deg",
            rr.Scalars(float(np.degrees(np.linalg.norm(e.sigma_r)))),
            recording=rec,
        )
        self.logged += 1

    def gap(self, gap) -> None:
        rr = self.rr
        if np.isfinite(gap.t_start_s):
            rr.set_time("device_time", duration=float(gap.t_start_s), recording=self.rec)
        rr.log(
            "events/gaps",
            rr.TextLog(f"{gap.cause}: {gap.lost} lost. {gap.detail}"),
            recording=self.rec,
        )

    def close(self) -> None:
        if self.save_path:
            self.recording.save(self.save_path)
        else:
            self.recording.close()

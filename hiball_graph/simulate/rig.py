"""A simulated HiBall rig for ``--device sim[:SEED]``: ceiling, head, controller on a USB bus.

``static_rig`` builds a bar campaign's world (the same truth as ``hiball simulate campaign`` with
the same seed, bar positions and scene) and a simulated operator that mounts the head where the
capture asks; ``motion_rig`` builds a hand-held tracking world (the same ceiling, head and motion
as ``hiball simulate trajectory`` with the same seed and scene). Both put a ``SimController``
behind a ``SimUsbBackend``: the host talks to it through pyusb and ``device.usb.UsbTransport``
exactly as to hardware.

A ``scene`` (``simulate.scene.Scene``, ``--scene SIM_OUT``) is the world of an earlier simulation:
its true ceiling and true head (geometry and distortion) replace the ones the seed would draw,
its head model is the user's, and its LEDs' non-point coefficients (when its truth has them,
``simulate.led_emission``) are the LEDs' of both rigs; the seed still drives the motion, the
poses and the noise.

What the user of a rig gets (``user_head``) is what they would have in real life: the head model
(as ``hiball simulate`` writes it). A map is not given: the user brings one (``hiball
calibrate`` of a campaign of the same world, e.g. one captured through ``static_rig`` with the
same scene). A motion rig keeps a ``reference_map`` (the true map plus 0.05 mm of independent
noise, the reference of ``hiball simulate trajectory``'s truth) for benchmarks only: it is made
from the truth. The truth stays in the rig and is written only on request, into a separate truth
dataset (``write_truth``: the reference map goes there, labelled), for reports.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hiball_graph.ceiling import CeilingLayout
from hiball_graph.device.usb import DEFAULT_PID, DEFAULT_VID
from hiball_graph.head import HeadModel, nominal_head
from hiball_graph.simulate.controller import SimController
from hiball_graph.simulate.device_world import MotionWorld, StaticWorld
from hiball_graph.simulate.faults import FaultPlan
from hiball_graph.simulate.scene import Scene
from hiball_graph.simulate.usb_backend import SimUsbBackend

__all__ = ["SimOperator", "SimRig", "TruthErrorMeter", "motion_rig", "static_rig"]

CREATED_BY = "hiball simulated rig"


def _device_rng(seed: int, n_streams: int) -> np.random.Generator:
    """A stream independent of the simulator's: child n_streams of the seed's SeedSequence
    (children 0..n_streams-1 are the simulator's own streams)."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(n_streams + 1)[n_streams])


@dataclass
class SimRig:
    """A simulated rig; ``backend`` goes to ``usb.core.find(backend=...)``."""

    seed: int
    kind: str  # "static" or "motion"
    world: StaticWorld | MotionWorld
    firmware: SimController
    backend: SimUsbBackend
    layout: CeilingLayout
    user_head: HeadModel
    # motion rigs: (positions (n,3), sigma (n,3)) m, the true map + noise; benchmarks only
    reference_map: tuple[np.ndarray, np.ndarray] | None
    scene: Scene | None = None
    vid: int = DEFAULT_VID
    pid: int = DEFAULT_PID

    @property
    def serial(self) -> str:
        return self.firmware.info.serial

    def operator(self) -> SimOperator:
        if self.kind != "static":
            raise ValueError("only a static rig has a bar operator")
        return SimOperator(self.world)

    def write_truth(
        self,
        path: str | Path,
        dataset_id: str,
        pose_ids: np.ndarray | None = None,
        t_span: tuple[float, float] | None = None,
    ) -> None:
        """Truth dataset for a measurement dataset ``dataset_id`` written through this rig:
        static: the true poses ``pose_ids`` and the true ceiling; motion: the true trajectory
        over device times ``t_span`` (at 500 Hz) and the true ceiling."""
        if self.kind == "static":
            from hiball_graph.simulate.static import write_static_truth

            t = self.world.truth
            write_static_truth(
                path,
                t.options,
                dataset_id,
                CREATED_BY,
                t.true_R,
                t.true_t,
                t.true_leds,
                t.geometry,
                t.bar,
                pose_ids=pose_ids,
                true_distortion=t.distortion,
            )
            return
        _write_motion_truth(self, path, dataset_id, t_span)


class SimOperator:
    """The person who mounts the head on the bar: here, instantly and exactly."""

    def __init__(self, world: StaticWorld) -> None:
        self.world = world

    def mount(self, pose_id: int, bar_position: int, station: int, orientation_deg: int) -> None:
        self.world.mount(pose_id)

    def unmount(self) -> None:
        self.world.mount(-1)


def static_rig(
    seed: int,
    placements: tuple,
    layout: CeilingLayout | None = None,
    n_readings: int = 100,
    bar_spacing_m: float = 0.25,
    bar_imperfect: bool = True,
    head: str = "nominal",
    user_head_path: str | None = None,
    realtime: bool = False,
    faults: FaultPlan | None = None,
    progress=None,
    scene: Scene | None = None,
) -> SimRig:
    """A bar campaign rig (module docstring); ``placements`` are ``simulate.bar.BarPlacement``;
    ``scene``: the true ceiling and head of an earlier simulation (``layout`` None or the
    scene's)."""
    from hiball_graph.simulate.static import STREAMS, StaticOptions, static_truth

    layout = scene.check_layout(layout) if scene is not None else layout or CeilingLayout()
    opts = StaticOptions(
        layout=layout,
        kind="campaign",
        placements=tuple(placements),
        n_readings=n_readings,
        bar_spacing_m=bar_spacing_m,
        bar_imperfect=bar_imperfect,
        head=head,
        seed=seed,
        user_head_path=user_head_path,
        scene=scene,
    )
    truth = static_truth(opts, progress)
    world = StaticWorld(truth, _device_rng(seed, len(STREAMS)))
    firmware = SimController(
        world, serial=f"SIM-{seed}", realtime=realtime, faults=faults, fault_seed=seed
    )
    backend = SimUsbBackend(firmware, DEFAULT_VID, DEFAULT_PID)
    return SimRig(seed, "static", world, firmware, backend, layout, truth.head_model, None, scene)


def motion_rig(
    seed: int,
    layout: CeilingLayout | None = None,
    hold_s: float = 3.0,
    realtime: bool = True,
    faults: FaultPlan | None = None,
    depth_m: float = 1.5,
    stationary: bool = False,
    scene: Scene | None = None,
) -> SimRig:
    """A hand-held tracking rig (module docstring); ``scene``: the true ceiling and head of an
    earlier simulation (``layout`` None or the scene's)."""
    from hiball_graph.simulate.ceiling_truth import simulated_real_ceiling
    from hiball_graph.simulate.trajectory import STREAMS, TrajectoryOptions, make_motion

    opts = TrajectoryOptions(seed=seed, depth_m=depth_m, stationary=stationary)
    seqs = np.random.SeedSequence(seed).spawn(len(STREAMS))
    rngs = {name: np.random.default_rng(s) for name, s in zip(STREAMS, seqs, strict=True)}
    if scene is not None:
        layout = scene.check_layout(layout)
        leds_true = scene.true_leds
        model, distortion, user_head = (
            scene.true_pinhole,
            scene.true_head.distortion,
            scene.user_head,
        )
    else:
        layout = layout or CeilingLayout()
        leds_true = simulated_real_ceiling(layout, rngs["ceiling"])
        model, distortion = nominal_head(), None
        user_head = model
    motion = make_motion(opts, layout, rngs["motion"])
    ref = leds_true + opts.map_sigma_m * rngs["map"].standard_normal(leds_true.shape)
    ref_sigma = np.full(leds_true.shape, max(opts.map_sigma_m, 1e-9))
    led_k, normal = None, 0.0
    if scene is not None and scene.emission.active:  # the scene's non-point LEDs
        led_k, normal = scene.led_k, scene.emission.normal_m
    world = MotionWorld(
        motion,
        leds_true,
        layout,
        _device_rng(seed, len(STREAMS)),
        hold_s,
        model,
        opts.lepd_config,
        distortion,
        led_k,
        normal,
    )
    firmware = SimController(
        world, serial=f"SIM-{seed}", realtime=realtime, faults=faults, fault_seed=seed
    )
    backend = SimUsbBackend(firmware, DEFAULT_VID, DEFAULT_PID)
    return SimRig(
        seed, "motion", world, firmware, backend, layout, user_head, (ref, ref_sigma), scene
    )


def _write_motion_truth(rig: SimRig, path, dataset_id: str, t_span) -> None:
    import tempfile

    from hiball_graph.dataset import DatasetWriter, write_ceiling_csv
    from hiball_graph.geometry import quat_from_rotation
    from hiball_graph.simulate.head_truth import nominal_true_head, true_head_metadata
    from hiball_graph.simulate.trajectory import REFERENCE_MAP_NOTE

    world: MotionWorld = rig.world
    lo, hi = t_span if t_span is not None else (0.0, 1.0)
    t = np.arange(math.floor(lo * 500), math.ceil(hi * 500) + 1) / 500.0
    tm = world.motion_time(t)
    R = world.motion.rotation(tm)
    p, v = world.motion.position(tm)
    rate = world.motion_rate(t)[:, None]
    v = v * rate
    w = world.motion.body_rate(tm) * rate
    q = quat_from_rotation(R)
    leds = world.leds_true
    ids = np.arange(len(leds))
    true_head = rig.scene.true_head if rig.scene is not None else nominal_true_head()
    extra = true_head_metadata(true_head)
    if rig.scene is not None:
        extra["scene"] = rig.scene.metadata()
    with (
        tempfile.TemporaryDirectory() as scratch,
        DatasetWriter(
            path, "truth", f"{dataset_id}-truth", CREATED_BY, measurement_dataset_id=dataset_id
        ) as wr,
    ):
        ref, ref_sigma = rig.reference_map
        reference = Path(scratch) / "reference_ceiling.csv"
        write_ceiling_csv(reference, ids, ref, ref_sigma)
        wr.add_file("reference_ceiling", reference, "reference_ceiling.csv")
        wr.add_table(
            "truth_trajectory",
            {
                "t": t,
                "x": p[:, 0],
                "y": p[:, 1],
                "z": p[:, 2],
                "qw": q[:, 0],
                "qx": q[:, 1],
                "qy": q[:, 2],
                "qz": q[:, 3],
                "vx": v[:, 0],
                "vy": v[:, 1],
                "vz": v[:, 2],
                "wx": w[:, 0],
                "wy": w[:, 1],
                "wz": w[:, 2],
            },
        )
        wr.add_table(
            "truth_ceiling",
            {"led_id": ids, "x": leds[:, 0], "y": leds[:, 1], "z": leds[:, 2]},
        )
        wr.set_metadata(
            layout=rig.layout.to_dict(),
            n_leds=rig.layout.n_leds,
            seed=rig.seed,
            hold_s=world.hold_s,
            reference_ceiling=REFERENCE_MAP_NOTE,
            **extra,
        )


class TruthErrorMeter:
    """A pose sink of the live loop that scores every published pose against a motion rig's
    truth, in constant memory: poses are buffered ``batch`` at a time and compared in one
    vectorized call; only sums are kept. Position error |p - p_true| (m), orientation error
    |log(R^T R_true)| (rad); poses before ``settle_s`` after the first are not counted (the
    tracker's start). Poses whose flags have ``split_flag`` (the live loop's predicted poses)
    are scored apart (``summary()['flagged']``)."""

    network = False

    def __init__(
        self, rig: SimRig, settle_s: float = 0.5, batch: int = 256, split_flag: int = 0
    ) -> None:
        if rig.kind != "motion":
            raise ValueError("only a motion rig has a trajectory to score against")
        self.rig = rig
        self.settle_s = settle_s
        self.split_flag = split_flag
        self.flagged = (
            TruthErrorMeter(rig, settle_s, batch) if split_flag else None
        )  # the flagged poses' meter
        self._t = np.empty(batch)
        self._p = np.empty((batch, 3))
        self._R = np.empty((batch, 3, 3))
        self._k = 0
        self._t0 = math.nan
        self.n = 0
        self.sum_sq_pos = 0.0
        self.sum_sq_rot = 0.0
        self.max_pos = 0.0

    def pose(self, seq: int, e, flags: int) -> None:
        if flags & self.split_flag:
            self.flagged.pose(seq, e, 0)
            return
        if not math.isfinite(self._t0):
            self._t0 = float(e.t)
        if e.t < self._t0 + self.settle_s:
            return
        k = self._k
        self._t[k], self._p[k], self._R[k] = e.t, e.p, e.R
        self._k = k + 1
        if self._k == len(self._t):
            self._flush()

    def _flush(self) -> None:
        from hiball_graph.geometry import so3_log

        k = self._k
        if k == 0:
            return
        R_true, p_true = self.rig.world.pose(self._t[:k])
        e_pos = np.linalg.norm(self._p[:k] - p_true, axis=1)
        e_rot = np.linalg.norm(so3_log(np.swapaxes(self._R[:k], 1, 2) @ R_true), axis=1)
        self.n += k
        self.sum_sq_pos += float(np.sum(e_pos**2))
        self.sum_sq_rot += float(np.sum(e_rot**2))
        self.max_pos = max(self.max_pos, float(e_pos.max()))
        self._k = 0

    def gap(self, gap) -> None:
        pass

    def close(self) -> None:
        self._flush()
        if self.flagged is not None:
            self.flagged.close()

    def summary(self) -> dict:
        """RMS and max position error (mm), RMS orientation error (deg), poses scored; with
        ``split_flag``, the same of the flagged poses under 'flagged' when there are any."""
        self._flush()
        out = {}
        if self.flagged is not None and (self.flagged.n or self.flagged._k):
            out["flagged"] = self.flagged.summary()
        if self.n == 0:
            return {"poses": 0, **out}
        return {
            **out,
            "poses": self.n,
            "rms_pos_mm": math.sqrt(self.sum_sq_pos / self.n) * 1e3,
            "max_pos_mm": self.max_pos * 1e3,
            "rms_rot_deg": math.degrees(math.sqrt(self.sum_sq_rot / self.n)),
            "settle_s": self.settle_s,
        }

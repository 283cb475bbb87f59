"""A simulated HiBall rig for ``--device sim[:SEED]``: ceiling, head, controller on a USB bus.

``static_rig`` builds a bar campaign's world (the same truth as ``hiball simulate campaign`` with
the same seed and bar positions) and a simulated operator that mounts the head where the
capture asks; ``motion_rig`` builds a hand-held tracking world (the same ceiling and motion as
``hiball simulate trajectory`` with the same seed). Both put a ``SimController`` behind a
``SimUsbBackend``: the host talks to it through pyusb and ``device.usb.UsbTransport`` exactly as
to hardware.

What the user of a rig gets (``user_head``, ``user_map``) is what they would have in real life:
the head model (the true head's pinhole model, as ``hiball simulate`` writes it) and, for
tracking, a calibrated map (the true map plus 0.05 mm of calibration noise, the one ``hiball
simulate trajectory`` attaches). The truth stays in the rig and is written only on request, into
a separate truth dataset (``write_truth``), for reports.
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
from hiball_graph.simulate.usb_backend import SimUsbBackend

__all__ = ["SimOperator", "SimRig", "motion_rig", "static_rig"]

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
    user_map: tuple[np.ndarray, np.ndarray] | None  # (positions (n,3), sigma (n,3)) or None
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
) -> SimRig:
    """A bar campaign rig (module docstring); ``placements`` are ``simulate.bar.BarPlacement``."""
    from hiball_graph.simulate.static import STREAMS, StaticOptions, static_truth

    layout = layout or CeilingLayout()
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
    )
    truth = static_truth(opts, progress)
    world = StaticWorld(truth, _device_rng(seed, len(STREAMS)))
    firmware = SimController(
        world, serial=f"SIM-{seed}", realtime=realtime, faults=faults, fault_seed=seed
    )
    backend = SimUsbBackend(firmware, DEFAULT_VID, DEFAULT_PID)
    return SimRig(seed, "static", world, firmware, backend, layout, truth.head_model, None)


def motion_rig(
    seed: int,
    layout: CeilingLayout | None = None,
    hold_s: float = 3.0,
    realtime: bool = True,
    faults: FaultPlan | None = None,
    depth_m: float = 1.5,
    stationary: bool = False,
) -> SimRig:
    """A hand-held tracking rig (module docstring)."""
    from hiball_graph.simulate.ceiling_truth import simulated_real_ceiling
    from hiball_graph.simulate.trajectory import STREAMS, TrajectoryOptions, make_motion

    layout = layout or CeilingLayout()
    opts = TrajectoryOptions(seed=seed, depth_m=depth_m, stationary=stationary)
    seqs = np.random.SeedSequence(seed).spawn(len(STREAMS))
    rngs = {name: np.random.default_rng(s) for name, s in zip(STREAMS, seqs, strict=True)}
    leds_true = simulated_real_ceiling(layout, rngs["ceiling"])
    motion = make_motion(opts, layout, rngs["motion"])
    cal = leds_true + opts.map_sigma_m * rngs["map"].standard_normal(leds_true.shape)
    cal_sigma = np.full(leds_true.shape, max(opts.map_sigma_m, 1e-9))
    model = nominal_head()
    world = MotionWorld(
        motion, leds_true, layout, _device_rng(seed, len(STREAMS)), hold_s, model, opts.lepd_config
    )
    firmware = SimController(
        world, serial=f"SIM-{seed}", realtime=realtime, faults=faults, fault_seed=seed
    )
    backend = SimUsbBackend(firmware, DEFAULT_VID, DEFAULT_PID)
    return SimRig(seed, "motion", world, firmware, backend, layout, model, (cal, cal_sigma))


def _write_motion_truth(rig: SimRig, path, dataset_id: str, t_span) -> None:
    from hiball_graph.dataset import DatasetWriter
    from hiball_graph.geometry import quat_from_rotation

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
    with DatasetWriter(
        path, "truth", f"{dataset_id}-truth", CREATED_BY, measurement_dataset_id=dataset_id
    ) as wr:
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
            {"led_id": np.arange(len(leds)), "x": leds[:, 0], "y": leds[:, 1], "z": leds[:, 2]},
        )
        wr.set_metadata(
            layout=rig.layout.to_dict(),
            n_leds=rig.layout.n_leds,
            seed=rig.seed,
            hold_s=world.hold_s,
        )

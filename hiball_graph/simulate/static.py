"""Static campaigns: bar calibration campaigns and validation sets (thesis §4.2-4.3, docs/system.md: calibration, validation, defaults).

Truth first, then noise, one seeded stream per source (``numpy.random.SeedSequence.spawn``):
1. truth: the real ceiling (``ceiling_truth``), the true head, the bar and its defects, the true
   head poses (bar placements, or random validation poses);
2. which LEDs each view sees from each true pose (``visibility``), on the true ceiling;
3. measurements: ideal (u, v) through the true head, then ``lepd.measure_sightings`` (100 DLD
   readings per sighting, averaged, with their standard error);
4. initial pose guesses as the vendor tracker would report them (docs/system.md: defaults): each pose solved from
   its own sightings against the *nominal* map with the head model the user has (``resection``).

Everything is returned in memory (``StaticSimulation``); ``write_static_datasets`` writes the
measurement dataset and, apart, the truth dataset.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hiball_graph import lepd
from hiball_graph.ceiling import CeilingLayout, nominal_map
from hiball_graph.geometry import quat_from_rotation
from hiball_graph.head import (
    VIEW_LENS,
    HeadGeometry,
    HeadModel,
    head_to_dict,
    load_head,
    model_from_geometry,
)
from hiball_graph.output import new_run_id
from hiball_graph.resection import resect
from hiball_graph.simulate.bar import (
    Bar,
    BarImperfections,
    BarPlacement,
    bar_head_poses,
    edge_positions,
    make_bar,
    planned_positions,
    random_validation_poses,
    thesis_positions,
)
from hiball_graph.simulate.ceiling_truth import simulated_real_ceiling
from hiball_graph.simulate.head_change import HeadChange, changed_head
from hiball_graph.simulate.head_truth import (
    Distortion,
    TrueHead,
    nominal_true_head,
    true_head_metadata,
)
from hiball_graph.simulate.led_emission import LedEmission, apparent_truth
from hiball_graph.simulate.output import MEASUREMENTS, TRUTH, simulation_output
from hiball_graph.simulate.scene import Scene
from hiball_graph.visibility import Sightings, visible_sightings_batch

STREAMS = ("ceiling", "head", "bar", "placement", "poses", "lepd", "emission")


@dataclass(frozen=True)
class StaticOptions:
    """Options of a static simulation (defaults: docs/system.md: ceiling, calibration, defaults)."""

    layout: CeilingLayout = field(default_factory=CeilingLayout)
    kind: str = "campaign"  # "campaign" (bar) or "validation"
    n_bar_positions: int = 22  # campaign: 14, 22 or 27 predefined positions (design "thesis")
    design: str = "thesis"  # "thesis" (predefined sets) or "planned" (hiball_graph.planning)
    placements: tuple[BarPlacement, ...] = ()  # explicit bar positions (override n_bar_positions)
    validation: str = "random"  # validation: "random" (1000 poses) or "bar" (15 edge positions)
    n_random_poses: int = 1000
    head_depth_m: float = 1.35  # head below the ceiling during campaigns (docs/system.md: defaults)
    validation_depth_m: float = 1.5
    bar_spacing_m: float = 0.250
    bar_imperfect: bool = True
    n_readings: int = 100
    intensity: float = 1.0
    head: str = "nominal"  # true head: "nominal" or "perturbed"
    seed: int = 0
    user_head_path: str | None = None  # head model the user has; None: the true pinhole model
    # true head = that of a goniometer simulation (its truth dir); overrides `head` (docs/system.md: intrinsics)
    true_head_path: str | None = None
    lepd_config: lepd.LepdConfig = field(default_factory=lepd.LepdConfig)
    # the world of an earlier simulation (``simulate.scene``): its true ceiling, true head and
    # user head model replace the ones this seed would draw; the layout must be the scene's
    scene: Scene | None = None
    # beyond the thesis (docs/led_model.md, docs/head_refinement.md): LEDs that are not points,
    # and a head that changed after its goniometer calibration (both off by default)
    emission: LedEmission = field(default_factory=LedEmission)
    head_change: HeadChange = field(default_factory=HeadChange)

    def __post_init__(self) -> None:
        if self.kind not in ("campaign", "validation"):
            raise ValueError(f"kind must be 'campaign' or 'validation', not {self.kind!r}")
        if self.validation not in ("random", "bar"):
            raise ValueError(f"validation must be 'random' or 'bar', not {self.validation!r}")
        if self.n_random_poses < 1:
            raise ValueError("n_random_poses must be >= 1")
        if not self.bar_spacing_m > 0:
            raise ValueError(f"bar_spacing_m must be > 0, not {self.bar_spacing_m}")
        if not (self.head_depth_m > 0 and self.validation_depth_m > 0):
            raise ValueError("head_depth_m and validation_depth_m must be > 0")
        if self.n_readings < 2:
            raise ValueError("n_readings must be >= 2 (the sample sigma needs two readings)")
        if self.design not in ("thesis", "planned"):
            raise ValueError(f"design must be 'thesis' or 'planned', not {self.design!r}")
        if self.head not in ("nominal", "perturbed"):
            raise ValueError(f"head must be 'nominal' or 'perturbed', not {self.head!r}")
        if self.true_head_path is not None and self.head != "nominal":
            raise ValueError(
                "true_head_path (--head-truth-from) replaces head (--head-truth): leave it nominal"
            )
        if self.scene is not None:
            self.scene.check_layout(self.layout)
            if self.true_head_path is not None or self.head != "nominal":
                raise ValueError(
                    "the scene fixes the true head: leave out --head-truth / --head-truth-from"
                )
            if self.head_change.active and self.scene.head_change.active:
                raise ValueError(
                    "the scene's true head changed already (its truth's head_change): leave out "
                    "--head-change"
                )

    @property
    def true_head_change(self) -> HeadChange:
        """The true head's change: this simulation's, else its scene's (inactive: none)."""
        if self.head_change.active or self.scene is None:
            return self.head_change
        return self.scene.head_change


@dataclass(frozen=True)
class StaticSimulation:
    """A simulated static campaign: measurements and, apart, the truth."""

    options: StaticOptions
    # what the user has
    head_model: HeadModel  # the head model written with the measurements
    nominal_leds: np.ndarray  # (n, 3)
    pose_bar_position: np.ndarray  # (P,) -1 when not on a bar
    pose_station: np.ndarray  # (P,)
    pose_orientation_deg: np.ndarray  # (P,)
    initial_R: np.ndarray  # (P, 3, 3) vendor-tracker guesses on the nominal map
    initial_t: np.ndarray  # (P, 3)
    bar_lengths: list[tuple[int, int, float]]
    sighting_pose: np.ndarray  # (N,)
    sighting_led: np.ndarray  # (N,)
    sighting_view: np.ndarray  # (N,)
    uv: np.ndarray  # (N, 2) averaged measurements
    sem: np.ndarray  # (N, 2) standard errors of the means
    n_readings: np.ndarray  # (N,)
    # truth
    true_leds: np.ndarray  # (n, 3)
    true_geometry: HeadGeometry
    true_R: np.ndarray  # (P, 3, 3)
    true_t: np.ndarray  # (P, 3)
    bar: Bar | None
    dropped_sightings: int  # rejected by the LEPD (too dark, saturated)
    true_distortion: Distortion = field(default_factory=Distortion.none)
    true_pinhole: HeadModel | None = None  # after the head change, when there is one
    true_led_k: np.ndarray | None = None  # (n,) non-point coefficients (m), when active


def _changed(pinhole: HeadModel, distortion: Distortion, change: HeadChange):
    """(changed pinhole model, measure function) of a true head after ``change``
    (``simulate.head_change``): its lens centres and sensor rotations changed, its
    calibrations and its distortion (a function of the ideal sensor point) kept."""
    from hiball_graph.head import project_head

    changed = changed_head(pinhole, change, "true head pinhole model, changed after the goniometer")

    def measure(views, p_H):
        uv = project_head(changed, views, p_H).uv
        return uv if distortion.is_identity else distortion.apply(views, uv)

    return changed, measure


def _apparent_sightings(
    options: StaticOptions,
    pinhole: HeadModel,
    R: np.ndarray,
    t: np.ndarray,
    leds: np.ndarray,
    led_k: np.ndarray,
) -> tuple[Sightings, np.ndarray]:
    """Visibility and the points seen when LEDs are not points (``simulate.led_emission``):
    candidates from the physical positions with a margin on the usable square, then every
    candidate's apparent point projected and held to the usable square. Returns the sightings
    (uv, depth of the apparent points) and the apparent points (N, 3)."""
    from hiball_graph.head import project

    emission = options.emission
    lim = pinhole.usable_limit
    margin = 4.0 * float(np.max(pinhole.fx)) * emission.max_offset_m(led_k) / 0.5
    cand = visible_sightings_batch(pinhole, R, t, leds, options.layout, limit=lim + margin)
    Ri, ti = R[cand.pose_index], t[cand.pose_index]
    lens_W = np.einsum("nij,nj->ni", Ri, pinhole.view_centres[cand.views]) + ti
    axis = np.array([0.0, 0.0, -1.0])
    a = apparent_truth(leds[cand.led_ids], lens_W, axis, led_k[cand.led_ids], emission.normal_m)
    pr = project(pinhole, cand.views, Ri, ti, a)
    ok = (pr.depth > 0) & np.all(np.abs(pr.uv) <= lim, axis=1)
    seen = Sightings(cand.pose_index[ok], cand.led_ids[ok], cand.views[ok], pr.uv[ok], pr.depth[ok])
    return seen, a[ok]


def _true_head(options: StaticOptions, rng: np.random.Generator) -> TrueHead:
    """The true head: the scene's, a goniometer simulation's, perturbed, or nominal."""
    if options.scene is not None:
        return options.scene.true_head
    if options.true_head_path is not None:
        from hiball_graph.simulate.head_truth import load_goniometer_truth

        gonio = load_goniometer_truth(options.true_head_path)
        return TrueHead(gonio.geometry, gonio.distortion)
    if options.head == "perturbed":
        from hiball_graph.simulate.head_truth import perturbed_head

        return perturbed_head(rng)
    return nominal_true_head()


def _true_ceiling(options: StaticOptions, rng: np.random.Generator) -> np.ndarray:
    """True LED positions: the scene's, or drawn from the 'ceiling' stream."""
    if options.scene is not None:
        return options.scene.true_leds
    return simulated_real_ceiling(options.layout, rng)


def _true_poses(
    options: StaticOptions, bar: Bar | None, rngs: dict, head_model: HeadModel | None = None
) -> tuple:
    layout = options.layout
    extent = layout.extent_m()
    if options.kind == "validation" and options.validation == "random":
        R, t = random_validation_poses(
            rngs["poses"], extent, options.n_random_poses, depth_m=options.validation_depth_m
        )
        n = len(t)
        minus = -np.ones(n, dtype=np.int64)
        return R, t, minus, minus.copy(), minus.copy()
    if options.placements:
        placements = list(options.placements)
    elif options.kind == "validation":
        placements = edge_positions(extent, -options.validation_depth_m)
    elif options.design == "planned":
        # planned on the nominal map with the head the user has, never on the truth
        placements = planned_positions(
            layout,
            head_model,
            -options.head_depth_m,
            options.n_bar_positions,
            options.bar_spacing_m,
        )
    else:
        placements = thesis_positions(extent, -options.head_depth_m, options.n_bar_positions)
    Rs, ts, bp, st, orient = [], [], [], [], []
    for k, placement in enumerate(placements):
        R, t, s, o = bar_head_poses(bar, placement, rngs["placement"])
        Rs.append(R)
        ts.append(t)
        bp.append(np.full(len(t), k))
        st.append(s)
        orient.append(o)
    return (
        np.concatenate(Rs),
        np.concatenate(ts),
        np.concatenate(bp),
        np.concatenate(st),
        np.concatenate(orient),
    )


@dataclass(frozen=True)
class StaticTruth:
    """Steps 1-2 of a static simulation (module docstring): the truth, the visible set and the
    ideal measurements, plus the still unused 'lepd' random stream. ``simulate_static`` turns it
    into measurements; the simulated controller (``simulate.controller``) serves the same raw
    readings through the device protocol."""

    options: StaticOptions
    rngs: dict
    true_leds: np.ndarray
    geometry: HeadGeometry
    measure: object  # (views, p_H) -> measured (u, v) through the true head
    true_pinhole: HeadModel
    head_model: HeadModel
    bar: Bar | None
    true_R: np.ndarray
    true_t: np.ndarray
    bar_position: np.ndarray
    station: np.ndarray
    orientation_deg: np.ndarray
    seen: object  # visibility.Sightings on the true ceiling, sorted by pose, view, LED
    uv_true: np.ndarray  # (N, 2) what the LEPD would measure without noise
    distance: np.ndarray  # (N,) LED to lens centre, m
    distortion: Distortion = field(default_factory=Distortion.none)  # of the true head
    led_k: np.ndarray | None = None  # (n,) true non-point coefficients (m), when active


def static_truth(options: StaticOptions, progress=None) -> StaticTruth:
    """Truth, visibility and noise-free measurements (steps 1-2), ``progress(step)`` between."""
    say = progress or (lambda step: None)
    seeds = np.random.SeedSequence(options.seed).spawn(len(STREAMS))
    rngs = {name: np.random.default_rng(s) for name, s in zip(STREAMS, seeds, strict=True)}
    layout = options.layout

    scene_k = None
    if options.scene is not None:
        emission, scene_k = options.scene.led_emission(options.emission)
        options = dataclasses.replace(options, emission=emission)

    say("truth: ceiling, head, bar, poses")
    true_leds = _true_ceiling(options, rngs["ceiling"])
    true_head = _true_head(options, rngs["head"])
    geometry, measure = true_head.geometry, true_head.measure
    true_pinhole = model_from_geometry(geometry, description="true head pinhole model (simulation)")
    change = options.true_head_change
    if change.active:
        true_pinhole, measure = _changed(true_pinhole, true_head.distortion, change)
    if scene_k is None:
        led_k = options.emission.coefficients(layout.n_leds, rngs["emission"])
    else:
        led_k = scene_k.copy()
    head_model = load_head(options.user_head_path) if options.user_head_path else true_pinhole
    if options.scene is not None and not options.user_head_path:
        head_model = options.scene.user_head
    bar = None
    if options.kind == "campaign" or options.validation == "bar" or options.placements:
        imperfections = BarImperfections() if options.bar_imperfect else BarImperfections.perfect()
        bar = make_bar(rngs["bar"], options.bar_spacing_m, imperfections)
    true_R, true_t, bar_pos, station, orient = _true_poses(options, bar, rngs, head_model)

    say(f"visibility: {len(true_t)} poses x 26 views")
    if options.emission.active:
        seen, p_W = _apparent_sightings(options, true_pinhole, true_R, true_t, true_leds, led_k)
    else:
        seen = visible_sightings_batch(true_pinhole, true_R, true_t, true_leds, layout)
        p_W = true_leds[seen.led_ids]
    R = true_R[seen.pose_index]
    p_H = np.einsum("nji,nj->ni", R, p_W - true_t[seen.pose_index])
    uv_true = measure(seen.views, p_H)
    distance = np.linalg.norm(p_H - true_pinhole.lens_centres[VIEW_LENS[seen.views]], axis=1)
    return StaticTruth(
        options,
        rngs,
        true_leds,
        geometry,
        measure,
        true_pinhole,
        head_model,
        bar,
        true_R,
        true_t,
        bar_pos,
        station,
        orient,
        seen,
        uv_true,
        distance,
        true_head.distortion,
        led_k if options.emission.active else None,
    )


def simulate_static(options: StaticOptions, progress=None) -> StaticSimulation:
    """Simulate a campaign or validation set; ``progress(step: str)`` is called between stages."""
    say = progress or (lambda step: None)
    truth = static_truth(options, progress)
    options = truth.options  # a scene's non-point LEDs included
    rngs, layout, seen = truth.rngs, options.layout, truth.seen
    uv_true, distance = truth.uv_true, truth.distance
    true_R, true_t, bar = truth.true_R, truth.true_t, truth.bar
    head_model, true_leds, geometry = truth.head_model, truth.true_leds, truth.geometry
    bar_pos, station, orient = truth.bar_position, truth.station, truth.orientation_deg

    say(f"measurements: {len(seen.led_ids)} sightings x {options.n_readings} DLD readings")
    avg = lepd.measure_sightings(
        uv_true[:, 0],
        uv_true[:, 1],
        distance,
        np.full(len(distance), options.intensity),
        options.n_readings,
        rngs["lepd"],
        options.lepd_config,
    )
    keep = avg.valid & (np.abs(avg.u) <= 1.0) & (np.abs(avg.v) <= 1.0)
    uv = np.stack([avg.u, avg.v], axis=1)[keep]
    sem = np.stack([avg.sem_u, avg.sem_v], axis=1)[keep]
    sighting_pose = seen.pose_index[keep]
    sighting_led = seen.led_ids[keep]
    sighting_view = seen.views[keep]

    say("initial guesses: resection of every pose on the nominal map")
    nominal = nominal_map(layout)
    initial_R, initial_t = vendor_pose_guesses(
        head_model, nominal, sighting_pose, sighting_led, sighting_view, uv, sem, len(true_t)
    )
    return StaticSimulation(
        options=options,
        head_model=head_model,
        nominal_leds=nominal,
        pose_bar_position=bar_pos,
        pose_station=station,
        pose_orientation_deg=orient,
        initial_R=initial_R,
        initial_t=initial_t,
        bar_lengths=bar.known_lengths() if bar is not None else [],
        sighting_pose=sighting_pose,
        sighting_led=sighting_led,
        sighting_view=sighting_view,
        uv=uv,
        sem=sem,
        n_readings=avg.n_used[keep].astype(np.int64),
        true_leds=true_leds,
        true_geometry=geometry,
        true_R=true_R,
        true_t=true_t,
        bar=bar,
        dropped_sightings=int(np.count_nonzero(~keep)),
        true_distortion=truth.distortion,
        true_pinhole=truth.true_pinhole,
        true_led_k=truth.led_k,
    )


def vendor_pose_guesses(
    head_model: HeadModel,
    leds: np.ndarray,
    sighting_pose: np.ndarray,
    sighting_led: np.ndarray,
    views: np.ndarray,
    uv: np.ndarray,
    sem: np.ndarray,
    n_poses: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Each pose solved from its own sightings on a map (homography, then refinement)."""
    order = np.argsort(sighting_pose, kind="stable")
    bounds = np.searchsorted(sighting_pose[order], np.arange(n_poses + 1))
    R0 = np.empty((n_poses, 3, 3))
    t0 = np.empty((n_poses, 3))
    for i in range(n_poses):
        idx = order[bounds[i] : bounds[i + 1]]
        if len(idx) < 4:
            raise ValueError(f"pose {i} has only {len(idx)} sightings: cannot solve its pose")
        result = resect(
            head_model, views[idx], uv[idx], sem[idx], leds[sighting_led[idx]], max_iter=50
        )
        if not np.all(np.isfinite(result.t)):
            raise ValueError(f"pose {i}: the vendor-tracker stand-in failed ({result.message})")
        R0[i], t0[i] = result.R, result.t
    return R0, t0


def expected_leds_per_pose(sim: StaticSimulation) -> np.ndarray:
    """Distinct LEDs sighted per pose (the thesis saw about 150)."""
    counts = np.zeros(len(sim.true_t), dtype=np.int64)
    pairs = np.unique(np.stack([sim.sighting_pose, sim.sighting_led], axis=1), axis=0)
    np.add.at(counts, pairs[:, 0], 1)
    return counts


def _pose_columns(R: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
    q = quat_from_rotation(R)
    return {
        "x": t[:, 0],
        "y": t[:, 1],
        "z": t[:, 2],
        "qw": q[:, 0],
        "qx": q[:, 1],
        "qy": q[:, 2],
        "qz": q[:, 3],
    }


def write_static_datasets(
    sim: StaticSimulation, out: str | Path, dataset_id: str, overwrite: bool = False
) -> Path:
    """Write ``out/measurements`` (what a real campaign records) and ``out/truth``, both or
    neither (``simulation_output``); the measurements' id is ``dataset_id`` plus a run nonce."""
    from hiball_graph import __version__
    from hiball_graph.dataset import DatasetWriter

    opts = sim.options
    n_poses = len(sim.true_t)
    pose_ids = np.arange(n_poses)
    metadata = {
        "n_leds": opts.layout.n_leds,
        "layout": opts.layout.to_dict(),
        "seed": opts.seed,
        "streams": list(STREAMS),
        "n_readings": opts.n_readings,
        "intensity": opts.intensity,
        "head_depth_m": opts.head_depth_m if opts.kind == "campaign" else opts.validation_depth_m,
        "bar_spacing_m": opts.bar_spacing_m,
        "validation": opts.validation if opts.kind == "validation" else None,
        "dropped_sightings": sim.dropped_sightings,
        "initial_poses": "resection of each pose on the nominal map (vendor-tracker stand-in)",
    }
    created_by = f"hiball simulate {opts.kind} (hiball-graph {__version__})"
    dataset_id = new_run_id(dataset_id)
    with simulation_output(
        out, overwrite, inputs=(opts.user_head_path, opts.true_head_path)
    ) as tmp:
        with DatasetWriter(tmp / MEASUREMENTS, opts.kind, dataset_id, created_by) as w:
            w.set_metadata(metadata)
            w.add_table(
                "sightings",
                {
                    "sighting_id": np.arange(len(sim.sighting_led)),
                    "pose_id": sim.sighting_pose,
                    "led_id": sim.sighting_led,
                    "view": sim.sighting_view,
                    "u": sim.uv[:, 0],
                    "v": sim.uv[:, 1],
                    "sigma_u": sim.sem[:, 0],
                    "sigma_v": sim.sem[:, 1],
                    "n_readings": sim.n_readings,
                },
            )
            w.add_table(
                "poses",
                {
                    "pose_id": pose_ids,
                    "bar_position": sim.pose_bar_position,
                    "station": sim.pose_station,
                    "orientation_deg": sim.pose_orientation_deg,
                    **_pose_columns(sim.initial_R, sim.initial_t),
                },
            )
            if sim.bar_lengths:
                a, b, length = zip(*sim.bar_lengths, strict=True)
                w.add_table(
                    "bar",
                    {
                        "station_a": np.array(a),
                        "station_b": np.array(b),
                        "length_m": np.array(length),
                    },
                )
            n = opts.layout.n_leds
            w.add_table(
                "nominal_ceiling",
                {
                    "led_id": np.arange(n),
                    "x": sim.nominal_leds[:, 0],
                    "y": sim.nominal_leds[:, 1],
                    "z": sim.nominal_leds[:, 2],
                },
            )
            w.add_file(
                "head", json.dumps(head_to_dict(sim.head_model), indent=1).encode(), "head.json"
            )
        write_static_truth(
            tmp / TRUTH,
            opts,
            dataset_id,
            created_by,
            sim.true_R,
            sim.true_t,
            sim.true_leds,
            sim.true_geometry,
            sim.bar,
            true_distortion=sim.true_distortion,
            true_model=sim.true_pinhole if opts.true_head_change.active else None,
            led_k=sim.true_led_k,
        )
    return Path(out)


def write_static_truth(
    path: str | Path,
    opts: StaticOptions,
    dataset_id: str,
    created_by: str,
    true_R: np.ndarray,
    true_t: np.ndarray,
    true_leds: np.ndarray,
    true_geometry: HeadGeometry,
    bar: Bar | None,
    pose_ids: np.ndarray | None = None,
    overwrite: bool = False,
    true_distortion: Distortion | None = None,
    true_model: HeadModel | None = None,
    led_k: np.ndarray | None = None,
) -> None:
    """The truth dataset of a static campaign (poses ``pose_ids``, default all) at ``path``.
    With ``true_distortion`` the true head (geometry and distortion) is recorded, so that the
    output can be a scene (``simulate.scene``); without it, it cannot. ``true_model``: the true
    pinhole model when it is not that of ``true_geometry`` (a head changed after the goniometer;
    the recorded geometry is the head before the change, which ``head_change`` reproduces);
    ``led_k``: the true non-point coefficients (metadata)."""
    from hiball_graph.dataset import DatasetWriter

    pose_ids = np.arange(len(true_t)) if pose_ids is None else np.asarray(pose_ids)
    n = opts.layout.n_leds
    truth_meta = {
        "true_head": opts.head if opts.true_head_path is None else "goniometer truth",
        "bar_imperfect": opts.bar_imperfect,
    }
    if opts.true_head_path is not None:
        truth_meta["true_head_source"] = str(opts.true_head_path)
    if true_distortion is not None:
        truth_meta.update(true_head_metadata(TrueHead(true_geometry, true_distortion)))
    if opts.scene is not None:
        truth_meta["true_head"] = "scene"
        truth_meta["scene"] = opts.scene.metadata()
    if opts.emission.active:
        truth_meta["led_emission"] = opts.emission.to_dict(led_k)
    if opts.true_head_change.active:
        truth_meta["head_change"] = opts.true_head_change.to_dict(
            model_from_geometry(true_geometry)
        )
    if bar is not None:
        truth_meta["bar"] = {
            "station_x_m": bar.station_x_m.tolist(),
            "station_yaw_rad": bar.station_yaw_rad.tolist(),
            "station_tilt_rad": bar.station_tilt_rad.tolist(),
            "imperfections": bar.imperfections.to_dict(),
        }
    with DatasetWriter(
        path,
        "truth",
        f"{dataset_id}-truth",
        created_by,
        measurement_dataset_id=dataset_id,
        overwrite=overwrite,
    ) as w:
        w.set_metadata(truth_meta)
        w.add_table(
            "truth_poses",
            {"pose_id": pose_ids, **_pose_columns(true_R[pose_ids], true_t[pose_ids])},
        )
        w.add_table(
            "truth_ceiling",
            {
                "led_id": np.arange(n),
                "x": true_leds[:, 0],
                "y": true_leds[:, 1],
                "z": true_leds[:, 2],
            },
        )
        if true_model is None:
            true_model = model_from_geometry(true_geometry, description="true head (simulation)")
        w.add_file(
            "head_truth",
            json.dumps(head_to_dict(true_model), indent=1).encode(),
            "head_truth.json",
        )

"""Input of the ceiling calibration: one static campaign, in memory (docs/system.md: calibration, thesis §4.2).

``CampaignData`` is deliberately narrow: the head model, the ceiling layout, the vendor's nominal
map (the initial guess), the static poses with their initial guesses (solved by the vendor
tracker on the nominal map, docs/system.md: defaults) and bar metadata, the bar's known station distances, and
the averaged sightings with their standard errors. Sightings hold *ideal* (u, v), i.e. already
through the head's correction tables (``campaign_from_dataset`` does it).

Frames and units: W is the ceiling frame of the nominal map (docs/system.md: frames), metres; poses are
world_from_head (R, t); (u, v) normalized LEPD units. Stations are 0..3 (the thesis's 1..4);
orientation_deg is 0/90/180/270, or -1 with bar_position = station = -1 for poses off the bar.

``campaign_from_dataset`` reads a measurement dataset of kind "campaign" (or "validation"),
format of ``datasets/README.md``; it never reads a truth dataset.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from hiball_graph.bar import bar_lengths_from_table
from hiball_graph.ceiling import CeilingLayout
from hiball_graph.geometry import rotation_from_quat
from hiball_graph.head import N_VIEWS, HeadModel


class CampaignError(ValueError):
    """A campaign is inconsistent; the message names the field (and the row, 0-based)."""


def _bad_row(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


@dataclass(frozen=True)
class CampaignData:
    """A static calibration campaign (see module docstring). P poses, N sightings, n LEDs."""

    head: HeadModel
    layout: CeilingLayout
    nominal_leds: np.ndarray  # (n, 3) m, indexed by LED id
    pose_ids: np.ndarray  # (P,) int, ids as in the dataset
    initial_R: np.ndarray  # (P, 3, 3) world_from_head
    initial_t: np.ndarray  # (P, 3) m
    bar_position: np.ndarray  # (P,) int, -1 off the bar
    station: np.ndarray  # (P,) int 0..3, -1 off the bar
    orientation_deg: np.ndarray  # (P,) int 0/90/180/270, -1 off the bar
    bar_lengths: dict[tuple[int, int], float]  # {(station_a, station_b): m}, a < b
    pose_index: np.ndarray  # (N,) int, index into the pose arrays (not the pose id)
    led_id: np.ndarray  # (N,) int
    view: np.ndarray  # (N,) int 0..25
    uv: np.ndarray  # (N, 2) ideal (table-corrected) measurements
    sigma: np.ndarray  # (N, 2) standard errors of the means
    sighting_ids: np.ndarray = field(default=None)  # (N,) int, ids as in the dataset
    source: str = "<memory>"

    def __post_init__(self) -> None:
        def arr(name, dtype, shape_tail):
            a = np.array(getattr(self, name), dtype=dtype)
            if a.shape[1:] != shape_tail:
                raise CampaignError(f"{self.source}: CampaignData.{name} has shape {a.shape}")
            object.__setattr__(self, name, a)
            return a

        n = self.layout.n_leds
        nominal = arr("nominal_leds", float, (3,))
        if nominal.shape[0] != n or not np.all(np.isfinite(nominal)):
            raise CampaignError(
                f"{self.source}: nominal_leds must be finite ({n}, 3) for the layout, got "
                f"{nominal.shape}"
            )
        P = len(arr("pose_ids", np.int64, ()))
        for name, tail, dt in (
            ("initial_R", (3, 3), float),
            ("initial_t", (3,), float),
            ("bar_position", (), np.int64),
            ("station", (), np.int64),
            ("orientation_deg", (), np.int64),
        ):
            if len(arr(name, dt, tail)) != P:
                raise CampaignError(
                    f"{self.source}: {name} has {len(getattr(self, name))} rows, pose_ids {P}"
                )
        if len(np.unique(self.pose_ids)) != P:
            raise CampaignError(f"{self.source}: pose_ids are not unique")
        R = self.initial_R
        bad = np.max(np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)), axis=(1, 2)) > 1e-6
        if P and np.any(bad):
            raise CampaignError(f"{self.source}: initial_R[{_bad_row(bad)}] is not a rotation")
        on_bar = self.bar_position >= 0
        bad = on_bar & ~np.isin(self.station, (0, 1, 2, 3))
        bad |= on_bar & ~np.isin(self.orientation_deg, (0, 90, 180, 270))
        if np.any(bad):
            raise CampaignError(f"{self.source}: pose row {_bad_row(bad)}: bad station/orientation")
        lengths = {}
        for (a, b), length in dict(self.bar_lengths).items():
            a, b = int(a), int(b)
            if not (0 <= a < b <= 3) or not np.isfinite(length) or length <= 0:
                raise CampaignError(f"{self.source}: bar length ({a}, {b}) = {length} is invalid")
            lengths[(a, b)] = float(length)
        object.__setattr__(self, "bar_lengths", lengths)
        N = len(arr("pose_index", np.int64, ()))
        for name, tail, dt in (
            ("led_id", (), np.int64),
            ("view", (), np.int64),
            ("uv", (2,), float),
            ("sigma", (2,), float),
        ):
            if len(arr(name, dt, tail)) != N:
                raise CampaignError(
                    f"{self.source}: {name} has {len(getattr(self, name))} rows, pose_index {N}"
                )
        if self.sighting_ids is None:
            object.__setattr__(self, "sighting_ids", np.arange(N, dtype=np.int64))
        elif len(arr("sighting_ids", np.int64, ())) != N:
            raise CampaignError(f"{self.source}: sighting_ids has the wrong length")
        for name, mask in (
            ("pose_index", (self.pose_index < 0) | (self.pose_index >= P)),
            ("led_id", (self.led_id < 0) | (self.led_id >= n)),
            ("view", (self.view < 0) | (self.view >= N_VIEWS)),
            ("uv", ~np.all(np.isfinite(self.uv), axis=1)),
            ("sigma", ~np.all(np.isfinite(self.sigma) & (self.sigma > 0), axis=1)),
        ):
            if np.any(mask):
                i = _bad_row(mask)
                raise CampaignError(
                    f"{self.source}: sighting row {i} (id {self.sighting_ids[i]}), field "
                    f"{name!r}: {getattr(self, name)[i]} is out of range"
                )

    @property
    def n_poses(self) -> int:
        return len(self.pose_ids)

    @property
    def n_sightings(self) -> int:
        return len(self.led_id)

    @property
    def n_leds(self) -> int:
        return self.layout.n_leds


def campaign_from_dataset(
    dataset, head: HeadModel | None = None, kinds: tuple[str, ...] = ("campaign", "validation")
) -> CampaignData:
    """Build a ``CampaignData`` from a loaded measurement dataset (or a path to one).

    ``head`` overrides the dataset's ``head.json``. Measured (u, v) are mapped to ideal ones with
    the head's correction tables, at the distance from the initial pose to the nominal LED.
    """
    from hiball_graph.dataset import load_dataset
    from hiball_graph.inputs import dataset_head

    if isinstance(dataset, str | os.PathLike):
        dataset = load_dataset(dataset, expected_kind=kinds)
    src = str(dataset.path)
    if head is None:
        if not dataset.has_file("head"):
            raise CampaignError(f"{src}: no head.json attachment; give --head FILE")
        head = dataset_head(dataset)
    layout_dict = dataset.metadata.get("layout")
    if not isinstance(layout_dict, dict):
        raise CampaignError(f"{src}/manifest.json, field 'metadata.layout': missing")
    try:
        layout = CeilingLayout.from_dict(layout_dict)
    except (KeyError, TypeError, ValueError) as exc:
        raise CampaignError(f"{src}/manifest.json, field 'metadata.layout': {exc}") from None
    if not dataset.has_table("nominal_ceiling"):
        raise CampaignError(f"{src}: no nominal_ceiling table (the initial guess of the map)")
    nc = dataset.table("nominal_ceiling")
    ids = nc["led_id"]
    if len(ids) != layout.n_leds or not np.array_equal(np.sort(ids), np.arange(layout.n_leds)):
        raise CampaignError(
            f"{src}/nominal_ceiling.csv, field 'led_id': must list LEDs 0..{layout.n_leds - 1}"
        )
    nominal = np.empty((layout.n_leds, 3))
    nominal[ids] = np.column_stack([nc["x"], nc["y"], nc["z"]])

    poses = dataset.table("poses")
    pose_ids = poses["pose_id"]
    R0 = rotation_from_quat(np.column_stack([poses[k] for k in ("qw", "qx", "qy", "qz")]))
    t0 = np.column_stack([poses["x"], poses["y"], poses["z"]])

    lengths = bar_lengths_from_table(dataset.table("bar")) if dataset.has_table("bar") else {}

    s = dataset.table("sightings")
    order = np.argsort(pose_ids)
    pos = np.searchsorted(pose_ids[order], s["pose_id"])
    pos = np.clip(pos, 0, max(len(pose_ids) - 1, 0))
    ok = len(pose_ids) > 0 and np.all(pose_ids[order][pos] == s["pose_id"])
    if len(s["pose_id"]) and not ok:
        bad = pose_ids[order][pos] != s["pose_id"]
        i = _bad_row(bad)
        raise CampaignError(
            f"{src}/sightings.csv, line {i + 2}, field 'pose_id': {s['pose_id'][i]} is not in "
            "poses.csv"
        )
    pose_index = order[pos] if len(s["pose_id"]) else np.zeros(0, dtype=np.int64)
    led = s["led_id"]
    if np.any(led >= layout.n_leds):
        i = _bad_row(led >= layout.n_leds)
        raise CampaignError(
            f"{src}/sightings.csv, line {i + 2}, field 'led_id': {led[i]} >= "
            f"{layout.n_leds} LEDs of the layout"
        )
    uv_meas = np.column_stack([s["u"], s["v"]]) if len(led) else np.zeros((0, 2))
    dist = np.linalg.norm(nominal[led] - t0[pose_index], axis=1) if len(led) else np.zeros(0)
    uv = head.ideal_from_measured(s["view"], uv_meas, dist) if len(led) else uv_meas
    sigma = np.column_stack([s["sigma_u"], s["sigma_v"]]) if len(led) else np.zeros((0, 2))
    return CampaignData(
        head=head,
        layout=layout,
        nominal_leds=nominal,
        pose_ids=pose_ids,
        initial_R=R0,
        initial_t=t0,
        bar_position=poses["bar_position"],
        station=poses["station"],
        orientation_deg=poses["orientation_deg"],
        bar_lengths=lengths,
        pose_index=pose_index,
        led_id=led,
        view=s["view"],
        uv=uv,
        sigma=sigma,
        sighting_ids=s["sighting_id"],
        source=src,
    )

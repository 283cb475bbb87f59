"""Scenes: simulate under the very ceiling and head of an earlier simulation.

A scene is the world of one ``hiball simulate`` output ``OUT``: the installed (true) LED
positions of ``OUT/truth`` (table ``truth_ceiling``), the true head recorded in its metadata
(physical geometry and distortion, ``head_truth.true_head_metadata``; and, when the head
changed after its goniometer calibration, that change: ``simulate.head_change``, recorded as
metadata ``head_change``; and LEDs that are not points, ``simulate.led_emission``, recorded as
metadata ``led_emission`` with every LED's coefficient), the ceiling layout and the head model the user has (``OUT/measurements``: ``metadata.layout`` and ``head.json``).
``hiball simulate campaign|validation|trajectory --scene OUT`` reads them from there, so a
validation set or a tracking stream lives under the ceiling a campaign calibrates, whatever the
seeds (the seeds still drive everything else: poses, motion, noise).

Only simulators use this module: it reads truth.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hiball_graph.ceiling import CeilingLayout
from hiball_graph.head import HeadModel, model_from_geometry
from hiball_graph.simulate.head_change import HeadChange, changed_head
from hiball_graph.simulate.head_truth import TrueHead, true_head_from_metadata
from hiball_graph.simulate.led_emission import LedEmission

__all__ = ["Scene", "load_scene"]


@dataclass(frozen=True)
class Scene:
    """The world of a simulation: layout, true LEDs (n_leds, 3) m in W, true head, the user's
    head model, and where it was read (``source``, the two dataset ids)."""

    layout: CeilingLayout
    true_leds: np.ndarray
    true_head: TrueHead
    user_head: HeadModel
    source: str
    measurement_id: str
    truth_id: str
    # the true head's change after its goniometer calibration (inactive: none); the recorded
    # geometry is the head before the change
    head_change: HeadChange = field(default_factory=HeadChange)
    # LEDs that are not points (``simulate.led_emission``; inactive: points) and each LED's
    # true coefficient k_j (n_leds,) m, as the scene's truth recorded them
    emission: LedEmission = field(default_factory=LedEmission)
    led_k: np.ndarray | None = None

    def __post_init__(self) -> None:
        leds = np.asarray(self.true_leds, dtype=float)
        if leds.shape != (self.layout.n_leds, 3) or not np.all(np.isfinite(leds)):
            raise ValueError(
                f"{self.source}: the true ceiling has shape {leds.shape}, the layout "
                f"{self.layout.n_leds} LEDs"
            )
        object.__setattr__(self, "true_leds", leds)
        if self.emission.active:
            k = np.asarray(self.led_k, dtype=float).reshape(-1)
            if k.shape != (self.layout.n_leds,) or not np.all(np.isfinite(k)):
                raise ValueError(
                    f"{self.source}: the scene's LEDs are not points but its truth does not give "
                    f"one finite coefficient per LED ({k.size} for {self.layout.n_leds} LEDs)"
                )
            object.__setattr__(self, "led_k", k)
        elif self.led_k is not None:
            raise ValueError(f"{self.source}: per-LED coefficients for point LEDs")

    def led_emission(self, requested: LedEmission) -> tuple[LedEmission, np.ndarray | None]:
        """(emission, per-LED k or None) of a simulation in this scene that asked for
        ``requested``: the scene's LEDs when they are not points (the same k_j, not drawn
        again), else ``requested`` (None: draw from it). ``ValueError`` when both are set."""
        if not self.emission.active:
            return requested, None
        if requested.active:
            raise ValueError(
                f"{self.source}: the scene's LEDs are not points already (its truth's "
                "led_emission): leave out --led-k / --led-k-spread / --led-normal"
            )
        return self.emission, self.led_k

    @property
    def true_pinhole(self) -> HeadModel:
        """Pinhole model of the true geometry (its projection is the ray-plane measurement),
        after the scene's head change when there is one."""
        model = model_from_geometry(self.true_head.geometry, description="true head (scene)")
        if not self.head_change.active:
            return model
        return changed_head(model, self.head_change, "true head (scene), changed")

    def metadata(self) -> dict:
        """What a truth dataset simulated in this scene records of it."""
        return {
            "source": self.source,
            "measurement_dataset_id": self.measurement_id,
            "truth_dataset_id": self.truth_id,
        }

    def check_layout(self, layout: CeilingLayout | None) -> CeilingLayout:
        """The scene's layout; ``ValueError`` if an explicitly requested ``layout`` differs."""
        if layout is not None and layout != self.layout:
            raise ValueError(
                f"{self.source}: the scene's ceiling is {_describe(self.layout)}, not "
                f"{_describe(layout)}: leave --rows/--strips out with --scene"
            )
        return self.layout


def _describe(layout: CeilingLayout) -> str:
    return f"{layout.n_rows} rows x {layout.strips_per_row} strips ({layout.n_leds} LEDs)"


def load_scene(path: str | os.PathLike[str]) -> Scene:
    """The scene of a simulation output ``path`` (``OUT``, or ``OUT/measurements`` with
    ``OUT/truth`` beside it). ``ValueError`` (one line naming the file) when there is no truth,
    no true ceiling, no recorded true head or no layout, or when truth and measurements do not
    belong together."""
    from hiball_graph.dataset import check_truth, load_dataset, resolve_dataset
    from hiball_graph.inputs import dataset_head

    root = Path(path)
    if root.name == "truth" and (root.parent / "measurements" / "manifest.json").exists():
        root = root.parent  # OUT/truth names the simulation too
    meas_dir, truth_dir = resolve_dataset(root)
    if truth_dir is None:
        raise ValueError(
            f"{path}: no truth dataset beside the measurements ({Path(meas_dir).parent}/truth): "
            "a scene is the output of `hiball simulate`, truth included"
        )
    ds = load_dataset(meas_dir)
    tds = load_dataset(truth_dir, expected_kind="truth")
    check_truth(tds, ds)
    if "layout" not in ds.metadata:
        raise ValueError(f"{ds.path}: manifest.json, field 'metadata.layout': missing")
    layout = CeilingLayout.from_dict(ds.metadata["layout"])
    if not tds.has_table("truth_ceiling"):
        raise ValueError(f"{tds.path}: no truth_ceiling table: not the truth of a ceiling scene")
    tab = tds.table("truth_ceiling")
    ids = np.asarray(tab["led_id"])
    if not np.array_equal(np.sort(ids), np.arange(layout.n_leds)):
        raise ValueError(
            f"{tds.path}: truth_ceiling has {len(ids)} LEDs, the layout {layout.n_leds} "
            "(ids 0..n-1 expected)"
        )
    leds = np.empty((layout.n_leds, 3))
    leds[ids] = np.column_stack([tab["x"], tab["y"], tab["z"]])
    true_head = true_head_from_metadata(tds.metadata, f"{tds.path}/manifest.json")
    change = HeadChange()
    hc = tds.metadata.get("head_change")
    if hc is not None:
        try:
            change = HeadChange(
                float(hc["lens_shift_m"]),
                float(hc["sensor_rotation_rad"]),
                int(hc["seed"]),
                bool(hc.get("remove_rigid", True)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                f"{tds.path}/manifest.json, field 'metadata.head_change': {exc}"
            ) from None
    emission, led_k = LedEmission(), None
    em = tds.metadata.get("led_emission")
    if em is not None:
        try:
            emission = LedEmission(float(em["k_m"]), float(em["k_spread_m"]), float(em["normal_m"]))
            led_k = np.asarray(em["per_led_k_m"], dtype=float) if emission.active else None
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                f"{tds.path}/manifest.json, field 'metadata.led_emission': {exc}"
            ) from None
    return Scene(
        layout=layout,
        true_leds=leds,
        true_head=true_head,
        user_head=dataset_head(ds),
        source=str(Path(meas_dir).parent if Path(meas_dir).name == "measurements" else meas_dir),
        measurement_id=ds.dataset_id,
        truth_id=tds.dataset_id,
        head_change=change,
        emission=emission,
        led_k=led_k,
    )

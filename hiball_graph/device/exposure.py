"""Automatic LED current and integration time (thesis §2.3): readings that neither saturate nor
drown in noise.

Each (LED, sensor) pair keeps its own exposure (its distance and angle fix how bright it is).
After every reading, ``ExposureControl.update`` looks at the raw counts:

- saturated (a phase at ADC full scale) or light-phase peak above ``high`` x full scale: the
  exposure is cut, to put the peak at ``target`` x full scale (at least halved when saturated);
- corrected signal sum below ``low_signal`` counts on an axis: the exposure is raised toward the
  same target (at most ``max_step`` times per update); below ``detect_signal`` (about 8 noise
  σ) nothing was seen at all and nothing changes;
- otherwise nothing changes (a dead band). Changing the exposure between the readings of one
  averaged sighting would mix readings of different σ, and the nominal exposure already keeps
  the design's working range (head 1.35-1.5 m below the ceiling, LEDs up to 65° off their axis)
  inside the band, so settings move only when a reading needs it.

A change goes to the LED current first (more light costs no noise) and to the integration time
only beyond the current's limit (a longer integration also gathers more background and costs
rate); cuts undo integration time above nominal first. ``max_integration_s`` bounds the
integration time (tracking keeps it at nominal to hold 2,000 readings/s; a static capture may
allow more). ``mode="fixed"`` always returns the nominal exposure.
"""

from __future__ import annotations

from dataclasses import dataclass

from hiball_graph.device.controller import Exposure
from hiball_graph.device.protocol import DeviceInfo

__all__ = ["ExposureControl", "ExposureOptions"]


@dataclass(frozen=True)
class ExposureOptions:
    """Settings of the control (fractions of full scale; counts for ``low_signal``)."""

    mode: str = "auto"  # "auto" or "fixed"
    high: float = 0.90
    target: float = 0.60
    low_signal: float = 6000.0
    detect_signal: float = 500.0  # below: no light at all (the LED is not in view), no change
    max_step: float = 8.0
    max_integration_s: float | None = None  # None: the controller's nominal (rate-preserving)

    def __post_init__(self) -> None:
        if self.mode not in ("auto", "fixed"):
            raise ValueError(f"exposure mode must be 'auto' or 'fixed', not {self.mode!r}")
        if not (0 < self.target < self.high <= 1):
            raise ValueError("exposure: need 0 < target < high <= 1")
        if not (self.low_signal > 0 and self.max_step > 1):
            raise ValueError("exposure: need low_signal > 0 and max_step > 1")


class ExposureControl:
    """Per (LED, sensor) exposure state (module docstring)."""

    def __init__(
        self, info: DeviceInfo, options: ExposureOptions | None = None, full_scale: int = 65535
    ) -> None:
        self.info = info
        self.options = options or ExposureOptions()
        self.full_scale = full_scale
        self.nominal = Exposure(info.nominal_current_ma, info.nominal_integration_s)
        self.max_integration_s = min(
            info.max_integration_s,
            self.options.max_integration_s or info.nominal_integration_s,
        )
        self._state: dict[tuple[int, int], Exposure] = {}
        self.changes = 0

    def get(self, led: int, sensor: int) -> Exposure:
        """The exposure to use for this pair next."""
        return self._state.get((led, sensor), self.nominal)

    def at_limit(self, led: int, sensor: int) -> bool:
        """True if the pair is already at the brightest allowed exposure."""
        e = self.get(led, sensor)
        return (
            e.current_ma >= self.info.max_current_ma - 1e-9
            and e.integration_s >= self.max_integration_s - 1e-9
        )

    def update(
        self, led: int, sensor: int, peak: float, signal: float, saturated: bool, background: float
    ) -> bool:
        """Adapt after a reading (raw light-phase ``peak`` and corrected ``signal`` in counts,
        ``background`` = the dark level in counts). Returns True if the exposure changed."""
        if self.options.mode == "fixed":
            return False
        o = self.options
        fs = self.full_scale
        useful = max(peak - background, 1.0)
        goal = o.target * fs - background
        if saturated:
            factor = min(0.5, goal / useful)
        elif peak > o.high * fs:
            factor = goal / useful
        elif signal < o.detect_signal:
            return False  # nothing seen: more light would not help
        elif signal < o.low_signal:
            factor = min(o.max_step, goal / useful)
        else:
            return False
        old = self.get(led, sensor)
        new = self._scaled(old, max(factor, 1.0 / o.max_step))
        if new == old:
            return False
        self._state[(led, sensor)] = new
        self.changes += 1
        return True

    def _scaled(self, e: Exposure, factor: float) -> Exposure:
        info = self.info
        cur, integ = e.current_ma, e.integration_s
        if factor >= 1:
            want = cur * factor
            new_cur = min(want, info.max_current_ma)
            new_int = min(integ * want / new_cur, self.max_integration_s)
        else:
            product = cur * integ * factor
            new_int = min(integ, max(product / cur, info.nominal_integration_s))
            new_cur = product / new_int
            if new_cur < info.min_current_ma:  # dimmest LED current: shorten the integration
                new_cur = info.min_current_ma
                new_int = max(product / new_cur, info.min_integration_s)
        # the wire carries 0.1 mA and 1 us
        return Exposure(round(new_cur * 10) / 10, round(new_int * 1e6) / 1e6)

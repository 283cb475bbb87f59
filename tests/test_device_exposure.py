"""Automatic LED current and integration time: saturated readings are cut, weak ones raised
(current first, then integration time), the design's working range is left alone, and the loop
settles on a usable reading from a start that saturates or drowns."""

from __future__ import annotations

import numpy as np
import pytest

from hiball_graph import lepd
from hiball_graph.device import protocol as P
from hiball_graph.device.exposure import ExposureControl, ExposureOptions
from hiball_graph.device.readings import frame_readings
from hiball_graph.simulate.controller import default_info

INFO = default_info(2800, "T")


def _read(distance_m: float, ex, rng) -> tuple:
    """One simulated reading of an LED at ``distance_m`` with exposure ``ex``."""
    raw = lepd.simulate_dld_readings(
        [0.3], [-0.2], distance_m, ex.current_ma / INFO.nominal_current_ma, 1, rng,
        integration_scale=ex.integration_s / INFO.nominal_integration_s,
    )  # fmt: skip
    f = np.zeros(1, dtype=P.FRAME_DTYPE)
    f["dark1"], f["light"], f["dark2"] = raw.dark1[:, 0, 0], raw.light[:, 0, 0], raw.dark2[:, 0, 0]
    f["integration_us"] = round(ex.integration_s * 1e6)
    fr = frame_readings(f, None, INFO.nominal_integration_s)
    bg = float(f["dark1"][0].mean())
    return fr, bg


@pytest.mark.parametrize(
    ("distance", "expect"),
    [(0.4, "cut"), (1.4, "same"), (3.2, "same"), (6.0, "raised"), (12.0, "raised")],
)
def test_the_loop_settles_on_a_usable_reading(distance, expect):
    rng = np.random.default_rng(1)
    ctl = ExposureControl(INFO, ExposureOptions(max_integration_s=800e-6))
    for _ in range(6):
        fr, bg = _read(distance, ctl.get(1, 2), rng)
        if not ctl.update(1, 2, fr.peak[0], fr.signal[0], bool(fr.saturated[0]), bg):
            break
    ex = ctl.get(1, 2)
    assert fr.valid[0] and not fr.saturated[0]
    assert fr.peak[0] < 0.9 * 65535
    if expect == "same":  # the design's range (head 1.35-1.5 m, LEDs up to 3.2 m) stays nominal
        assert ex == ctl.nominal and ctl.changes == 0
    elif expect == "cut":
        assert ex.current_ma < INFO.nominal_current_ma
        assert ex.integration_s == INFO.nominal_integration_s
    else:
        assert ex.current_ma > INFO.nominal_current_ma and fr.signal[0] >= 6000
        if distance > 10:  # beyond the LED current's reach: the integration time goes up too
            assert ex.current_ma == INFO.max_current_ma
            assert ex.integration_s > INFO.nominal_integration_s


def test_nothing_seen_changes_nothing_and_fixed_mode_never_changes():
    ctl = ExposureControl(INFO)
    assert not ctl.update(1, 0, peak=2300.0, signal=40.0, saturated=False, background=2300.0)
    fixed = ExposureControl(INFO, ExposureOptions(mode="fixed"))
    assert not fixed.update(1, 0, peak=65535.0, signal=60000.0, saturated=True, background=2300.0)
    assert fixed.get(1, 0) == fixed.nominal
    # tracking keeps the integration time at nominal (the rate), whatever it takes
    track = ExposureControl(INFO)
    for _ in range(5):
        track.update(1, 0, peak=3000.0, signal=700.0, saturated=False, background=2300.0)
    assert track.get(1, 0).integration_s == INFO.nominal_integration_s
    assert track.get(1, 0).current_ma == INFO.max_current_ma and track.at_limit(1, 0)

"""Keys: every kind round-trips through ``keys.parse``, kinds never collide, keys describe
themselves, GTSAM's error messages give back the key they name."""

import gtsam
import pytest

from hiball_graph import keys

INDEXED = [
    (keys.X, "pose"),
    (keys.L, "led"),
    (keys.V, "velocity"),
    (keys.lens_centre, "lens_centre"),
    (keys.sensor_rotation, "sensor_rotation"),
    (keys.view_calibration, "view_calibration"),
    (keys.unc_params, "unc_params"),
    (keys.E, "led_coefficient"),
]


@pytest.mark.parametrize(("make", "kind"), INDEXED)
def test_round_trip(make, kind):
    for i in (0, 1, 25, 2799, 123456):
        assert keys.parse(make(i)) == (kind, i)


def test_bar_translation_round_trips_orientation_and_station():
    for o in keys.ORIENTATIONS_DEG:
        for s in keys.STATIONS:
            assert keys.parse(keys.T(o, s)) == ("bar", (o, s))
    made = {keys.T(o, s) for o in keys.ORIENTATIONS_DEG for s in keys.STATIONS}
    assert len(made) == 16
    assert keys.describe(keys.T(90, 2)) == "bar translation 90/2"
    with pytest.raises(ValueError, match="orientation 45"):
        keys.T(45, 1)
    with pytest.raises(ValueError, match="station 4"):
        keys.T(90, 4)


def test_axis_offset_round_trips():
    assert keys.parse(keys.AXIS_OFFSET) == ("axis_offset", 0)
    assert keys.describe(keys.AXIS_OFFSET) == "goniometer axis offset"


def test_kinds_are_distinct():
    made = {make(3) for make, _ in INDEXED} | {keys.T(0, 3), keys.AXIS_OFFSET}
    assert len(made) == len(INDEXED) + 2
    assert keys.describe(keys.L(1393)) == "LED 1393"
    assert keys.describe(keys.lens_centre(4)) == "lens centre 4"


def test_foreign_and_negative_keys_rejected():
    with pytest.raises(ValueError, match="not a hiball-graph key"):
        keys.parse(gtsam.symbol("q", 1))
    with pytest.raises(ValueError, match="not a bar translation"):
        keys.parse(gtsam.symbol("t", 16))
    with pytest.raises(ValueError, match=">= 0"):
        keys.X(-1)


@pytest.mark.parametrize(
    "key", [keys.L(1393), keys.X(17), keys.T(270, 3), keys.view_calibration(25)]
)
def test_key_in_a_gtsam_error_message(key):
    msg = (
        "Indeterminant linear system detected while working near variable "
        f"{key} (Symbol: {gtsam.DefaultKeyFormatter(key)})."
    )
    assert keys.key_in_message(msg) == key
    assert keys.key_in_message("no symbol here") is None

"""The only place that makes or parses GTSAM keys (``gtsam.Symbol``: a character and an index).

Ceiling calibration and tracking graphs:
- ``X(i)``: head pose i (Pose3, world_from_head); ``L(j)``: LED j, its chain address (Point3, W);
  ``V(i)``: head velocity i (Vector6);
- ``T(orientation_deg, station)``: constrained bar, the translation from the station-0 head pose
  to the station-s one (s = 1..3) of plate orientation o (0/90/180/270), shared by every bar
  position (Point3, m, in the station-0 head frame);
- ``E(g)``: the non-point coefficient of LED group g (Vector1, m; ``calibration.led_model``:
  one group for all LEDs, one per strip or one per LED). With ``--refine-head`` the ceiling
  graph also holds the head's ``lens_centre``, ``sensor_rotation`` and ``view_calibration``.

Intrinsics (goniometer) graph: ``lens_centre(k)`` (Point3 c_l, H), ``sensor_rotation(s)`` (Rot3
R_s), ``view_calibration(v)`` (Cal3_S2 K'_v), ``unc_params(v)`` (Vector4 (alpha, u0, v0, roll) of
the UNC model), ``AXIS_OFFSET`` (Vector1, the goniometer axis offset).

``parse(key)`` gives back (kind, index) for every one of them, the index being a
(orientation_deg, station) pair for ``T``; ``key_in_message`` finds the key GTSAM names in an
error message ("... (Symbol: l1393)").
"""

from __future__ import annotations

import re

import gtsam

ORIENTATIONS_DEG = (0, 90, 180, 270)
STATIONS = (0, 1, 2, 3)

# kind -> symbol character (one character per kind, never shared)
_CHARS = {
    "pose": "x",
    "led": "l",
    "velocity": "v",
    "bar": "t",
    "lens_centre": "c",
    "sensor_rotation": "r",
    "view_calibration": "k",
    "unc_params": "u",
    "axis_offset": "a",
    "led_coefficient": "e",
}
_KINDS = {c: kind for kind, c in _CHARS.items()}
_NAMES = {
    "pose": "pose",
    "led": "LED",
    "velocity": "velocity",
    "bar": "bar translation",
    "lens_centre": "lens centre",
    "sensor_rotation": "sensor rotation",
    "view_calibration": "view calibration",
    "unc_params": "UNC parameters of view",
    "axis_offset": "goniometer axis offset",
    "led_coefficient": "non-point coefficient of LED group",
}
_SYMBOL_IN_MESSAGE = re.compile(r"Symbol:\s*([A-Za-z])(\d+)")


def _key(kind: str, index: int) -> int:
    index = int(index)
    if index < 0:
        raise ValueError(f"{kind} key: index must be >= 0, got {index}")
    return gtsam.symbol(_CHARS[kind], index)


def X(i: int) -> int:
    """Key of head pose i."""
    return _key("pose", i)


def L(j: int) -> int:
    """Key of LED j (its chain address)."""
    return _key("led", j)


def V(i: int) -> int:
    """Key of head velocity i."""
    return _key("velocity", i)


def T(orientation_deg: int, station: int) -> int:
    """Key of the constrained bar's translation station 0 -> ``station`` at plate orientation
    ``orientation_deg`` (0/90/180/270)."""
    o, s = int(orientation_deg), int(station)
    if o not in ORIENTATIONS_DEG or s not in STATIONS:
        raise ValueError(f"bar translation key: orientation {o} / station {s} out of range")
    return _key("bar", len(STATIONS) * ORIENTATIONS_DEG.index(o) + s)


def E(g: int) -> int:
    """Key of the non-point coefficient of LED group g (``calibration.led_model``)."""
    return _key("led_coefficient", g)


def lens_centre(k: int) -> int:
    """Key of lens k's projection centre (intrinsics)."""
    return _key("lens_centre", k)


def sensor_rotation(s: int) -> int:
    """Key of sensor s's rotation (intrinsics)."""
    return _key("sensor_rotation", s)


def view_calibration(v: int) -> int:
    """Key of view v's pinhole calibration K'_v (intrinsics, revised model)."""
    return _key("view_calibration", v)


def unc_params(v: int) -> int:
    """Key of view v's UNC-model parameters (alpha, u0, v0, roll) (intrinsics)."""
    return _key("unc_params", v)


AXIS_OFFSET = _key("axis_offset", 0)


def parse(key: int) -> tuple[str, int | tuple[int, int]]:
    """(kind, index) of a key, kind one of the names above ('pose', 'led', 'velocity', 'bar',
    'lens_centre', 'sensor_rotation', 'view_calibration', 'unc_params', 'axis_offset',
    'led_coefficient'); for
    'bar' the index is (orientation_deg, station)."""
    s = gtsam.Symbol(key)
    kind = _KINDS.get(chr(s.chr()))
    if kind is None:
        raise ValueError(f"key {gtsam.DefaultKeyFormatter(key)} is not a hiball-graph key")
    index = int(s.index())
    if kind == "bar":
        o, st = divmod(index, len(STATIONS))
        if o >= len(ORIENTATIONS_DEG):
            raise ValueError(f"key {gtsam.DefaultKeyFormatter(key)} is not a bar translation")
        return kind, (ORIENTATIONS_DEG[o], st)
    return kind, index


def describe(key: int) -> str:
    """Human-readable name of a key, e.g. 'LED 1393', 'pose 17', 'bar translation 90/2'."""
    kind, index = parse(key)
    if kind == "bar":
        return f"bar translation {index[0]}/{index[1]}"
    if kind == "axis_offset":
        return _NAMES[kind]
    return f"{_NAMES[kind]} {index}"


def key_in_message(message: str) -> int | None:
    """The key GTSAM names in an error message (e.g. an indeterminate system's "... (Symbol:
    l1393)"), or None."""
    m = _SYMBOL_IN_MESSAGE.search(message)
    return gtsam.symbol(m.group(1), int(m.group(2))) if m else None

"""The only place that makes or parses GTSAM keys.

X(i): head pose i (Pose3, world_from_head); L(j): LED j (Point3, W); V(i): head velocity i
(Vector6 or Vector3); T(k): bar station translation k (constrained-bar formulation).
"""

from __future__ import annotations

import gtsam

_CHARS = {"pose": "x", "led": "l", "velocity": "v", "bar": "t"}


def X(i: int) -> int:
    """Key of head pose i."""
    return gtsam.symbol("x", int(i))


def L(j: int) -> int:
    """Key of LED j (its chain address)."""
    return gtsam.symbol("l", int(j))


def V(i: int) -> int:
    """Key of head velocity i."""
    return gtsam.symbol("v", int(i))


def T(k: int) -> int:
    """Key of bar translation k."""
    return gtsam.symbol("t", int(k))


def parse(key: int) -> tuple[str, int]:
    """(kind, index) of a key, kind in {'pose', 'led', 'velocity', 'bar'}."""
    s = gtsam.Symbol(key)
    ch = chr(s.chr())
    for kind, c in _CHARS.items():
        if c == ch:
            return kind, int(s.index())
    raise ValueError(f"key {gtsam.DefaultKeyFormatter(key)} is not a hiball-graph key")


def describe(key: int) -> str:
    """Human-readable name of a key, e.g. 'LED 1393' or 'pose 17'."""
    kind, index = parse(key)
    return {"pose": "pose", "led": "LED", "velocity": "velocity", "bar": "bar translation"}[
        kind
    ] + f" {index}"

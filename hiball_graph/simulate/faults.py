"""Faults the simulated controller can inject, at chosen or random points of its output.

Kinds (``KINDS``), each striking the first packet the controller sends once it has sent
``at_packet`` packets since the simulation began (a count that a power cycle does not reset):

- ``corrupt``: one byte of the packet flipped (its CRC fails);
- ``truncate``: the packet cut short (a short frame);
- ``drop``: the packet never sent;
- ``duplicate``: the packet sent twice;
- ``reorder``: the packet sent after the next one;
- ``stall``: the IN endpoint sends nothing for ``duration_s`` (the host times out);
- ``unplug``: the device disappears from the bus for ``duration_s`` and comes back freshly
  powered (queue lost, sequence numbers and clock restarted);
- ``saturate``: a physical fault, not a transport one: a reflection drives one current of the
  reading to ADC full scale.

``FaultPlan.random`` draws the points from a seed, so a test can put every kind at random places
of a capture or a live track and still be reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["KINDS", "Fault", "FaultPlan"]

KINDS = ("corrupt", "truncate", "drop", "duplicate", "reorder", "stall", "unplug", "saturate")


@dataclass(frozen=True)
class Fault:
    kind: str
    at_packet: int
    duration_s: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown fault {self.kind!r} (one of: {', '.join(KINDS)})")
        if self.at_packet < 0 or self.duration_s < 0:
            raise ValueError(f"bad fault {self}")


@dataclass(frozen=True)
class FaultPlan:
    """Faults in the order they strike."""

    faults: tuple[Fault, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "faults", tuple(sorted(self.faults, key=lambda f: (f.at_packet, f.kind)))
        )

    @classmethod
    def random(
        cls,
        seed: int,
        span_packets: tuple[int, int],
        kinds: tuple[str, ...] = KINDS,
        per_kind: int = 1,
        stall_s: float = 0.8,
        unplug_s: float = 0.3,
    ) -> FaultPlan:
        """``per_kind`` faults of each kind at packets drawn uniformly in ``span_packets``."""
        rng = np.random.default_rng(seed)
        lo, hi = span_packets
        out = []
        for kind in kinds:
            for at in rng.integers(lo, hi, per_kind):
                dur = stall_s if kind == "stall" else unplug_s if kind == "unplug" else 0.0
                out.append(Fault(kind, int(at), dur))
        return cls(tuple(out))

    @classmethod
    def parse(cls, text: str) -> FaultPlan:
        """'kind@packet[:seconds],...', e.g. 'unplug@20000:0.5,corrupt@1234'."""
        out = []
        for item in filter(None, (x.strip() for x in text.split(","))):
            try:
                kind, rest = item.split("@")
                at, _, dur = rest.partition(":")
                out.append(Fault(kind, int(at), float(dur) if dur else 0.0))
            except ValueError as exc:
                raise ValueError(
                    f"fault {item!r}: expected kind@packet[:seconds] ({exc})"
                ) from None
        return cls(tuple(out))

    def to_list(self) -> list[dict]:
        return [f.__dict__.copy() for f in self.faults]

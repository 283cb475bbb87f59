"""LED health: per-LED sighting and rejection counts, and a sequential test that flags an LED
whose sightings are consistently wrong (docs/tracking.md: LED health).

A moved LED (or one the map has wrong) gives innovations that all point the same way: its
sightings from one pose are offset by the projection of one 3-D displacement d. The test is a
score test for d on the LED's recent sightings: with e_k the whitened innovation (L^-1 dz, S =
L L^T) and J_k = L^-1 d h / d LED (whitened, 2 x 3),

    A = eps I + sum_k g^(n-k) J_k^T J_k,   b = sum_k g^(n-k) J_k^T psi(e_k),   T = b^T A^-1 b,

psi caps |e_k| at ``cap`` sigmas (so no single sighting, e.g. a reflection, weighs more than
cap^2) and g (``forget``) makes it a sliding memory of ~1 / (1 - g) sightings. Under a right map
T is about chi-square with 3 dof (a little less: the forgetting); reflections come from random
directions and cancel, a displacement adds up. The LED is *flagged* when T > ``flag_chi2``
(36: p ~1e-7 for 3 dof) with at least ``min_rejected`` rejected sightings in its current
record, and *healed* when, flagged, T < ``heal_chi2`` (7.8, the 95 % quantile) over at least
``heal_sightings`` sightings since the flag (a false alarm, or the LED is back, or the map
refinement moved it: ``reset`` starts its record afresh). The evidence of a flag: T, the
sightings and rejections of the record, and the displacement estimate A^-1 b (m, W; biased low
by the cap, an indication only).

Cost: counters only for an LED with no recent rejection; the record starts at a rejected
sighting and stops after ``idle_sightings`` sightings without one (unless flagged). Scalar
Python per sighting (a 3 x 3 solve), far below the trackers' own cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["HealthOptions", "LedHealth"]


@dataclass(frozen=True)
class HealthOptions:
    """Settings of the LED test (module docstring)."""

    cap: float = 3.0  # sigmas
    forget: float = 0.95  # per sighting of the LED
    flag_chi2: float = 36.0
    heal_chi2: float = 7.81
    min_rejected: int = 3
    heal_sightings: int = 10
    idle_sightings: int = 30  # record dropped after this many sightings without a rejection
    prior_m: float = 0.01  # eps = 1 / prior_m^2 (m^-2 in whitened units): a 10 mm prior

    def __post_init__(self) -> None:
        if not (self.cap > 0 and 0 < self.forget <= 1 and self.heal_chi2 < self.flag_chi2):
            raise ValueError("cap > 0, 0 < forget <= 1 and heal_chi2 < flag_chi2 required")


class LedHealth:
    """Counts and the test for ``n_leds`` LEDs (module docstring). ``observe`` once per tested
    sighting; ``flagged[j]``; ``flag_times`` {LED: first flag time}."""

    def __init__(
        self,
        n_leds: int,
        options: HealthOptions | None = None,
        led_sigma: np.ndarray | None = None,
    ) -> None:
        """``led_sigma`` (n_leds, 3): the map's per-axis 1-sigma (m, W), or None (map exact)."""
        self.o = options or HealthOptions()
        if led_sigma is not None and np.shape(led_sigma) != (n_leds, 3):
            raise ValueError(f"led_sigma must be ({n_leds}, 3), got {np.shape(led_sigma)}")
        self._var: list[np.ndarray | None] = (
            [None] * n_leds
            if led_sigma is None
            else [np.asarray(s, dtype=float) ** 2 for s in np.asarray(led_sigma)]
        )
        self.tested = [0] * n_leds
        self.rejected = [0] * n_leds
        self.flagged = [False] * n_leds
        self.n_flags = [0] * n_leds
        self.flag_times: dict[int, float] = {}
        self.last_T = [0.0] * n_leds
        self._rec: dict[
            int, list
        ] = {}  # LED -> [A (6: xx xy xz yy yz zz), b (3), n, rej, idle, n_since_flag]
        self._eps = 1.0 / self.o.prior_m**2

    def _new_record(self) -> list:
        e = self._eps
        return [[e, 0.0, 0.0, e, 0.0, e], [0.0, 0.0, 0.0], 0, 0, 0, 0]

    def reset(self, led: int, sigma: np.ndarray | None = None) -> None:
        """Start the LED's record afresh (its map position changed; ``sigma`` (3,) m its new
        per-axis 1-sigma, if the map now holds one)."""
        if sigma is not None:
            self._var[led] = np.asarray(sigma, dtype=float) ** 2
        if led in self._rec:
            self._rec[led] = self._new_record()
        self.last_T[led] = 0.0

    def observe(
        self,
        led: int,
        rejected: bool,
        e0: float,
        e1: float,
        H: list,
        l00: float,
        l10: float,
        l11: float,
        t: float = math.nan,
    ) -> str | None:
        """One tested sighting of ``led``: whitened innovation (e0, e1), ``H`` the 12 floats of
        ``kernels.project_one`` (rows [d uv / d p_W, d uv / d theta]; d h / d LED = -d h / d p),
        (l00, l10, l11) the Cholesky factor of S, ``t`` its time (s). Returns "flagged", "healed" or None."""
        self.tested[led] += 1
        if rejected:
            self.rejected[led] += 1
        rec = self._rec.get(led)
        if rec is None:
            if not rejected:
                return None
            rec = self._rec[led] = self._new_record()
        o = self.o
        # whitened d h / d LED rows: J = L^-1 (-H_p)
        a0, a1, a2 = -H[0] / l00, -H[1] / l00, -H[2] / l00
        b0 = (-H[6] - l10 * a0) / l11
        b1 = (-H[7] - l10 * a1) / l11
        b2 = (-H[8] - l10 * a2) / l11
        r = math.hypot(e0, e1)
        if r > o.cap:
            e0, e1 = e0 * o.cap / r, e1 * o.cap / r
        A, b = rec[0], rec[1]
        g = o.forget
        A[0] = g * A[0] + a0 * a0 + b0 * b0 + (1 - g) * self._eps
        A[1] = g * A[1] + a0 * a1 + b0 * b1
        A[2] = g * A[2] + a0 * a2 + b0 * b2
        A[3] = g * A[3] + a1 * a1 + b1 * b1 + (1 - g) * self._eps
        A[4] = g * A[4] + a1 * a2 + b1 * b2
        A[5] = g * A[5] + a2 * a2 + b2 * b2 + (1 - g) * self._eps
        b[0] = g * b[0] + a0 * e0 + b0 * e1
        b[1] = g * b[1] + a1 * e0 + b1 * e1
        b[2] = g * b[2] + a2 * e0 + b2 * e1
        rec[2] += 1
        if rejected:
            rec[3] += 1
            rec[4] = 0
        else:
            rec[4] += 1
        T = _quad_inv(A, b)
        var = self._var[led]
        if var is not None and T > o.heal_chi2:  # the map's sigma only lowers T
            T = _with_map_sigma(A, b, var)
        self.last_T[led] = T
        if self.flagged[led]:
            rec[5] += 1
            if T < o.heal_chi2 and rec[5] >= o.heal_sightings:
                self.flagged[led] = False
                return "healed"
            return None
        if T > o.flag_chi2 and rec[3] >= o.min_rejected:
            self.flagged[led] = True
            self.n_flags[led] += 1
            self.flag_times.setdefault(led, t)
            rec[5] = 0
            return "flagged"
        if rec[4] >= o.idle_sightings:
            del self._rec[led]
        return None

    def evidence(self, led: int) -> dict:
        """The LED's current record: T, sightings and rejections in it, displacement estimate
        (m, W) and its 1-sigma (m), and the LED's totals."""
        rec = self._rec.get(led)
        out = {
            "T": self.last_T[led],
            "flag_chi2": self.o.flag_chi2,
            "tested_total": self.tested[led],
            "rejected_total": self.rejected[led],
        }
        if rec is None:
            return out
        A = _sym(rec[0])
        Ai = np.linalg.inv(A)
        d = Ai @ np.array(rec[1])
        out.update(
            record_sightings=rec[2],
            record_rejected=rec[3],
            displacement_m=d.tolist(),
            displacement_sigma_m=np.sqrt(np.maximum(np.diag(Ai), 0.0)).tolist(),
        )
        return out

    def first_flag_times(self) -> dict[int, float]:
        return dict(self.flag_times)

    def counts(self) -> dict[str, np.ndarray]:
        """Per LED (n_leds,): tested, rejected, flagged now, times flagged, last T."""
        return {
            "tested": np.array(self.tested),
            "rejected": np.array(self.rejected),
            "flagged": np.array(self.flagged),
            "times_flagged": np.array(self.n_flags),
            "T": np.array(self.last_T),
        }


def _sym(A: list) -> np.ndarray:
    return np.array([[A[0], A[1], A[2]], [A[1], A[3], A[4]], [A[2], A[4], A[5]]])


def _with_map_sigma(A: list, b: list, var: np.ndarray) -> float:
    """b^T (A + A diag(var) A)^-1 b (module docstring: the map's own uncertainty)."""
    As = _sym(A)
    M = As + As @ (var[:, None] * As)
    bb = np.asarray(b)
    try:
        return float(bb @ np.linalg.solve(M, bb))
    except np.linalg.LinAlgError:
        return 0.0


def _quad_inv(A: list, b: list) -> float:
    """b^T A^-1 b for the symmetric positive 3 x 3 A (6 entries), by Cholesky."""
    l00 = math.sqrt(A[0])
    l10 = A[1] / l00
    l20 = A[2] / l00
    m11 = A[3] - l10 * l10
    if not m11 > 0:
        return 0.0
    l11 = math.sqrt(m11)
    l21 = (A[4] - l20 * l10) / l11
    m22 = A[5] - l20 * l20 - l21 * l21
    if not m22 > 0:
        return 0.0
    l22 = math.sqrt(m22)
    y0 = b[0] / l00
    y1 = (b[1] - l10 * y0) / l11
    y2 = (b[2] - l20 * y0 - l21 * y1) / l22
    return y0 * y0 + y1 * y1 + y2 * y2

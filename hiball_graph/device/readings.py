"""From raw frames to measurements: DLD correction, rejection, centroid, σ, burst averages.

A frame carries the three DLD phases of the four photocurrents of one sensor (thesis §2.3,
eq. 2.2-2.3). The host never trusts the controller's status bits alone: it recomputes
saturation and darkness from the raw counts with ``hiball_graph.lepd`` (the same functions the
simulator's averages come from, so a burst averaged here equals the simulator's average of the
same raw readings to the last bit). The σ of a single reading comes from its measured signal
(``lepd.sigma_from_signal``), so it is right whatever the LED current and integration time.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from hiball_graph import lepd

__all__ = [
    "FrameReadings",
    "average_burst",
    "dld_of_frames",
    "frame_reading_one",
    "frame_readings",
]


def dld_of_frames(data: np.ndarray, as_burst: bool = False) -> lepd.DldReadings:
    """``lepd.DldReadings`` of FRAME_DTYPE records: shape (4, N, 1) (N single readings) or, with
    ``as_burst``, (4, 1, N) (N readings of one sighting, in the given order)."""

    def phase(name: str) -> np.ndarray:
        a = np.ascontiguousarray(data[name].T, dtype=np.uint16)  # (4, N)
        return a[:, None, :] if as_burst else a[:, :, None]

    return lepd.DldReadings(dark1=phase("dark1"), light=phase("light"), dark2=phase("dark2"))


@dataclass(frozen=True)
class FrameReadings:
    """Per frame (N,): centroid u, v (NaN if the sums vanish), signal = the smaller corrected
    signal sum of the two axes (counts), valid (not saturated, bright enough), saturated, peak =
    the largest light-phase count, sigma (σ per axis, normalized; NaN where invalid)."""

    u: np.ndarray
    v: np.ndarray
    signal: np.ndarray
    valid: np.ndarray
    saturated: np.ndarray
    peak: np.ndarray
    sigma: np.ndarray


def frame_readings(
    data: np.ndarray,
    config: lepd.LepdConfig | None = None,
    nominal_integration_s: float | None = None,
) -> FrameReadings:
    """Measurements of single-reading frames (module docstring). ``nominal_integration_s``
    (the controller's) turns each frame's integration time into the scale σ needs."""
    cfg = config or lepd.LepdConfig()
    raw = dld_of_frames(data)
    cur = lepd.dld_combine(raw)
    ok = lepd.reading_valid(raw, cfg, cur)[:, 0]
    u, v = cur.centroid()
    fs = cfg.full_scale
    sat = (
        (raw.light.max(axis=0) >= fs)
        | (raw.dark1.max(axis=0) >= fs)
        | (raw.dark2.max(axis=0) >= fs)
    )[:, 0]
    sx = (cur.x_minus + cur.x_plus)[:, 0]
    sy = (cur.y_minus + cur.y_plus)[:, 0]
    signal = np.minimum(sx, sy).astype(float)
    peak = raw.light.max(axis=0)[:, 0].astype(float)
    if nominal_integration_s:
        tau = data["integration_us"] * 1e-6 / nominal_integration_s
    else:
        tau = np.ones(len(data))
    sigma = np.full(len(data), np.nan)
    if len(data):
        for t in np.unique(tau):
            m = tau == t
            sigma[m] = lepd.sigma_from_signal(signal[m], cfg, float(t))
    sigma = np.where(ok, sigma, np.nan)
    return FrameReadings(u[:, 0].astype(float), v[:, 0].astype(float), signal, ok, sat, peak, sigma)


def average_burst(data: np.ndarray, config: lepd.LepdConfig | None = None) -> lepd.AveragedSighting:
    """Average of the readings of one sighting (frames in repeat order): DLD, rejection and
    ``lepd.average_currents`` exactly as the simulator applies them (one sighting)."""
    cfg = config or lepd.LepdConfig()
    raw = dld_of_frames(data, as_burst=True)
    cur = lepd.dld_combine(raw)
    ok = lepd.reading_valid(raw, cfg, cur)
    return lepd.average_currents(cur, ok, cfg.min_valid_readings)


def frame_reading_one(
    frame, config: lepd.LepdConfig | None = None, nominal_integration_s: float | None = None
) -> tuple[float, float, float, bool, bool, float, float]:
    """``frame_readings`` of one FRAME record in scalar Python, bit for bit the same values:
    (u, v, signal, valid, saturated, peak, sigma). The DLD sums are exact in float32 and float64
    alike (halves of 16-bit counts), and a float64 quotient of float32 operands rounded to
    float32 is the float32 quotient (53 >= 2 x 24 + 2 bits), so rounding the float64 result
    reproduces numpy's float32 arithmetic."""
    cfg = config or lepd.LepdConfig()
    d1 = frame["dark1"].tolist()
    li = frame["light"].tolist()
    d2 = frame["dark2"].tolist()
    fs = cfg.full_scale
    peak = max(li)
    sat = peak >= fs or max(d1) >= fs or max(d2) >= fs
    m = [li[k] - (d1[k] + d2[k]) * 0.5 for k in range(4)]
    sx, sy = m[0] + m[1], m[2] + m[3]
    f32 = _f32
    u = f32((m[1] - m[0]) / sx) if sx != 0 else math.nan
    v = f32((m[3] - m[2]) / sy) if sy != 0 else math.nan
    ok = not sat and sx >= cfg.min_signal and sy >= cfg.min_signal
    signal = float(min(sx, sy))
    sigma = math.nan
    if ok:
        tau = 1.0
        if nominal_integration_s:
            tau = float(frame["integration_us"]) * 1e-6 / nominal_integration_s
        if signal > 0:
            sigma = math.sqrt(2.0) * lepd.corrected_current_sigma(cfg, tau) / signal
    return u, v, signal, ok, bool(sat), float(peak), sigma


def _f32(x: float) -> float:
    return struct.unpack("f", struct.pack("f", x))[0]

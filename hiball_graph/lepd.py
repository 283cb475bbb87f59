"""LEPD measurement model: photocurrents, Dark-Light-Dark, quantization, rejection, averaging.

Simulates what the HiBall electronics report for one LED seen by one lateral-effect photodiode
(LEPD), and turns raw readings into the averaged sensor coordinates used by calibration
(docs/system.md: LEPD; thesis §2.2.1 eq. 2.1, §2.3 eq. 2.2-2.3, §4.2.3 for the 100-reading averages;
a sighting's average is the centroid of its summed currents, ``average_currents``).

Units
-----
- Currents and ADC readings are in ADC *counts* (16 bits by default: 0 .. 65535).
- Sensor coordinates (u, v) are the normalized centroid, dimensionless, in [-1, 1] per axis
  (eq. 2.1): u = (x+ − x−)/(x+ + x−), v = (y+ − y−)/(y+ + y−).
- Distances in metres; LED intensity is relative (``LepdConfig.intensity_nominal`` is nominal).

Array layout
------------
N sightings (one LED on one view), R readings per sighting. Raw DLD phases are ``uint16`` arrays
of shape (4, N, R) in channel order ``CHANNELS`` = (x−, x+, y−, y+); corrected currents are
``float32`` (N, R) arrays; per-sighting averages are ``float64`` (N,).

DLD (eq. 2.2-2.3)
-----------------
Each reading has three phases: LED off (dark1), on (light), off (dark2), with
t_on = t_off1 + t_off2. The dark phases are referred to the full integration time, so each is an
estimate of the background (bias + ambient) present in the light phase, and
m = m_on − (m_off1 + m_off2)/2 removes bias and ambient exactly; averaging the phase before and
after the light also cancels a linear drift of the background (``ambient_drift``).

Noise model and its derivation
------------------------------
docs/system.md: LEPD: one DLD reading has σ0 = 1.5e-3 per axis at d0 = 1.5 m and nominal intensity I0, and
σ_u(d, I) = σ0 · (d/d0)² · (I0/I)  (``reading_sigma``). The signal sum is
S(d, I) = x+ + x− = S0 · (I/I0) · (d0/d)²  (``signal_level``).

For u = (a − b)/S with a = S(1+u)/2, b = S(1−u)/2 and independent noise σ_c on a and b:
∂u/∂a = 2b/S², ∂u/∂b = −2a/S², so Var u = σ_c² · 4(a² + b²)/S⁴ = 2σ_c²(1 + u²)/S², i.e.

    σ_u = √2 · σ_c · √(1 + u²) / S          (first order in σ_c/S ≈ 1e-3; at u = 0: √2·σ_c/S).

Equating with the stated scaling (docs/system.md: LEPD), S cancels: σ_c = σ0 · S0 / (√2 · √(1 + u²)), independent of
distance and intensity. The d²/I law is thus a signal-independent noise floor on each
corrected current — shot noise of the background (bias/dark current + ambient) plus read noise;
the LED's own photon noise would scale as d/√I instead and is neglected.

Position dependence: with ``uniform_sigma=True`` (default) σ_c is set per axis from the true
centroid, so σ_u equals ``reading_sigma`` everywhere on the sensor (the system description states one σ per axis,
and downstream factor weights use it). With ``uniform_sigma=False`` σ_c is fixed at its u = 0
value and σ_u grows as √(1 + u²) (×1.28 at |u| = 0.8); ``centroid_sigma`` returns the σ for
either choice.

Noise budget per current: each phase gets independent Gaussian noise, then is rounded.
σ_light² = r² + k, σ_dark² = r² + 2k (r = read noise; the dark phases integrate half the time,
referred to the full-time scale their background variance doubles); rounding adds 1/12 count² per
phase. Hence Var m = σ_light² + σ_dark²/2 + 1/8 = 1.5 r² + 2k + 1/8 = σ_c², which fixes k ≥ 0.
The rounding term assumes noise ≫ 1 count (≈ 40 counts with the defaults).

Integration time (thesis §2.3: the controller adjusts LED current and integration time): at
τ times the nominal integration time the signal and the ambient light grow by τ, the bias does
not, and the background shot-noise variance k grows by τ while the read noise stays; the LED
current enters as the relative ``intensity``. ``sigma_from_signal`` gives a reading's σ from its
measured signal sum, which is how a live system weights a reading whatever the exposure.

Rejection (docs/system.md: LEPD): a reading with any clipped phase (≥ full scale) or with a corrected signal
sum x+ + x− or y+ + y− below ``min_signal`` is flagged invalid and never used; a sighting with
fewer than ``min_valid_readings`` valid readings is flagged invalid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

__all__ = [
    "CHANNELS",
    "AveragedSighting",
    "Currents",
    "DldReadings",
    "LepdConfig",
    "average_currents",
    "average_readings",
    "centroid_from_currents",
    "centroid_sigma",
    "corrected_current_sigma",
    "current_noise_sigma",
    "currents_from_centroid",
    "dld_combine",
    "measure_sightings",
    "reading_sigma",
    "reading_valid",
    "sigma_from_signal",
    "signal_level",
    "simulate_dld_readings",
]

CHANNELS: tuple[str, str, str, str] = ("x_minus", "x_plus", "y_minus", "y_plus")

_QUANT_VAR_DLD = 1.0 / 12.0 * (1.0 + 2.0 / 4.0)  # rounding variance of m (count²) = 1/8
_DEFAULT_CHUNK_READINGS = 1 << 18  # readings per chunk in measure_sightings (~25 MB of temps)


@dataclass(frozen=True)
class LepdConfig:
    """LEPD + ADC + noise parameters (counts unless stated).

    Attributes:
        adc_bits: ADC resolution; full scale is 2**adc_bits − 1 counts (≤ 16, stored as uint16).
        dark_bias: constant sensor/amplifier offset per current, counts.
        ambient: ambient light per current over the light-phase integration time, counts.
        ambient_drift: linear change of the background from dark1 to dark2, counts.
        signal_nominal: DLD signal sum x+ + x− (= y+ + y−) at the reference distance and nominal
            intensity, counts.
        intensity_nominal: nominal LED intensity (relative units).
        reference_distance_m: distance of ``signal_nominal`` and ``sigma_nominal``, m.
        sigma_nominal: σ of one DLD reading per axis at the reference, normalized units.
        read_noise: per-phase read noise, counts rms (part of the budget, not added to it).
        min_signal: minimum corrected signal sum per axis, counts; below it a reading is rejected.
        min_valid_readings: minimum valid readings for a sighting average to be valid (≥ 2).
        uniform_sigma: make the centroid σ position-independent (see module docstring).
        noise: False disables the Gaussian noise (rounding and clipping remain).
    """

    adc_bits: int = 16
    dark_bias: float = 2000.0
    ambient: float = 300.0
    ambient_drift: float = 0.0
    signal_nominal: float = 40000.0
    intensity_nominal: float = 1.0
    reference_distance_m: float = 1.5
    sigma_nominal: float = 1.5e-3
    read_noise: float = 4.0
    min_signal: float = 1000.0
    min_valid_readings: int = 10
    uniform_sigma: bool = True
    noise: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.adc_bits, int | np.integer) and 1 <= self.adc_bits <= 16):
            raise ValueError(f"adc_bits must be an integer in [1, 16], got {self.adc_bits!r}")
        for name in ("dark_bias", "ambient", "read_noise", "min_signal", "sigma_nominal"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        for name in ("signal_nominal", "intensity_nominal", "reference_distance_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        if not np.isfinite(self.ambient_drift):
            raise ValueError(f"ambient_drift must be finite, got {self.ambient_drift!r}")
        background_max = self.dark_bias + self.ambient + abs(self.ambient_drift) / 2
        if background_max >= self.full_scale:
            raise ValueError(
                f"background {background_max} counts saturates the ADC ({self.full_scale})"
            )
        if self.ambient - abs(self.ambient_drift) / 2 < 0:
            raise ValueError("ambient_drift makes the ambient light negative")
        if not (
            isinstance(self.min_valid_readings, int | np.integer) and self.min_valid_readings >= 2
        ):
            raise ValueError(
                f"min_valid_readings must be an integer >= 2, got {self.min_valid_readings!r}"
            )
        if self.noise:
            # Smallest required corrected-current σ (|u| = 1 when uniform) must cover the fixed
            # read-noise and rounding terms of the budget.
            sc_min = (
                self.sigma_nominal
                * self.signal_nominal
                / (2.0 if self.uniform_sigma else np.sqrt(2.0))
            )
            floor = 1.5 * self.read_noise**2 + _QUANT_VAR_DLD
            if sc_min**2 < floor:
                raise ValueError(
                    f"sigma_nominal·signal_nominal too small: current σ {sc_min:.3g} counts is "
                    f"below the read-noise + rounding floor {np.sqrt(floor):.3g} counts "
                    "(or set noise=False)"
                )

    @property
    def full_scale(self) -> int:
        """ADC full scale, counts (65535 for 16 bits); readings at it are saturated."""
        return (1 << self.adc_bits) - 1

    @property
    def background(self) -> float:
        """Mean background per current (bias + ambient) in the light phase, counts."""
        return self.dark_bias + self.ambient


@dataclass(frozen=True)
class Currents:
    """Four photocurrents (counts), each an array of the same shape (e.g. (N, R) float32)."""

    x_minus: np.ndarray
    x_plus: np.ndarray
    y_minus: np.ndarray
    y_plus: np.ndarray

    def centroid(self) -> tuple[np.ndarray, np.ndarray]:
        """Normalized centroid (u, v) of these currents (eq. 2.1)."""
        return centroid_from_currents(self.x_minus, self.x_plus, self.y_minus, self.y_plus)


@dataclass(frozen=True)
class DldReadings:
    """Raw quantized DLD phases, uint16 counts, each of shape (4, N, R) in ``CHANNELS`` order."""

    dark1: np.ndarray
    light: np.ndarray
    dark2: np.ndarray

    def __post_init__(self) -> None:
        for name in ("dark1", "light", "dark2"):
            a = getattr(self, name)
            if a.dtype != np.uint16 or a.ndim != 3 or a.shape[0] != 4:
                raise ValueError(
                    f"{name} must be uint16 of shape (4, N, R), got {a.dtype} {a.shape}"
                )
        if not (self.dark1.shape == self.light.shape == self.dark2.shape):
            raise ValueError("DLD phases must have the same shape")

    @property
    def n_sightings(self) -> int:
        """Number of sightings N."""
        return self.light.shape[1]

    @property
    def n_readings(self) -> int:
        """Readings per sighting R."""
        return self.light.shape[2]


@dataclass(frozen=True)
class AveragedSighting:
    """Per-sighting average of the valid readings (arrays of shape (N,)).

    u, v: mean centroid (normalized); sigma_u, sigma_v: sample σ of one reading (ddof=1);
    sem_u, sem_v: standard error of the mean σ/√n; n_used: valid readings averaged;
    valid: n_used ≥ the minimum. Invalid sightings have NaN statistics.
    """

    u: np.ndarray
    v: np.ndarray
    sigma_u: np.ndarray
    sigma_v: np.ndarray
    sem_u: np.ndarray
    sem_v: np.ndarray
    n_used: np.ndarray
    valid: np.ndarray

    def __len__(self) -> int:
        return len(self.u)


# --------------------------------------------------------------------------------------------
# Currents <-> centroid (eq. 2.1)


def centroid_from_currents(
    x_minus: np.ndarray, x_plus: np.ndarray, y_minus: np.ndarray, y_plus: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Normalized centroid (u, v) from the four currents (eq. 2.1); NaN/inf where a sum is 0."""
    x_minus, x_plus = np.asarray(x_minus), np.asarray(x_plus)
    y_minus, y_plus = np.asarray(y_minus), np.asarray(y_plus)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (x_plus - x_minus) / (x_plus + x_minus)
        v = (y_plus - y_minus) / (y_plus + y_minus)
    return u, v


def currents_from_centroid(
    u: np.ndarray, v: np.ndarray, signal: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ideal currents (x−, x+, y−, y+) in counts for centroid (u, v) and signal sum per axis.

    x+ = S(1+u)/2, x− = S(1−u)/2, y± likewise with v; inverse of ``centroid_from_currents``.
    """
    u, v, signal = np.asarray(u), np.asarray(v), np.asarray(signal)
    half = 0.5 * signal
    return half * (1.0 - u), half * (1.0 + u), half * (1.0 - v), half * (1.0 + v)


# --------------------------------------------------------------------------------------------
# Signal level and noise model


def signal_level(
    distance_m: np.ndarray, intensity: np.ndarray, config: LepdConfig | None = None
) -> np.ndarray:
    """DLD signal sum per axis (counts): S0 · (I/I0) · (d0/d)²."""
    cfg = config or LepdConfig()
    d = np.asarray(distance_m, dtype=float)
    i = np.asarray(intensity, dtype=float)
    return cfg.signal_nominal * (i / cfg.intensity_nominal) * (cfg.reference_distance_m / d) ** 2


def reading_sigma(
    distance_m: np.ndarray, intensity: np.ndarray, config: LepdConfig | None = None
) -> np.ndarray:
    """σ of one DLD reading per axis (normalized units): σ0 · (d/d0)² · (I0/I) (docs/system.md: LEPD).

    This is the position-independent σ (exact everywhere if ``uniform_sigma``, else at u = 0).
    """
    cfg = config or LepdConfig()
    d = np.asarray(distance_m, dtype=float)
    i = np.asarray(intensity, dtype=float)
    with np.errstate(divide="ignore"):
        return cfg.sigma_nominal * (d / cfg.reference_distance_m) ** 2 * (cfg.intensity_nominal / i)


def centroid_sigma(
    u: np.ndarray, distance_m: np.ndarray, intensity: np.ndarray, config: LepdConfig | None = None
) -> np.ndarray:
    """σ of one DLD reading on an axis at centroid coordinate u (normalized units).

    Equals ``reading_sigma`` if ``config.uniform_sigma``, else ``reading_sigma`` · √(1 + u²).
    """
    cfg = config or LepdConfig()
    s = reading_sigma(distance_m, intensity, cfg)
    if cfg.uniform_sigma:
        return np.broadcast_to(s, np.broadcast_shapes(np.shape(u), np.shape(s))).copy()
    return s * np.sqrt(1.0 + np.asarray(u, dtype=float) ** 2)


def current_noise_sigma(u: np.ndarray, config: LepdConfig | None = None) -> np.ndarray:
    """σ_c of one DLD-corrected current (counts) for an axis with centroid u.

    σ_c = σ0 · S0 / (√2 · √(1 + u²)) if ``uniform_sigma``, else σ0 · S0 / √2; independent of
    distance and intensity (see module docstring). Zero if ``config.noise`` is False.
    """
    cfg = config or LepdConfig()
    u = np.asarray(u, dtype=float)
    if not cfg.noise:
        return np.zeros(u.shape)
    sc0 = cfg.sigma_nominal * cfg.signal_nominal / np.sqrt(2.0)
    if cfg.uniform_sigma:
        return sc0 / np.sqrt(1.0 + u**2)
    return np.full(u.shape, sc0)


def _phase_sigmas(
    u: np.ndarray, cfg: LepdConfig, integration_scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Per-phase noise σ (light, dark) in counts, so that Var m = σ_c(u)² incl. rounding.

    The background shot-noise variance k grows with the integration time (k·τ); the read noise
    does not (module docstring, "Integration time")."""
    sc = current_noise_sigma(u, cfg)
    r2 = cfg.read_noise**2
    k = np.maximum((sc**2 - 1.5 * r2 - _QUANT_VAR_DLD) / 2.0, 0.0)
    if integration_scale != 1.0:
        k = k * integration_scale
    return np.sqrt(r2 + k), np.sqrt(r2 + 2.0 * k)


def sigma_from_signal(
    signal_sum: np.ndarray, config: LepdConfig | None = None, integration_scale: float = 1.0
) -> np.ndarray:
    """σ of one DLD reading per axis (normalized units) from its *measured* signal sum per axis
    (counts, e.g. the smaller of x+ + x− and y+ + y− after DLD): √2 · σ_c(τ) / S.

    σ_c(τ)² = 1.5 r² + 1/8 + 2 k τ is the corrected-current noise at integration scale τ (at the
    centre of the sensor). At τ = 1 this is σ0 · S0 / S, i.e. ``reading_sigma`` expressed through
    the signal instead of the distance and intensity, so a live system needs neither. NaN where
    S <= 0 (or where ``config.noise`` is off: no noise, no σ to give).
    """
    cfg = config or LepdConfig()
    s = np.asarray(signal_sum, dtype=float)
    sc = corrected_current_sigma(cfg, integration_scale)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = math.sqrt(2.0) * sc / s
    return np.where(s > 0, out, np.nan)


def corrected_current_sigma(config: LepdConfig, integration_scale: float = 1.0) -> float:
    """σ_c(τ) (counts) of a DLD-corrected current at the sensor centre, at integration scale τ
    (``sigma_from_signal``); a Python float, so that scalar code can use it unchanged."""
    cfg = config
    sc0 = cfg.sigma_nominal * cfg.signal_nominal / math.sqrt(2.0)
    if integration_scale == 1.0:
        return sc0
    r2 = cfg.read_noise**2
    k = max((sc0**2 - 1.5 * r2 - _QUANT_VAR_DLD) / 2.0, 0.0)
    return math.sqrt(1.5 * r2 + _QUANT_VAR_DLD + 2.0 * k * integration_scale)


# --------------------------------------------------------------------------------------------
# DLD simulation and combination (eq. 2.2-2.3)


def _broadcast_sightings(
    u: np.ndarray, v: np.ndarray, distance_m: np.ndarray, intensity: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    u = np.atleast_1d(np.asarray(u, dtype=float))
    v = np.atleast_1d(np.asarray(v, dtype=float))
    d = np.atleast_1d(np.asarray(distance_m, dtype=float))
    i = np.atleast_1d(np.asarray(intensity, dtype=float))
    if u.ndim != 1:
        raise ValueError(f"u must be 1-D (N sightings), got shape {u.shape}")
    u, v, d, i = np.broadcast_arrays(u, v, d, i)
    if u.ndim != 1:
        raise ValueError("u, v, distance_m, intensity must broadcast to shape (N,)")
    if not (np.all(np.abs(u) <= 1.0) and np.all(np.abs(v) <= 1.0)):
        raise ValueError("true centroid (u, v) must lie in [-1, 1]")
    if not np.all(np.isfinite(d) & (d > 0)):
        raise ValueError("distance_m must be finite and > 0")
    if not np.all(np.isfinite(i) & (i >= 0)):
        raise ValueError("intensity must be finite and >= 0")
    return u, v, d, i


def _quantize(x: np.ndarray, full_scale: int) -> np.ndarray:
    """Round to integer counts, clip to [0, full_scale], uint16 (modifies x in place)."""
    np.rint(x, out=x)
    np.clip(x, 0.0, float(full_scale), out=x)
    return x.astype(np.uint16)


def _phase(
    mean: np.ndarray,
    sigma: np.ndarray | None,
    shape: tuple[int, int, int],
    rng: np.random.Generator,
    full_scale: int,
) -> np.ndarray:
    """One quantized phase: mean (4, N, 1) + sigma (4, N, 1) · N(0, 1), as uint16 (4, N, R)."""
    if sigma is None:
        x = np.empty(shape, dtype=np.float32)
        x[...] = mean
    else:
        x = rng.standard_normal(shape, dtype=np.float32)
        x *= sigma
        x += mean
    return _quantize(x, full_scale)


def simulate_dld_readings(
    u: np.ndarray,
    v: np.ndarray,
    distance_m: np.ndarray,
    intensity: np.ndarray,
    n_readings: int,
    rng: np.random.Generator,
    config: LepdConfig | None = None,
    integration_scale: float = 1.0,
) -> DldReadings:
    """Simulate R = n_readings raw DLD readings for each of N sightings.

    u, v: true centroid (N,) in [-1, 1]; distance_m (m) and intensity (relative): scalars or (N,).
    Phases (counts, before noise): dark1 = bias + ambient − drift/2, light = bias + ambient +
    ideal current, dark2 = bias + ambient + drift/2; each gets Gaussian noise (module docstring),
    is rounded and clipped to [0, full scale]. Returns uint16 arrays of shape (4, N, R).
    ``integration_scale`` τ (> 0) scales the integration time from its nominal value: the signal,
    the ambient light and its drift grow by τ, the bias does not (module docstring).
    """
    cfg = config or LepdConfig()
    n_readings = int(n_readings)
    if n_readings < 1:
        raise ValueError(f"n_readings must be >= 1, got {n_readings}")
    tau = float(integration_scale)
    if not (np.isfinite(tau) and tau > 0):
        raise ValueError(f"integration_scale must be finite and > 0, got {integration_scale!r}")
    u, v, d, i = _broadcast_sightings(u, v, distance_m, intensity)
    shape = (4, u.shape[0], n_readings)
    fs = cfg.full_scale

    if tau == 1.0:
        signal = signal_level(d, i, cfg)
        background, drift = cfg.background, cfg.ambient_drift
    else:
        signal = signal_level(d, i * tau, cfg)
        background, drift = cfg.dark_bias + cfg.ambient * tau, cfg.ambient_drift * tau
    ideal = np.stack(currents_from_centroid(u, v, signal))  # (4, N)
    light_mean = (background + ideal).astype(np.float32)[:, :, None]
    dark1_mean = np.float32(background - drift / 2)
    dark2_mean = np.float32(background + drift / 2)
    if cfg.noise:
        s_light, s_dark = _phase_sigmas(np.stack([u, u, v, v]), cfg, tau)  # (4, N)
        s_light = s_light.astype(np.float32)[:, :, None]
        s_dark = s_dark.astype(np.float32)[:, :, None]
    else:
        s_light = s_dark = None
    dark1 = _phase(dark1_mean, s_dark, shape, rng, fs)
    light = _phase(light_mean, s_light, shape, rng, fs)
    dark2 = _phase(dark2_mean, s_dark, shape, rng, fs)
    return DldReadings(dark1=dark1, light=light, dark2=dark2)


def dld_combine(readings: DldReadings) -> Currents:
    """Corrected currents m = m_on − (m_off1 + m_off2)/2 (eq. 2.3), float32 counts, each (N, R).

    Exact in float32 for 16-bit inputs (all intermediate values are multiples of 0.5 < 2**17).
    """
    m = readings.dark1.astype(np.float32)
    m += readings.dark2
    m *= np.float32(-0.5)
    m += readings.light
    return Currents(x_minus=m[0], x_plus=m[1], y_minus=m[2], y_plus=m[3])


# --------------------------------------------------------------------------------------------
# Rejection and averaging


def reading_valid(
    readings: DldReadings, config: LepdConfig | None = None, corrected: Currents | None = None
) -> np.ndarray:
    """Valid-reading mask (N, R): no phase of any current at full scale (saturated/clipped) and
    corrected signal sums x+ + x− and y+ + y− both ≥ ``min_signal`` counts.

    ``corrected`` (from ``dld_combine``) is recomputed if not given.
    """
    cfg = config or LepdConfig()
    c = corrected if corrected is not None else dld_combine(readings)
    fs = cfg.full_scale
    ok = readings.light.max(axis=0) < fs
    ok &= readings.dark1.max(axis=0) < fs
    ok &= readings.dark2.max(axis=0) < fs
    ok &= (c.x_minus + c.x_plus) >= cfg.min_signal
    ok &= (c.y_minus + c.y_plus) >= cfg.min_signal
    return ok


def _masked_stats(x: np.ndarray, valid: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sample σ (ddof=1) along axis 1 over valid entries, float64 (NaN where n < 2)."""
    xv = np.where(valid, x, 0.0).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = xv.sum(axis=1) / n
        dev = np.where(valid, xv - mean[:, None], 0.0)
        var = np.einsum("ij,ij->i", dev, dev) / (n - 1)
    return mean, np.sqrt(var)


def average_readings(
    u: np.ndarray, v: np.ndarray, valid: np.ndarray, min_valid: int = 10
) -> AveragedSighting:
    """Average the valid readings of each sighting.

    u, v: per-reading centroid (N, R), normalized; valid: (N, R) bool. Sightings with fewer than
    ``min_valid`` (≥ 2) valid readings are flagged invalid and get NaN statistics.
    """
    u = np.asarray(u)
    v = np.asarray(v)
    valid = np.asarray(valid, dtype=bool)
    if u.ndim != 2 or u.shape != v.shape or u.shape != valid.shape:
        raise ValueError(
            f"u, v, valid must share shape (N, R), got {u.shape} {v.shape} {valid.shape}"
        )
    if min_valid < 2:
        raise ValueError(f"min_valid must be >= 2 (sample σ needs 2 readings), got {min_valid}")
    valid = valid & np.isfinite(u) & np.isfinite(v)
    n = valid.sum(axis=1)
    ok = n >= min_valid
    mu, su = _masked_stats(u, valid, n)
    mv, sv = _masked_stats(v, valid, n)
    root_n = np.sqrt(n.astype(np.float64))
    nan = np.float64(np.nan)
    return AveragedSighting(
        u=np.where(ok, mu, nan),
        v=np.where(ok, mv, nan),
        sigma_u=np.where(ok, su, nan),
        sigma_v=np.where(ok, sv, nan),
        sem_u=np.where(ok, su / np.where(ok, root_n, 1.0), nan),
        sem_v=np.where(ok, sv / np.where(ok, root_n, 1.0), nan),
        n_used=n.astype(np.int64),
        valid=ok,
    )


def average_currents(cur: Currents, valid: np.ndarray, min_valid: int = 10) -> AveragedSighting:
    """Average the valid readings of each sighting as the centroid of the summed currents.

    cur: corrected currents (N, R); valid: (N, R) bool. u = Σ(x+ − x−) / Σ(x+ + x−) over the
    valid readings (v likewise): the ratio of the mean currents. The mean of the per-reading
    centroids (``average_readings``) is biased: with independent noise of σ_c on x+ and x−
    (this module's noise model), E[(a − b) / (a + b)] = u (1 + 2σ_c²/S²) to second order, a
    magnification of the sensor coordinate by 1 + σ_u²/(1 + u²) that grows as the fourth power
    of the distance (3.6e-5 at 3 m) and that no averaging removes; the ratio of the sums has
    that bias divided by the number of readings. The sigmas are those of the per-reading
    centroids (``average_readings``; equal to first order). Invalid sightings: NaN, as there.
    """
    valid = np.asarray(valid, dtype=bool)
    ur, vr = cur.centroid()
    out = average_readings(ur, vr, valid, min_valid)
    ok_r = valid & np.isfinite(ur) & np.isfinite(vr)

    def ratio(minus: np.ndarray, plus: np.ndarray) -> np.ndarray:
        m = np.where(ok_r, minus, 0.0).astype(np.float64)
        q = np.where(ok_r, plus, 0.0).astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            return (q - m).sum(axis=1) / (q + m).sum(axis=1)

    nan = np.float64(np.nan)
    u = np.where(out.valid, ratio(cur.x_minus, cur.x_plus), nan)
    v = np.where(out.valid, ratio(cur.y_minus, cur.y_plus), nan)
    return replace(out, u=u, v=v)


def _concat(parts: list[AveragedSighting]) -> AveragedSighting:
    fields = AveragedSighting.__dataclass_fields__
    return AveragedSighting(**{f: np.concatenate([getattr(p, f) for p in parts]) for f in fields})


def measure_sightings(
    u_true: np.ndarray,
    v_true: np.ndarray,
    distance_m: np.ndarray,
    intensity: np.ndarray,
    n_readings: int,
    rng: np.random.Generator,
    config: LepdConfig | None = None,
    chunk_sightings: int | None = None,
) -> AveragedSighting:
    """Simulate, DLD-correct, reject and average ``n_readings`` readings per sighting.

    Chains currents → DLD → quantization → rejection → averaging in chunks of
    ``chunk_sightings`` sightings (default: ~2**18 readings per chunk) to bound memory.
    The random stream depends on the chunk size; keep it fixed for reproducibility.
    """
    cfg = config or LepdConfig()
    u, v, d, i = _broadcast_sightings(u_true, v_true, distance_m, intensity)
    n = u.shape[0]
    if chunk_sightings is None:
        chunk_sightings = max(1, _DEFAULT_CHUNK_READINGS // max(1, int(n_readings)))
    if chunk_sightings < 1:
        raise ValueError(f"chunk_sightings must be >= 1, got {chunk_sightings}")
    parts = []
    for a in range(0, max(n, 1), chunk_sightings):
        sl = slice(a, min(a + chunk_sightings, n))
        raw = simulate_dld_readings(u[sl], v[sl], d[sl], i[sl], n_readings, rng, cfg)
        cur = dld_combine(raw)
        ok = reading_valid(raw, cfg, cur)
        parts.append(average_currents(cur, ok, cfg.min_valid_readings))
    return _concat(parts)

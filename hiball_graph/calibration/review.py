"""What a reviewer asks first about a calibration: which sightings, LEDs, views and poses are
bad, and why (docs/calibration_report.md: review).

``review(data, result)`` computes, at the final estimate (ceiling frame; a rigid change of frame
and a scale about the origin leave every projection unchanged):

- the whitened residual (residual / sigma, u and v, dimensionless) of *every* sighting, the
  rejected ones included (``used`` False, with their ``reason``), and its size
  ``norm = sqrt(wu² + wv²)``;
- per view, per pose and per LED: the count of used and of rejected sightings and the RMS of
  the whitened residual (per axis, over the used sightings; per LED also over all of them,
  the rejected included, which is how LEDs are ranked);
- the worst sightings (largest ``norm``, rejected included) and the worst LEDs (largest RMS
  over all their sightings).

Pure numpy; the estimator never calls it (reports and viz do).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hiball_graph.calibration.metrics import sighting_residuals
from hiball_graph.calibration.problem import CampaignData
from hiball_graph.calibration.solve import CalibrationResult
from hiball_graph.head import N_VIEWS

__all__ = ["CalibrationReview", "review"]


def _group_rms(index: np.ndarray, w2: np.ndarray, mask: np.ndarray, n: int) -> np.ndarray:
    """RMS per axis of whitened residuals (sum of squares ``w2`` (N,)/2) by group; NaN if empty."""
    m = mask & np.isfinite(w2)
    cnt = np.bincount(index[m], minlength=n)
    ss = np.bincount(index[m], weights=w2[m], minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, np.sqrt(ss / np.maximum(2 * cnt, 1)), np.nan)


@dataclass(frozen=True)
class CalibrationReview:
    """Per-sighting (N), per-view (26), per-pose (P) and per-LED (n) review figures."""

    whitened: np.ndarray  # (N, 2) at the final estimate; NaN behind the camera
    norm: np.ndarray  # (N,) sqrt(wu² + wv²)
    used: np.ndarray  # (N,) bool
    reason: tuple[str, ...]  # (N,) "" for a used sighting, else why it was rejected
    view_n: np.ndarray  # (26,) used sightings
    view_rejected: np.ndarray  # (26,)
    view_rms: np.ndarray  # (26,) whitened RMS per axis, used sightings
    pose_n: np.ndarray  # (P,)
    pose_rejected: np.ndarray  # (P,)
    pose_rms: np.ndarray  # (P,)
    led_n: np.ndarray  # (n,)
    led_rejected: np.ndarray  # (n,)
    led_rms: np.ndarray  # (n,) used sightings
    led_rms_all: np.ndarray  # (n,) all sightings, the rejected included (the LED ranking)
    led_max_norm: np.ndarray  # (n,) largest sighting norm, rejected included

    def __post_init__(self) -> None:
        n = len(self.norm)
        if self.whitened.shape != (n, 2) or len(self.used) != n or len(self.reason) != n:
            raise ValueError("CalibrationReview: per-sighting arrays of different lengths")
        if len(self.view_rms) != N_VIEWS:
            raise ValueError("CalibrationReview: view figures must have 26 entries")

    def worst_sightings(self, k: int) -> np.ndarray:
        """Indices (into the sightings) of the ``k`` largest whitened sizes, largest first
        (non-finite last; ties by index)."""
        key = np.where(np.isfinite(self.norm), self.norm, -1.0)
        order = np.lexsort((np.arange(len(key)), -key))
        return order[: max(int(k), 0)]

    def worst_leds(self, k: int) -> np.ndarray:
        """LED ids of the ``k`` largest RMS over all their sightings, largest first (only LEDs
        with sightings)."""
        ids = np.flatnonzero(self.led_n + self.led_rejected > 0)
        key = self.led_rms_all[ids]
        order = np.lexsort((ids, -np.where(np.isfinite(key), key, -1.0)))
        return ids[order][: max(int(k), 0)]


def review(data: CampaignData, result: CalibrationResult) -> CalibrationReview:
    """The review figures of ``result`` (see module docstring)."""
    res, depth = sighting_residuals(data, result.R, result.t, result.leds)
    w = res / data.sigma
    w[depth <= 0] = np.nan
    norm = np.sqrt(np.sum(w**2, axis=1))
    w2 = np.sum(w**2, axis=1)
    used = np.asarray(result.used, dtype=bool)
    reasons = [""] * data.n_sightings
    row_of = {int(s): i for i, s in enumerate(data.sighting_ids)}
    for r in result.removed:
        reasons[row_of[r.sighting_id]] = r.reason
    rej = ~used
    P, n = data.n_poses, data.n_leds
    view_n = np.bincount(data.view[used], minlength=N_VIEWS)
    led_n = np.bincount(data.led_id[used], minlength=n)
    led_max = np.full(n, np.nan)
    fin = np.isfinite(norm)
    if np.any(fin):
        led_max_f = np.full(n, -np.inf)
        np.maximum.at(led_max_f, data.led_id[fin], norm[fin])
        led_max = np.where(np.isfinite(led_max_f), led_max_f, np.nan)
    everything = np.ones(data.n_sightings, dtype=bool)
    return CalibrationReview(
        whitened=w,
        norm=norm,
        used=used,
        reason=tuple(reasons),
        view_n=view_n,
        view_rejected=np.bincount(data.view[rej], minlength=N_VIEWS),
        view_rms=_group_rms(data.view, w2, used, N_VIEWS),
        pose_n=np.bincount(data.pose_index[used], minlength=P),
        pose_rejected=np.bincount(data.pose_index[rej], minlength=P),
        pose_rms=_group_rms(data.pose_index, w2, used, P),
        led_n=led_n,
        led_rejected=np.bincount(data.led_id[rej], minlength=n),
        led_rms=_group_rms(data.led_id, w2, used, n),
        led_rms_all=_group_rms(data.led_id, w2, everything, n),
        led_max_norm=led_max,
    )

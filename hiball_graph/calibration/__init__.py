"""Ceiling calibration by bundle adjustment (docs/system.md: calibration): ``calibrate(campaign_from_dataset(path))``."""

from hiball_graph.calibration.problem import CampaignData, campaign_from_dataset
from hiball_graph.calibration.solve import (
    CalibrationOptions,
    CalibrationResult,
    CalibrationSummary,
    calibrate,
)

__all__ = [
    "CalibrationOptions",
    "CalibrationResult",
    "CalibrationSummary",
    "CampaignData",
    "calibrate",
    "campaign_from_dataset",
]

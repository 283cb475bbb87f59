"""hiball-graph: calibration and tracking of a HiBall-style optical tracker on GTSAM."""

__version__ = "0.1.0"

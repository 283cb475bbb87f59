"""Custom GTSAM factors for hiball-graph (one module per factor family)."""

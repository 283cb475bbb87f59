"""Custom GTSAM factors for hiball-graph, one module per factor family (installed as
``hiball_graph.factors``).

Ceiling calibration: ``projection`` (GTSAM's C++ projection factor of one sighting), ``priors``
(LED and pose priors), ``bar`` (constrained-bar station and range factors). Intrinsics:
``intrinsics`` (batched goniometer reprojection, revised and UNC models). Tracking on a known map:
``motion`` (constant-velocity factor), ``tracking_projection`` (sightings extrapolated from one
state), ``interpolation`` (sightings interpolated between two states).
"""

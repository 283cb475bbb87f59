"""Intrinsic calibration of the head from goniometer readings (docs/system.md: intrinsics; docs/intrinsics.md).

Modules: ``rig`` (goniometer kinematics: LED position in H), ``dlt`` (per-view DLT, thesis
eq. 3.9-3.15), ``tables`` (correction tables from residuals), ``calibrate`` (UNC / revised /
revised + axis-offset fits on a GTSAM graph, ``calibrate_intrinsics``), ``report`` (table 5.7),
``downstream`` (the models compared at tracking distances).

``MODELS`` and ``DEFAULT_MODEL`` live here (no GTSAM import) so that the command line can show them.
"""

MODELS = ("unc", "revised", "revised+axis")
DEFAULT_MODEL = "revised+axis"
"""The model the API and ``hiball intrinsics`` fit unless told otherwise: the revised model with
the goniometer's axis offset (without it, an offset moves the lens centres by 0.1-0.2 mm, which
the tables hide at goniometer distances but not at tracking distances: ``downstream``)."""

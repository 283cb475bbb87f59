"""Intrinsic calibration of the head from goniometer readings (docs/system.md: intrinsics; docs/intrinsics.md).

Modules: ``rig`` (goniometer kinematics: LED position in H), ``dlt`` (per-view DLT, thesis
eq. 3.9-3.15), ``tables`` (correction tables from residuals), ``calibrate`` (UNC / revised /
revised + axis-offset fits on a GTSAM graph, ``calibrate_intrinsics``), ``report`` (table 5.7).
"""

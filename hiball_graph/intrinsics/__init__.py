"""intrinsics subpackage."""

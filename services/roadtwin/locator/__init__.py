"""locator: TDOA frames of a tag -> TagFix (Chan -> Taylor -> KF/MCKF; offline batch and service)."""

"""Tuning from a pilot's flight log: one preparation of the log, the tune, the before/after pair."""

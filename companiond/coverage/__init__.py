"""Offline survey planning: lake and river coverage, multi-boat splits, plan I/O."""

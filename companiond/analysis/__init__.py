"""Offline analysis: cross-track evaluation, the demo and its report."""

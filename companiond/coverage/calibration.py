"""The calibration pattern: straight legs at 45° steps to the predominant force.

The effect model is trained on legs flown with control off at every heading relative to
the force (wind or current), so the pattern is a star of four lines through one point,
each flown out and back: relative headings 0°, 180°, 45°, 225°, 90°, 270°, 135°, 315°. The
hop between lines is a short chord of the circle the line ends lie on.
"""

from __future__ import annotations

import math

import numpy as np

from companiond.coverage.geometry import CoverageError
from companiond.coverage.route import Route
from companiond.geo import vector_from_bearing, wrap_360

STEP_DEG = 45.0


def relative_headings() -> list[float]:
    """The relative headings of the legs, in flying order."""
    return [h for k in range(4) for h in (k * STEP_DEG, k * STEP_DEG + 180.0)]


def calibration_route(leg_m: float, force_from_deg: float) -> tuple[Route, list[float]]:
    """The star around (0, 0) local metres, and the true heading of each measured leg."""
    if not (math.isfinite(leg_m) and leg_m > 0):
        raise CoverageError(f"the leg length must be a positive number of metres, got {leg_m}")
    if not math.isfinite(force_from_deg):
        raise CoverageError(f"the force direction must be degrees, got {force_from_deg}")
    route = Route()
    headings = []
    half = leg_m / 2
    for rel in relative_headings():
        heading = wrap_360(force_from_deg + rel)
        n, e = vector_from_bearing(half, math.radians(heading))
        a, b = (-e, -n), (e, n)  # (east, north)
        if route.pieces and math.dist(route.end, a) > 1e-6:
            route.add("transit", np.array([route.end, a]))
        route.add("lane", np.array([a, b]))
        headings.append(heading)
    return route, headings

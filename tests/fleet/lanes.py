"""Survey pieces for the fleet's tests: east-west lanes at given norths of the fake boats'
origin, one unit a lane, joined by straight turns."""

from __future__ import annotations

from companiond.fleet.model import CONNECTOR, PlannedPiece
from tests.fleet.fakeboat import ORIGIN


def ll(n: float, e: float) -> tuple[float, float]:
    """Latitude and longitude of a point n, e metres from the origin."""
    return ORIGIN.to_geodetic(n, e)


def lanes(norths: list[float], first_unit: int, east: float = 60.0) -> PlannedPiece:
    """East-west lanes at the given norths (one unit each), joined by straight turns."""
    pts: list[tuple[float, float]] = []
    units: list[int] = []
    for i, n in enumerate(norths):
        a, b = (0.0, east) if i % 2 == 0 else (east, 0.0)
        if pts:
            units.append(CONNECTOR)
        pts += [(n, a), (n, b)]
        units.append(first_unit + i)
    return PlannedPiece([ll(*p) for p in pts], units)

"""How a boat flies a polyline of waypoints: the track a kinematic boat swings through.

The boat is done with a waypoint once within an acceptance radius of it or abeam it (as
`Mission` passes a leg), runs on (its heading's lag) past a corner sharper than a few
degrees, and turns for the next no tighter than its turning radius. The lake planner
(`coverage.lake`) holds its own turns to the water with it, and the re-fly
(`survey.reflyplan`, `survey.live`) its tiles.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry import LineString
from shapely.geometry.base import BaseGeometry

# A turn is also flown this much wider than the radius it is planned at: on the simulated hull
# (tests/survey/test_hull_survey, the sim's truth track) an arc of R begun off a straight
# was flown ~2.5 m wide of the plan, its heading's lag, where the kinematic boat at R keeps
# to it; the lake planner's turns and the re-fly's tiles are held to both.
WIDE_TURN_FACTOR = 1.3
# The heading's lag bites at the corner that starts a turn: one sharper than `sharp_deg`, or
# the first of a turn drawn as short legs (an arc: corners turning the same way, by more than
# CARRY_ON_DEG, no more than the radius or CARRY_ON_LEG_M apart), where it runs until the
# boat passes the arc's next waypoint; not at the corners that carry a turn on. Arcs are
# drawn as 20° chords, and resampled or merged through the 1 m waypoint gap they come out at
# 20-21°: read as sharp corners, every chord of a headland loop ran the boat on 4.5 m (3 m/s)
# straight off it; with no lag at an arc's start, the simulated hull flew the U turns so
# passed up to 1.05 m past the margin (tests/survey/test_hull_survey, seed 1; 0.61 m so).
CARRY_ON_DEG = 5.0
CARRY_ON_LEG_M = 2.5


def flown_track(  # noqa: PLR0917 (the waypoints, then how the boat flies them)
    xy: np.ndarray,
    radius: float,
    accept: float,
    start_heading: float | None = None,
    run_on: float = 0.0,
    step: float = 0.25,
    sharp_deg: float = 20.0,
) -> tuple[np.ndarray, int] | None:
    """Where a boat flying waypoints `xy` (local e, n) goes: done with each once within
    `accept` of it or abeam it (as `Mission` passes a leg), it runs on `run_on` metres (its
    heading's lag) past a corner sharper than `sharp_deg` or the start of a turn drawn as
    short legs, not along it (`CARRY_ON_DEG`), and steers for the next at no
    tighter than `radius`, so it swings out past the corner; and how many of its points are
    its first turn, from `start_heading` onto the first leg. None: it circles a waypoint
    inside its turning circle and never gets there."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    if len(xy) < 2:
        return xy, 0
    d0 = xy[1] - xy[0]
    h = math.atan2(float(d0[1]), float(d0[0])) if start_heading is None else start_heading
    x, y = float(xy[0][0]), float(xy[0][1])
    out = [(x, y)]
    first = 0
    dh = step / radius if radius > 0 else math.pi
    budget = int((np.hypot(*np.diff(xy, axis=0).T).sum() + 4.0 * math.pi * max(radius, 1.0))
                 * len(xy) / step) + 100  # fmt: skip
    k = 1
    lag = run_on if start_heading is not None else 0.0
    before = 0.0  # the signed turn at the waypoint passed last
    short = max(radius, CARRY_ON_LEG_M)
    while k < len(xy):
        tx, ty = float(xy[k][0]), float(xy[k][1])
        ux, uy = tx - float(xy[k - 1][0]), ty - float(xy[k - 1][1])
        along = (x - tx) * ux + (y - ty) * uy
        if math.hypot(tx - x, ty - y) <= max(accept, 1e-9) or along >= -1e-9:
            k += 1
            # The lag bites at a corner, not along a turn drawn as short legs.
            if k < len(xy):
                vx, vy = float(xy[k][0]) - tx, float(xy[k][1]) - ty
                turn = math.atan2(ux * vy - uy * vx, ux * vx + uy * vy)
                carry = _carries(turn, before, math.hypot(ux, uy), short)
                after = 0.0
                if k + 1 < len(xy):
                    wx = float(xy[k + 1][0]) - float(xy[k][0])
                    wy = float(xy[k + 1][1]) - float(xy[k][1])
                    after = math.atan2(vx * wy - vy * wx, vx * wx + vy * wy)
                starts = abs(turn) > math.radians(sharp_deg) or _carries(
                    after, turn, math.hypot(vx, vy), short
                )
                lag = run_on if starts and not carry else 0.0
                before = turn
            continue
        err = (math.atan2(ty - y, tx - x) - h + math.pi) % (2.0 * math.pi) - math.pi
        if k == 1 and first == len(out) - 1 and (lag > 0 or abs(err) > math.radians(20.0)):
            first = len(out)
        if lag > 0:
            lag -= step
        else:
            h += max(-dh, min(dh, err))
        dx, dy = step * math.cos(h), step * math.sin(h)
        ahead = along + dx * ux + dy * uy
        if ahead > 0.0:
            # The step that comes abeam ends there: the track past a waypoint is then the
            # same however far the boat came to it (not shifted by where its steps fell).
            dx, dy = dx * -along / (ahead - along), dy * -along / (ahead - along)
        x, y = x + dx, y + dy
        out.append((x, y))
        budget -= 1
        if budget <= 0:
            return None
    return np.asarray(out), first


def _carries(turn: float, other: float, leg: float, short: float) -> bool:
    """Whether a corner turning ``turn`` and its neighbour turning ``other``, ``leg`` apart,
    are one turn drawn as short legs (`CARRY_ON_DEG`)."""
    return turn * other > 0.0 and abs(other) > math.radians(CARRY_ON_DEG) and leg <= short


def path_fits(  # noqa: PLR0917 (the waypoints, the water, then how the boat flies them)
    xy: np.ndarray,
    water: BaseGeometry,
    radius: float,
    accept: float,
    start_heading: float | None = None,
    start_water: BaseGeometry | None = None,
    run_on: float = 0.0,
) -> bool:
    """Whether waypoints `xy` (local e, n) keep on `water`: every leg, and the track the boat
    flies them on (`flown_track`, running on `run_on` past each corner); the first turn, from
    `start_heading` (the mission's own end, at its plan's margin), on `start_water` (None:
    not judged, nor its overshoot until the boat is back on `water`: it makes that turn
    whatever follows)."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    if len(xy) == 0:
        return True
    if len(xy) > 1 and not water.covers(LineString(xy)):
        return False
    flown = flown_track(xy, radius, accept, start_heading, run_on)
    if flown is None:
        return False
    track, first = flown
    pts = shapely.points(track[:, 0], track[:, 1])
    if start_water is None:
        # Unjudged until the boat is back on the water off that turn's overshoot.
        on = shapely.covers(water, pts[first:])
        return bool(on[int(np.argmax(on)) :].all()) if on.any() else False
    on_head = shapely.covers(start_water, pts[:first]).all()
    return bool(on_head and shapely.covers(water, pts[first:]).all())

"""The re-fly's lanes: joins the boat can fly onto each lane."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from companiond.coverage.flown import flown_track, path_fits
from companiond.coverage.route import Route
from companiond.coverage.transit import Transits
from companiond.coverage.turns import corner_radii
from companiond.survey.reflyplan import (
    LaneParams,
    heading_in,
    heading_out,
    holiday_route,
    join,
)

R = 3.8


def test_a_join_arrives_along_the_lane_and_turns_no_tighter_than_the_radius() -> None:
    transits = Transits(shapely.box(0, 0, 100, 100), radius=R)
    route = Route()
    route.add("lane", [(30.0, 50.0), (50.0, 50.0)])  # east
    join(route, (50.0, 52.0), transits, math.pi)  # the next lane, 2 m over, flown west
    # The sampled arc's last chord is half a sample's angle off the tangent.
    h = heading_out(route)
    assert h is not None
    assert abs(math.remainder(h - math.pi, 2 * math.pi)) < 0.2
    # The lane's end and heading, the transit, then on along the next lane.
    xy = np.concatenate([[(0.0, 50.0)], route.pieces[-1].xy, [(0.0, 52.0)]])
    assert corner_radii(xy).min() >= 0.97 * R
    # Without a heading (or a radius) it is the straight line the boat cannot turn onto.
    plain = Route()
    plain.add("lane", [(30.0, 50.0), (50.0, 50.0)])
    join(plain, (50.0, 52.0), transits)
    assert len(plain.pieces[-1].xy) == 2


def test_a_holidays_lane_is_entered_where_the_shortest_flyable_transit_reaches() -> None:
    water = shapely.box(0, 0, 100, 100)
    transits = Transits(water, radius=R)
    hole = shapely.box(40, 40, 60, 41)  # a strip 20 m long: one lane along it
    # South of its west end, heading east: the west end is nearer, but turning back onto it
    # is a loop; the east end is a left turn onto the lane flown west (the nearest corner
    # was taken, and the boat looped before it).
    sub = holiday_route(hole, water, 1.0, LaneParams(turn_radius_m=R), (45.0, 30.0), transits,
                        0.0)  # fmt: skip
    assert sub is not None
    h = heading_in(sub)
    assert h is not None
    assert abs(math.remainder(h - math.pi, 2 * math.pi)) < 0.05
    # Run on by the turning radius past the holiday, and entered off a transit, a turning
    # radius more: the boat turned onto it is on its line at the holiday.
    assert sub.start[0] == pytest.approx(60.0 + 2 * R, abs=0.3)
    assert sub.end[0] == pytest.approx(40.0 - R, abs=0.3)


def test_a_lanes_run_in_stays_on_the_water() -> None:
    water = shapely.box(0, 0, 65, 100)  # the water ends 5 m past the holiday's east end
    transits = Transits(water, radius=R)
    hole = shapely.box(40, 40, 60, 41)
    sub = holiday_route(hole, water, 1.0, LaneParams(turn_radius_m=R), (45.0, 30.0), transits,
                        0.0)  # fmt: skip
    assert sub is not None
    assert max(x for x, _ in sub.line().coords) <= 65.0


def test_the_flown_track_swings_out_past_a_corner_sharper_than_the_boat_turns() -> None:
    # East along y = 50, then a right-angle corner north at x = 50: the boat turns at R,
    # on to the next waypoint 2 m (its acceptance) before the corner, so it runs past x = 50.
    xy = np.array([(0.0, 50.0), (50.0, 50.0), (50.0, 90.0)])
    flown = flown_track(xy, R, 2.0)
    assert flown is not None
    track, first = flown
    assert first == 0  # it starts along its first leg
    over = track[:, 0].max() - 50.0
    assert 0.5 < over < R  # past the corner, by less than a turning radius
    water = shapely.box(0, 0, 100, 100)
    assert path_fits(xy, water, R, 2.0)
    # Water ending 0.3 m past the corner holds the legs, not the turn.
    tight = shapely.box(0, 0, 50.3, 100)
    assert tight.covers(shapely.LineString(xy))
    assert not path_fits(xy, tight, R, 2.0)
    # A boat that turns on the spot (no radius) stays on it.
    assert path_fits(xy, tight, 0.0, 2.0)


def test_a_leg_across_land_does_not_fit() -> None:
    water = shapely.box(0, 0, 100, 100).difference(shapely.box(40, 40, 60, 60))
    assert not path_fits(np.array([(10.0, 50.0), (90.0, 50.0)]), water, R, 2.0)
    assert path_fits(np.array([(10.0, 20.0), (90.0, 20.0)]), water, R, 2.0)


def test_a_waypoint_inside_the_turning_circle_is_passed_abeam_not_circled() -> None:
    # Heading east, a waypoint 1 m to the north: the boat cannot turn onto it, and passes it
    # abeam (as `Mission` passes a leg) instead of circling it for ever.
    flown = flown_track(np.array([(0.0, 0.0), (0.0, 1.0)]), R, 0.5, start_heading=0.0)
    assert flown is not None
    track, first = flown
    assert track[-1][1] >= 1.0
    assert math.dist(track[-1], (0.0, 1.0)) > 0.5
    assert first >= len(track) - 1  # all of it is the turn off the start heading


def test_the_first_turn_is_held_to_its_own_water() -> None:
    # Arriving north at the mission's end 2 m short of the margin, turning back south: the
    # swing is the mission's own turn (held to `start_water`, or not judged), the rest is
    # held to the re-fly's water.
    keep = shapely.box(0, 0, 100, 52).buffer(-3.0)
    xy = np.array([(50.0, 47.0), (40.0, 20.0)])
    assert not path_fits(xy, keep, R, 2.0, math.pi / 2, start_water=keep)
    assert path_fits(xy, keep, R, 2.0, math.pi / 2, start_water=shapely.box(0, 0, 100, 60))
    assert path_fits(xy, keep, R, 2.0, math.pi / 2)
    assert not path_fits(np.vstack([xy, [(40.0, 60.0)]]), keep, R, 2.0, math.pi / 2)

"""The assignment model: progress, units done, the re-plan of a failed boat, JSON round trip."""

from __future__ import annotations

import copy
import itertools
import json
import math
from typing import Any

import pytest

from companiond import geo
from companiond.fleet.model import (
    CONNECTOR,
    Assignment,
    Chunk,
    FleetError,
    Obstacle,
    PlannedPiece,
    Replan,
    around,
    assign,
    balance,
    clear_of,
    leg_fraction,
    leg_time_s,
    path_near,
    remaining,
    replan,
    reroute,
    seg_distance,
    straight,
)
from tests.fleet.lanes import lanes
from tests.fleet.lanes import ll as _ll

ORIGIN = (34.05, -81.21)
F = geo.Origin(*ORIGIN)


def _lanes(norths: list[float], first_unit: int, east: float = 100.0) -> PlannedPiece:
    return lanes(norths, first_unit, east)


def _survey(max_piece_m: float = math.inf) -> Assignment:
    return assign(
        "pond", ORIGIN, 3.0, ["b1", "b2", "b3"],
        [_lanes([0, 10], 0), _lanes([20, 30], 2), _lanes([40, 50], 4)], max_piece_m=max_piece_m,
    )  # fmt: skip


def test_assign_gives_each_boat_its_piece_and_counts_units() -> None:
    a = _survey()
    assert a.units == 6
    assert [b.pieces[0].id for b in a.boats.values()] == ["pond-b1-1", "pond-b2-1", "pond-b3-1"]
    assert a.boats["b1"].left_m(F) == pytest.approx(210, abs=0.5)
    assert a.units_done() == set()
    assert a.work_left()
    with pytest.raises(FleetError, match="named twice"):
        assign("p", ORIGIN, 3.0, ["b1", "b1"], [_lanes([0], 0), _lanes([10], 1)])


def test_a_piece_longer_than_the_fuel_is_refused_and_named() -> None:
    a = assign("p", ORIGIN, 3.0, ["b1", "b2"], [_lanes([0, 10, 20], 0), _lanes([30], 3)],
               max_piece_m=150)  # fmt: skip
    b1 = a.boats["b1"]
    assert b1.status == "refused"
    assert b1.pieces[0].state == "refused"
    assert "fleet.max_piece_m = 150" in (b1.reason or "")
    assert a.boats["b2"].status == "waiting"
    assert a.orphaned() == []  # nobody can fly it: the summary says so
    assert not a.boats["b1"].left_m(F)


def test_progress_and_units_done_follow_the_legs() -> None:
    a = _survey()
    p = a.boats["b1"].pieces[0]
    p.state, p.leg = "running", 2  # lane 0 and the turn flown, on lane 1
    p.leg_fraction = leg_fraction(p, 2, (10.0, 75.0), F)
    assert p.leg_fraction == pytest.approx(0.25, abs=0.01)
    assert p.done_m(F) == pytest.approx(100 + 10 + 25, abs=0.5)
    assert a.units_done() == {0}
    p.state = "done"
    assert a.units_done() == {0, 1}


def test_the_remaining_work_starts_where_the_boat_is_on_its_leg() -> None:
    a = _survey()
    p = a.boats["b2"].pieces[0]
    p.state, p.leg, p.leg_fraction = "running", 0, 0.5
    (rest,) = remaining(a.boats["b2"], F)
    assert rest.pts[0] == pytest.approx((20.0, 50.0), abs=0.01)
    assert rest.units == [2, CONNECTOR, 3]
    assert rest.length == pytest.approx(50 + 10 + 100, abs=0.5)


def test_the_remaining_work_starts_where_the_boat_was_seen_not_ahead_of_it() -> None:
    # A loop of 2 m legs: the daemon switches legs at its 3 m acceptance radius, several
    # at once, so it reports leg 6 while the boat is still on leg 4. The rest starts where
    # the boat was last seen; cut at leg 6, the 4 m between would be swept by nobody.
    pts = [(0.0, 2.0 * i) for i in range(12)]
    a = assign("p", ORIGIN, 3.0, ["b1"], [PlannedPiece([_ll(*q) for q in pts], [0] * 11)])
    p = a.boats["b1"].pieces[0]
    p.state, p.leg, p.leg_fraction = "running", 6, 0.0
    (ahead,) = remaining(a.boats["b1"], F)
    assert ahead.pts[0] == pytest.approx((0.0, 12.0), abs=0.01)
    (rest,) = remaining(a.boats["b1"], F, (0.4, 8.5))
    assert rest.pts[0] == pytest.approx((0.0, 8.5), abs=0.01)
    assert rest.length == pytest.approx(22.0 - 8.5, abs=0.01)
    assert rest.units == [0] * len(rest.units)
    # Never ahead of the reported point, and never more than LEAD_M behind it.
    (same,) = remaining(a.boats["b1"], F, (0.5, 16.0))
    assert same.pts[0] == pytest.approx((0.0, 12.0), abs=0.01)
    (far,) = remaining(a.boats["b1"], F, (0.0, 0.0))
    assert far.pts[0][1] == pytest.approx(12.0 - 8.0, abs=0.01)
    # The re-plan uses the failed boat's last position.
    b = assign("p", ORIGIN, 3.0, ["b1", "b2"],
               [PlannedPiece([_ll(*q) for q in pts], [0] * 11), _lanes([30], 1)])  # fmt: skip
    q = b.boats["b1"].pieces[0]
    q.state, q.leg = "running", 6
    b.boats["b2"].pieces[0].state = "done"
    replan(b, "b1", "offline", 1.0, positions={"b1": (0.4, 8.5), "b2": (30.0, 0.0)})
    new = b.boats["b2"].pieces[-1]
    first = new.units.index(0)
    assert F.to_ned(*new.waypoints[first]) == pytest.approx((0.0, 8.5), abs=0.01)


def test_balance_cuts_at_lanes_and_evens_the_finish() -> None:
    # Four 100 m lanes; two takers with nothing left, at each end of the work.
    pts = [(0.0, 0.0), (0.0, 100.0), (10.0, 100.0), (10.0, 0.0), (20.0, 0.0), (20.0, 100.0),
           (30.0, 100.0), (30.0, 0.0)]  # fmt: skip
    work = Chunk(pts, [0, CONNECTOR, 1, CONNECTOR, 2, CONNECTOR, 3])
    parts = balance(work, [("x", 0.0, (-5.0, 0.0)), ("y", 0.0, (35.0, 0.0))])
    assert sorted(parts) == ["x", "y"]
    assert parts["x"].units[0] == 0
    assert parts["y"].units[-1] == 3
    assert {len([u for u in p.units if u != CONNECTOR]) for p in parts.values()} == {2}
    # A taker with much work left gets none of it.
    parts = balance(work, [("x", 0.0, (-5.0, 0.0)), ("busy", 5000.0, (35.0, 0.0))])
    assert list(parts) == ["x"]
    assert [u for u in parts["x"].units if u != CONNECTOR] == [0, 1, 2, 3]


def test_a_leg_takes_longer_across_or_against_a_current_and_less_with_it() -> None:
    assert leg_time_s((0, 0), (0, 30), 3.0) == pytest.approx(10.0)
    assert leg_time_s((0, 0), (0, 30), 3.0, lambda p: (0.0, 1.0)) == pytest.approx(7.5)
    assert leg_time_s((0, 0), (0, 30), 3.0, lambda p: (0.0, -1.0)) == pytest.approx(15.0)
    # Across: it crabs, sqrt(3² - 1.8²) = 2.4 m/s over ground.
    assert leg_time_s((0, 0), (0, 30), 3.0, lambda p: (1.8, 0.0)) == pytest.approx(12.5)
    # A current it cannot stem: a finite time, at a fifth of its speed.
    assert leg_time_s((0, 0), (0, 30), 3.0, lambda p: (0.0, -4.0)) == pytest.approx(50.0)


def test_the_replan_balance_changes_with_the_predicted_current() -> None:
    # b3 dies before it starts its four 100 m lanes (n = 0, 10, 20, 30); b1 waits south of
    # them, b2 north. In still water each takes two lanes; with a current across the
    # northmost lane (2.9 m/s at 3 m/s: 0.77 m/s over ground, 130 s for it) b2 takes that
    # lane alone and the other three go to b1.
    def survey() -> Assignment:
        a = assign("p", ORIGIN, 3.0, ["b1", "b2", "b3"],
                   [_lanes([-60], 10), _lanes([90], 11), _lanes([0, 10, 20, 30], 0)])  # fmt: skip
        for b in ("b1", "b2"):
            a.boats[b].pieces[0].state = "done"
        a.boats["b3"].pieces[0].state = "sent"
        return a

    here = {"b1": (-5.0, 0.0), "b2": (35.0, 100.0)}  # b2 by where lane 3 starts

    def lanes_of(a: Assignment, bid: str) -> list[int]:
        return sorted({u for u in a.boats[bid].pieces[-1].units if u >= 0})

    still = survey()
    replan(still, "b3", "offline", 1.0, positions=here)
    assert (lanes_of(still, "b1"), lanes_of(still, "b2")) == ([0, 1], [2, 3])

    def current(p: tuple[float, float]) -> tuple[float, float]:
        return (2.9, 0.0) if 27.0 < p[0] < 33.0 else (0.0, 0.0)

    flowing = survey()
    replan(flowing, "b3", "offline", 1.0, positions=here, current=current)
    assert (lanes_of(flowing, "b1"), lanes_of(flowing, "b2")) == ([0, 1, 2], [3])


def test_replan_moves_a_failed_boats_rest_to_the_others_after_their_piece() -> None:
    a = _survey()
    for b in a.boats.values():
        b.pieces[0].state = "running"
    b2 = a.boats["b2"].pieces[0]
    b2.leg, b2.leg_fraction = 0, 0.5  # half of lane 2 flown
    r = replan(a, "b2", "offline (its last will)", 100.0)
    assert r is not None
    assert r.boat == "b2"
    assert r.reason.startswith("offline")
    assert r.units == [2, 3]
    assert a.boats["b2"].status == "failed"
    assert a.boats["b2"].pieces[0].state == "moved"
    takers = {k: b.pieces[1] for k, b in a.boats.items() if len(b.pieces) > 1}
    assert set(takers) <= {"b1", "b3"}
    assert takers
    # Each new piece starts with a transit from where its boat ends, then the lanes.
    for bid, piece in takers.items():
        end = a.boats[bid].pieces[0].waypoints[-1]
        assert piece.waypoints[0] == pytest.approx(end)
        assert piece.state == "pending"
    moved_units = sorted(u for p in takers.values() for u in p.units if u != CONNECTOR)
    assert moved_units == [2, 3]
    total = sum(r.moved_m.values())
    assert total > 150  # 50 m of lane 2 and lane 3, plus the transits
    # Lane 2's first half is flown: not done until its rest is.
    assert 2 not in a.units_done()
    for p in takers.values():
        p.state = "done"
    for bid in ("b1", "b3"):
        a.boats[bid].pieces[0].state = "done"
    assert a.units_done() == {0, 1, 2, 3, 4, 5}
    assert not a.work_left()
    # The round trip through JSON keeps everything.
    again = Assignment.from_dict(json.loads(json.dumps(a.as_dict())))
    assert again.as_dict() == a.as_dict()


def test_replan_of_a_boat_with_nothing_left_moves_nothing() -> None:
    a = _survey()
    a.boats["b1"].pieces[0].state = "done"
    assert replan(a, "b1", "offline", 1.0) is None
    assert all(len(b.pieces) == 1 for b in a.boats.values())


def test_replan_respects_the_fuel_of_the_takers() -> None:
    a = _survey(max_piece_m=250)
    r = replan(a, "b2", "aborted", 1.0, max_piece_m=250)
    assert r is not None
    assert r.moved_m == {}
    assert any("fleet.max_piece_m" in n for n in a.notes)


def test_from_dict_refuses_what_is_not_an_assignment() -> None:
    with pytest.raises(FleetError, match="not an assignment"):
        Assignment.from_dict({"survey": "x"})
    assert math.isfinite(_survey().boats["b3"].left_m(F))


def _far(pts: list[tuple[float, float]], ob: list[tuple[float, float]]) -> float:
    """The least distance of a polyline, sampled every 0.25 m, to an obstacle segment."""
    best = math.inf
    for (a0, a1), (b0, b1) in itertools.pairwise(pts):
        n = max(int(math.dist((a0, a1), (b0, b1)) / 0.25), 1)
        for i in range(n + 1):
            q = (a0 + (b0 - a0) * i / n, a1 + (b1 - a1) * i / n)
            best = min(best, seg_distance(q, *ob))
    return best


def test_the_filter_cuts_lanes_where_they_pass_within_the_separation_of_an_obstacle() -> None:
    # Two lanes 10 m apart and their turn; a failed boat stopped on the first, 40-45 m east.
    work = Chunk([(0.0, 0.0), (0.0, 100.0), (10.0, 100.0), (10.0, 0.0)], [0, CONNECTOR, 1])
    ob = [(0.0, 40.0), (0.0, 45.0)]
    runs, near = clear_of(work, [ob], 15.0)
    # Lane 0 up to 25 m east; lane 0 from 60 m, the turn, lane 1 back to ~56 m; lane 1 from
    # ~29 m on: the three runs in their order, each at least the separation off.
    assert len(runs) == 3
    assert runs[0].units == [0]
    assert runs[0].pts[-1][1] == pytest.approx(25.0, abs=1.0)
    assert runs[1].units == [0, CONNECTOR, 1]
    assert runs[1].pts[0][1] == pytest.approx(60.0, abs=1.0)
    assert runs[1].pts[-1][1] == pytest.approx(45 + math.sqrt(125), abs=1.0)
    assert runs[2].units == [1]
    assert runs[2].pts[0][1] == pytest.approx(40 - math.sqrt(125), abs=1.0)
    assert runs[2].pts[-1] == (10.0, 0.0)
    for r in runs:
        assert _far(r.pts, ob) >= 15.0 - 0.05
        assert len(r.pts) == len(r.units) + 1  # one leg a leg, not one a metre
    # What is left: the two parts near it, about 35 m of lane 0 and 27 m of lane 1.
    assert [c.units for c in near] == [[0], [1]]
    assert near[0].length == pytest.approx(35.0, abs=2.0)
    assert near[1].length == pytest.approx(2 * math.sqrt(125) + 5, abs=2.0)
    assert sum(r.length for r in runs) + sum(c.length for c in near) == pytest.approx(work.length)
    # No obstacle, or no separation: the route whole.
    assert clear_of(work, [], 15.0) == ([work], [])
    assert clear_of(work, [ob], 0.0) == ([work], [])
    # A transit is near when any of it passes within the separation.
    assert path_near([(-20.0, 42.0), (20.0, 42.0)], [ob], 15.0)
    assert not path_near([(-20.0, 70.0), (20.0, 70.0)], [ob], 15.0)


def test_replan_gives_nothing_within_the_separation_of_the_failed_boat_and_says_so() -> None:
    a = _survey()
    for b in a.boats.values():
        b.pieces[0].state = "running"
    b2 = a.boats["b2"].pieces[0]
    b2.leg, b2.leg_fraction = 0, 0.5  # on lane 2 (north 20), 50 m east
    ob = [(20.0, 50.0), (20.0, 55.0)]
    a.obstacles["b2"] = Obstacle("b2", F.to_geodetic(*ob[0]), F.to_geodetic(*ob[1]), "off", 1.0)
    r = replan(a, "b2", "offline", 100.0, positions={"b2": (20.0, 50.0)}, min_separation_m=15)
    assert r is not None
    new = [p for b in a.boats.values() for p in b.pieces[1:]]
    assert new
    for p in new:
        assert _far(p.local(F), ob) >= 15.0 - 0.05, p
    # The parts of lanes 2 and 3 near it are left, named, in the re-plan and the assignment.
    assert {tuple(x["units"]) for x in r.left_near} == {(2,), (3,)}
    assert all(x["near"] == "b2" and x["boat"] == "b2" for x in r.left_near)
    assert all(x["what"] == "lane" for x in r.left_near)
    assert a.left_near == r.left_near
    assert any("within 15 m of b2" in n for n in a.notes)
    # Lanes partly left are never done; the survey still ends (nothing left that can be).
    for b in a.boats.values():
        for p in b.pieces:
            if p.state in ("running", "pending"):
                p.state = "done"
    assert not a.work_left()
    assert {2, 3}.isdisjoint(a.units_done())
    d = json.loads(json.dumps(a.as_dict()))
    assert d["obstacles"][0]["boat"] == "b2"
    assert d["left_near"] == r.left_near
    assert Assignment.from_dict(d).as_dict() == d


def _two_failed(**kw: Any) -> tuple[Assignment, Replan | None]:
    a = assign(
        "pond", ORIGIN, 3.0, ["b1", "b2", "b3"],
        [_lanes([0], 0), _lanes([40], 1), _lanes([80], 2)],
    )  # fmt: skip
    for b in a.boats.values():
        b.pieces[0].state = "running"
    a.boats["b3"].status = "failed"  # failed before, stopped at 18 m north, 95 m east
    a.obstacles["b3"] = Obstacle("b3", F.to_geodetic(18, 95), F.to_geodetic(18, 95), "x", 1.0)
    a.obstacles["b2"] = Obstacle("b2", F.to_geodetic(40, 0), F.to_geodetic(40, 5), "x", 1.0)
    # b2's lane is clear from 25 m east; b1 (its queue ends at 0, 100) would cross b3 to it.
    r = replan(a, "b2", "offline", 2.0, positions={"b2": (40.0, 0.0)}, min_separation_m=15, **kw)
    return a, r


def test_replan_sends_a_transit_round_a_failed_boat() -> None:
    a, r = _two_failed()
    assert r is not None
    (piece,) = a.boats["b1"].pieces[1:]
    way = piece.local(F)
    assert _far(way, [(18.0, 95.0), (18.0, 95.0)]) >= 15.0 - 0.05
    assert _far(way, [(40.0, 0.0), (40.0, 5.0)]) >= 15.0 - 0.05
    assert len(way) > 3  # round the ring, not straight
    # b2's lane part is entered at its end nearer b1 (40, 100) and flown west to the cut
    # (entered from its far end, the turn into it swings back toward where it came from).
    assert math.dist(way[-1], (40.0, 25.0)) < 1.5, way
    assert [x["what"] for x in r.left_near] == ["lane"]
    assert r.left_near[0]["near"] == "b2"


def test_replan_hands_out_no_transit_that_must_pass_a_failed_boat() -> None:
    # Every way there passes next to b3 (a narrow channel, say): the part is left.
    def channel(p: tuple[float, float], q: tuple[float, float]) -> list[tuple[float, float]]:
        return [p, (18.0, 95.0), q]

    a, r = _two_failed(transit=channel)
    assert r is not None
    assert r.moved_m == {}
    assert len(a.boats["b1"].pieces) == 1
    kinds = {(x["what"], x["near"]) for x in r.left_near}
    assert kinds == {("lane", "b2"), ("transit", "b3")}
    (t,) = [x for x in r.left_near if x["what"] == "transit"]
    assert t["for"] == "b1"
    assert t["units"] == [1]
    assert any("transit [1] of b2's work" in n and "b3" in n for n in a.notes)


def test_a_boat_whose_own_lanes_run_into_a_failed_boat_skips_that_part() -> None:
    a = _survey()
    for b in a.boats.values():
        b.pieces[0].state = "running"
    a.boats["b2"].status = "failed"
    ob = [(20.0, 50.0), (20.0, 55.0)]
    a.obstacles["b2"] = Obstacle("b2", F.to_geodetic(*ob[0]), F.to_geodetic(*ob[1]), "off", 1.0)
    # b1 at the start of lane 1 (north 10, flown west): 10 m from the hull at 50-55 m east.
    b1 = a.boats["b1"].pieces[0]
    b1.leg, b1.leg_fraction = 2, 0.0
    assert reroute(a, "b1", positions={"b1": (10.0, 100.0)}, min_separation_m=15)
    assert b1.state == "moved"
    new = a.boats["b1"].pieces[1:]
    assert len(new) == 2  # lane 1 east of the hull, then west of it, round it between
    for p in new:
        assert p.state == "pending"
        assert _far(p.local(F), ob) >= 15.0 - 0.05, p
    assert [x["boat"] for x in a.left_near] == ["b1"]
    assert a.left_near[0]["units"] == [1]
    assert a.left_near[0]["near"] == "b2"
    # b3's lanes (north 40, 50) stay 20 m off it, beyond the cut's reach at a 12 m hull
    # clearance (12 + 5): left alone.
    assert not reroute(
        a, "b3", positions={"b3": (40.0, 0.0)}, min_separation_m=15, hull_clearance_m=12
    )
    assert a.boats["b3"].pieces[0].state == "running"


def _lane_by_hull() -> Assignment:
    """b1 flying lane 0 (north 0, east), lane 1 back 30 m south; b2 failed 17 m north of lane 0."""
    a = assign("pond", ORIGIN, 3.0, ["b1", "b2"], [_lanes([0, -30], 0), _lanes([60], 2)])
    a.boats["b1"].pieces[0].state = "running"
    a.boats["b2"].status = "failed"
    a.obstacles["b2"] = Obstacle("b2", _ll(17, 50), _ll(17, 50), "offline", 100.0, True)
    return a


def test_reroute_acts_at_the_reach_the_replan_cuts_at_and_only_once() -> None:
    # The three-boat flight ended blocked (0.922): b1's own lane passed 10-15 m off the
    # hull, which reroute (acting within the clearance) left, while the separation rule
    # (the clearance + 2 m) kept b1 short of it for ever. Lane 0 passes 17 m off a hull
    # kept 15 m clear of: within the cut's 20 m, so it is cut there.
    a = _lane_by_hull()
    assert reroute(a, "b1", positions={"b1": (0.0, 0.0)}, min_separation_m=15, now=100.0)
    hull = [(17.0, 50.0), (17.0, 50.0)]
    new = a.boats["b1"].pieces[1:]
    assert new
    for p in new:
        pts, units = p.local(F), p.units
        for k, u in enumerate(units):
            if u != CONNECTOR:
                assert _far(pts[k : k + 2], hull) >= 20.0 - 0.05, p
        assert _far(pts, hull) >= 15.0 - 0.05, p
    assert {tuple(x["units"]) for x in a.left_near} >= {(0,)}
    # What it cut clear is clear: asked again (every tick), it leaves it alone. (Acting at
    # the cut's reach on the transits too re-cut the re-plan's own pieces, their transits
    # only the clearance off: the supervisor's dead-boat test lost its re-planned pieces.)
    version = a.version
    assert not reroute(a, "b1", positions={"b1": (0.0, 0.0)}, min_separation_m=15, now=100.0)
    assert a.version == version


def test_the_replans_own_pieces_are_not_cut_again() -> None:
    a = _survey()
    for b in a.boats.values():
        b.pieces[0].state = "running"
    b2 = a.boats["b2"].pieces[0]
    b2.leg, b2.leg_fraction = 0, 0.5
    ob = [(20.0, 50.0), (20.0, 57.0)]
    a.obstacles["b2"] = Obstacle("b2", F.to_geodetic(*ob[0]), F.to_geodetic(*ob[1]), "off", 1.0)
    r = replan(a, "b2", "offline", 1.0, positions={"b2": (20.0, 50.0)}, min_separation_m=15)
    assert r is not None
    assert r.moved_m
    # b1 and b3 are far off the hull, their queues now end with b2's clear runs.
    for bid in r.moved_m:
        b = a.boats[bid]
        b.pieces[0].state = "done"
        assert not reroute(a, bid, positions={}, min_separation_m=15, now=1.0), bid


def test_a_hull_not_seen_is_kept_clear_of_as_far_as_it_may_have_drifted() -> None:
    ob = Obstacle("b2", _ll(17, 50), _ll(17, 50), "offline", 100.0, True, seen_t=98.0,
                  drift_m_s=0.1)  # fmt: skip
    assert ob.radius_m(98.0) == 0.0
    assert ob.radius_m(158.0) == pytest.approx(6.0)
    back = Obstacle.from_dict(json.loads(json.dumps(ob.as_dict())))
    assert (back.seen_t, back.drift_m_s) == (98.0, 0.1)
    # Seen at 98 s: at 100 s lane 0, 17 m off, is beyond a 10 m clearance + 5 m (+ 0.2 m of
    # drift); two minutes on the hull may be 12 m nearer: lane 0's middle is cut then.
    a = _lane_by_hull()
    a.obstacles["b2"] = ob
    assert not reroute(
        a, "b1", positions={"b1": (0.0, 0.0)}, min_separation_m=15, hull_clearance_m=10,
        now=100.0,
    )  # fmt: skip
    assert reroute(
        a, "b1", positions={"b1": (0.0, 0.0)}, min_separation_m=15, hull_clearance_m=10,
        now=220.0,
    )  # fmt: skip
    # Cut round the hull as it may be a minute on (10 + 0.1 × 182 + 5 m).
    reach = 10.0 + 0.1 * (220.0 + 60.0 - 98.0) + 5.0
    for p in a.boats["b1"].pieces[1:]:
        pts = p.local(F)
        for k, u in enumerate(p.units):
            if u != CONNECTOR:
                assert _far(pts[k : k + 2], [(17.0, 50.0), (17.0, 50.0)]) >= reach - 0.05
    # The re-plan's cut grows the same way.
    b = _survey()
    for bp in b.boats.values():
        bp.pieces[0].state = "running"
    b.obstacles["b2"] = Obstacle("b2", _ll(20, 50), _ll(20, 50), "off", 0.0, drift_m_s=0.1)
    early = replan(copy.deepcopy(b), "b2", "offline", 0.0, positions={}, min_separation_m=15)
    late = replan(b, "b2", "offline", 100.0, positions={}, min_separation_m=15)
    assert early is not None
    assert late is not None
    left = [sum(x["length_m"] for x in r.left_near) for r in (early, late)]
    assert left[1] > left[0] + 10.0, left


def test_the_ring_round_a_hull_keeps_to_the_water() -> None:
    # A hull 3 m north of lane 0, by the south shore (water: north of -12 m): the shorter
    # way round, south, runs through ring points on land (the transit would cross it).
    hull = [(3.0, 50.0), (3.0, 50.0)]

    def water(p: tuple[float, float]) -> bool:
        return p[0] > -12.0

    go = around(straight, [hull], 15.0, water=water)
    way = go((0.0, 0.0), (0.0, 100.0))
    assert len(way) > 2
    assert all(water(p) for p in way), way
    assert _far(way, hull) >= 15.0 - 0.05
    # Without the water, the shorter way round goes over the shore.
    dry = around(straight, [hull], 15.0)((0.0, 0.0), (0.0, 100.0))
    assert not all(water(p) for p in dry)


def test_a_way_out_from_within_a_hulls_reach_comes_no_nearer() -> None:
    # The hull came to rest 4 m from a boat: a transit from there round it goes away.
    hull = [(4.0, 0.0), (4.0, 0.0)]
    go = around(straight, [hull], 10.0)
    way = go((0.0, 0.0), (20.0, 0.0))  # beyond it: the straight way runs through it
    assert len(way) > 2
    assert _far(way, hull) >= 4.0 - 0.5
    # Straight on past its side, away from it from the start, is clear as it is.
    assert go((0.0, 0.0), (0.0, 60.0)) == [(0.0, 0.0), (0.0, 60.0)]

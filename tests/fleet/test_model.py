"""The assignment model: progress, units done, the re-plan of a failed boat, JSON round trip."""

from __future__ import annotations

import json
import math

import pytest

from companiond import geo
from companiond.fleet.model import (
    CONNECTOR,
    Assignment,
    Chunk,
    FleetError,
    PlannedPiece,
    assign,
    balance,
    leg_fraction,
    leg_time_s,
    remaining,
    replan,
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

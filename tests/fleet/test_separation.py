"""The separation rule: the boat with less work keeps station until the other has passed."""

from __future__ import annotations

import itertools
import math

import numpy as np

from companiond.fleet.separation import (
    Mover,
    Tracks,
    along,
    closest,
    decide,
    least,
    track,
    tracks,
)

SEP = 15.0


def _ahead(
    path: list[tuple[float, float]], s: float
) -> tuple[tuple[float, float], list[tuple[float, float]]]:
    """Where a boat `s` metres along its path is, and the points still ahead of it."""
    pos = along(path[0], path[1:], s)
    done = 0.0
    for i in range(1, len(path)):
        done += math.dist(path[i - 1], path[i])
        if done > s + 1e-9:
            return pos, path[i:]
    return pos, []


def _fly(boats: dict[str, list[tuple[float, float]]], left: dict[str, float]) -> float:
    """Fly kinematic boats at 3 m/s along their paths under the rule; the least distance
    between any two (a boat told to wait stops at once: the rule's stop is farther)."""
    s = dict.fromkeys(boats, 0.0)
    waiting: dict[str, str] = {}
    best = math.inf
    dt = 0.2
    for _ in range(3000):
        now = {k: _ahead(p, s[k]) for k, p in boats.items()}
        movers = [
            Mover(k, now[k][0], now[k][1], 3.0, left[k] - s[k],
                  moving=k not in waiting and bool(now[k][1]), yielding=k in waiting,
                  waits_for=waiting.get(k))
            for k in boats
        ]  # fmt: skip
        waiting = dict(decide(movers, SEP).wait)
        for k in boats:
            if k not in waiting and now[k][1]:
                s[k] += 3.0 * dt
        pos = [_ahead(p, s[k])[0] for k, p in boats.items()]
        best = min(best, *(math.dist(a, b) for a, b in itertools.combinations(pos, 2)))
        if not any(_ahead(p, s[k])[1] for k, p in boats.items()):
            return best
    raise AssertionError("a boat never finished")


def test_crossing_boats_never_come_within_the_separation() -> None:
    # A east-west through the origin, B south-north through it: they would meet there.
    paths = {"a": [(0.0, -100.0), (0.0, 100.0)], "b": [(-100.0, 0.0), (100.0, 0.0)]}
    assert _fly(paths, {"a": 200.0, "b": 150.0}) >= SEP


def test_head_on_boats_on_one_line_keep_apart() -> None:
    paths = {"a": [(0.0, -80.0), (0.0, 80.0), (40.0, 80.0)],
             "b": [(0.0, 80.0), (20.0, 80.0), (20.0, -80.0)]}  # fmt: skip
    assert _fly(paths, {"a": 300.0, "b": 100.0}) >= SEP


def test_the_boat_with_less_work_waits_and_the_other_never_does() -> None:
    a = Mover("a", (0.0, -30.0), [(0.0, 100.0)], 3.0, 500.0, moving=True)
    b = Mover("b", (-30.0, 0.0), [(100.0, 0.0)], 3.0, 100.0, moving=True)
    d = decide([a, b], SEP)
    assert d.wait == {"b": "a"}
    d = decide([a, Mover("b", (-30.0, 0.0), [(100.0, 0.0)], 3.0, 900.0, moving=True)], SEP)
    assert d.wait == {"a": "b"}


def test_a_boat_keeping_station_is_not_run_down_by_a_third() -> None:
    # The three-boat flight's 6.5 m (ground truth): b2 kept station for b1, and b3's route
    # ran past where b2 waited. A waiting boat was nobody's to keep clear of (it only ever
    # waited on, for b3 as well): b3 flew by it. Now b3 waits for b2 until b2 has gone.
    paths = {
        "b1": [(0.0, -60.0), (0.0, 150.0)],  # east along n = 0: b2 waits for it
        "b2": [(-60.0, 0.0), (60.0, 0.0)],  # north along e = 0, across b1's lane
        "b3": [(-60.0, 60.0), (-60.0, -100.0)],  # west along n = -60, through b2's spot
    }
    # The old rule: 0.0 m (b3 through b2); now 23 m.
    assert _fly(paths, {"b1": 210.0, "b2": 200.0, "b3": 160.0}) >= SEP
    # One tick of it: b2 waits for b1, and b3, coming its way, waits for b2.
    b1 = Mover("b1", (0.0, -50.0), [(0.0, 150.0)], 3.0, 200.0, moving=True)
    b2 = Mover("b2", (-60.0, 0.0), [(60.0, 0.0)], 3.0, 200.0, moving=False, yielding=True,
               waits_for="b1")  # fmt: skip
    b3 = Mover("b3", (-60.0, 60.0), [(-60.0, -100.0)], 3.0, 160.0, moving=True)
    assert decide([b1, b2, b3], SEP).wait == {"b2": "b1", "b3": "b2"}
    # Where b3 passes clear of b2's spot, it flies on.
    b3 = Mover("b3", (-90.0, 60.0), [(-90.0, -100.0)], 3.0, 160.0, moving=True)
    assert decide([b1, b2, b3], SEP).wait == {"b2": "b1"}


def test_a_boat_waiting_on_the_others_route_is_let_go_and_the_other_waits() -> None:
    # The next flight's 0.3 m: b2 was stopped for b3 where b3's route would cross b2's lane,
    # on that route; waiting for b3, b2 was passed by it (the one waited for had the way).
    # Now the one whose stop keeps the two farther apart waits: b3; b2 goes on.
    b2 = Mover("b2", (0.0, 0.0), [(-100.0, 0.0)], 3.0, 200.0, moving=False, yielding=True,
               waits_for="b3")  # fmt: skip
    b3 = Mover("b3", (0.0, 20.0), [(0.0, -100.0)], 3.0, 100.0, moving=True)
    assert decide([b2, b3], SEP).wait == {"b3": "b2"}
    # The flight after: b2, waiting for b1 9 m off b1's way, was passed at 9 m (10 m
    # separation) though b1 stopped would have kept 13 m clear of b2 flying on (short of
    # the 5 m that a swap had to gain): b1 waits now.
    b2 = Mover("b2", (0.0, 0.0), [(0.0, 100.0)], 3.0, 200.0, moving=False, yielding=True,
               waits_for="b1")  # fmt: skip
    b1 = Mover("b1", (20.5, 9.0), [(0.0, 9.0), (0.0, 100.0)], 3.0, 300.0, moving=True)
    assert decide([b1, b2], 10.0).wait == {"b1": "b2"}
    # Waiting clear of the other's route, b2 waits on until b3 has crossed its lane.
    b2 = Mover("b2", (-30.0, 0.0), [(100.0, 0.0)], 3.0, 200.0, moving=False, yielding=True,
               waits_for="b3")  # fmt: skip
    b3 = Mover("b3", (0.0, 60.0), [(0.0, -100.0)], 3.0, 100.0, moving=True)
    assert decide([b2, b3], SEP).wait == {"b2": "b3"}


def test_three_boats_waiting_in_a_ring_are_untangled() -> None:
    # The three-boat flight's last tick before it stood still (positions and routes from its
    # record): b1 waited for b3, b3 for b2, b2 for b1 (each stopped for a boat that waits,
    # through another, for it), for minutes. Now b1 and b2 go on.
    routes = {
        "b1": [
            (-2.6, 17.7), (-2.8, 19.7), (-2.6, 21.8), (-1.4, 30.0), (-0.9, 32.0), (0.1, 33.8),
            (1.7, 35.1), (3.6, 35.8), (5.7, 35.9), (7.8, 35.9), (9.8, 35.9), (11.9, 35.9),
            (14.0, 35.9), (18.1, 35.9), (24.4, 35.9), (53.4, 35.9), (55.5, 35.9), (57.5, 35.5),
            (59.3, 34.4), (60.6, 32.8), (61.2, 30.9), (62.2, 24.7),
        ],
        "b2": [
            (6.6, 0.1), (4.5, 0.1), (2.5, 0.6), (0.8, 1.7), (-0.5, 3.4), (-1.3, 5.1),
            (-1.6, 7.0), (-1.3, 8.9), (-0.4, 10.6), (1.0, 11.9), (2.7, 12.7), (4.6, 12.9),
            (19.2, 13.5), (20.7, 13.4), (22.1, 12.9), (23.3, 12.1), (24.9, 10.8), (26.8, 10.0),
            (28.9, 9.9), (35.1, 9.9), (37.2, 10.0), (39.1, 10.8), (40.7, 12.1), (41.7, 13.9),
            (42.1, 15.9), (42.1, 20.1), (41.7, 22.1), (40.7, 23.9), (39.1, 25.2), (37.2, 26.0),
            (35.1, 26.1), (28.9, 26.1), (26.8, 26.0), (24.9, 25.2), (23.3, 23.9), (22.3, 22.1),
            (21.9, 20.1), (21.9, 15.9), (22.3, 13.9), (23.3, 12.1),
        ],
        "b3": [
            (53.8, 32.2), (55.1, 30.6), (55.8, 28.7), (55.8, 26.6), (52.0, 5.4), (51.4, 3.6),
            (50.3, 2.1), (48.7, 1.0), (46.8, 0.5), (44.9, 0.6), (13.6, 7.0), (11.7, 7.7),
            (10.2, 9.0), (9.2, 10.7), (8.8, 12.7), (9.0, 14.7), (9.9, 16.4), (11.4, 17.8),
            (13.2, 18.7), (15.2, 18.8), (17.1, 18.4), (18.8, 17.3), (20.0, 15.7), (20.7, 13.8),
            (20.7, 11.8), (18.8, 1.2),
        ],
    }  # fmt: skip
    here = {"b1": (-3.7, 12.6), "b2": (26.3, 0.8), "b3": (59.6, 26.9)}
    left = {"b1": 92.0, "b2": 122.6, "b3": 108.0}
    ring = {"b1": "b3", "b2": "b1", "b3": "b2"}
    boats = [Mover(b, here[b], routes[b], 3.0, left[b], moving=False, yielding=True,
                   waits_for=ring[b]) for b in ring]  # fmt: skip
    assert decide(boats, 10.0).wait == {"b3": "b2"}


def test_far_apart_boats_do_not_wait_and_a_stopped_boat_holds_nobody() -> None:
    a = Mover("a", (0.0, 0.0), [(0.0, 100.0)], 3.0, 500.0, moving=True)
    b = Mover("b", (200.0, 0.0), [(200.0, 100.0)], 3.0, 100.0, moving=True)
    assert decide([a, b], SEP).wait == {}
    dead = Mover("a", (0.0, 10.0), [(0.0, 100.0)], 3.0, 900.0, moving=False)
    b = Mover("b", (-30.0, 0.0), [(100.0, 0.0)], 3.0, 100.0, moving=True)
    assert decide([dead, b], SEP).wait == {}


def test_a_boat_flying_at_a_failed_boat_in_the_water_keeps_station_short_of_it() -> None:
    # The dead boat holds nobody as a boat; as an obstacle (where it stopped) it does.
    dead = Mover("a", (0.0, 10.0), [(0.0, 100.0)], 3.0, 900.0, moving=False)
    b = Mover("b", (-30.0, 0.0), [(100.0, 0.0)], 3.0, 100.0, moving=True)
    ob = {"a": [(0.0, 10.0), (0.0, 17.5)]}
    d = decide([dead, b], SEP, obstacles=ob)
    assert d.wait == {"b": "a"}
    # Where it stops, keeping station, is short of the obstacle by the separation.
    stop = track(b, False)[0]
    assert math.dist(stop, (0.0, 10.0)) > SEP
    # A boat whose route stays clear of it flies on; the obstacle's own boat is not held.
    far = Mover("c", (60.0, 0.0), [(60.0, 100.0)], 3.0, 100.0, moving=True)
    assert decide([dead, far], SEP, obstacles=ob).wait == {}
    # Waiting already, a boat goes on only once clear by more (it does not flap).
    edge = Mover("d", (16.0, 0.0), [(16.0, 100.0)], 3.0, 100.0, moving=True)
    assert decide([dead, edge], SEP, obstacles=ob).wait == {}
    waits = Mover("d", (16.0, 0.0), [(16.0, 100.0)], 3.0, 100.0, moving=False, yielding=True,
                  waits_for="a")  # fmt: skip
    assert decide([dead, waits], SEP, obstacles=ob).wait == {"d": "a"}


def test_a_boat_keeps_a_hulls_own_reach_and_inside_it_may_only_go_away() -> None:
    dead = Mover("a", (0.0, 10.0), [(0.0, 100.0)], 3.0, 900.0, moving=False)
    ob = {"a": [(0.0, 10.0), (0.0, 17.5)]}
    # A lane 10 m off the hull: within the separation (15 m), beyond its reach (6 m).
    b = Mover("b", (10.0, -30.0), [(10.0, 100.0)], 3.0, 100.0, moving=True)
    assert decide([dead, b], SEP, obstacles=ob).wait == {"b": "a"}
    assert decide([dead, b], SEP, obstacles=ob, obstacle_reach_m={"a": 6.0}).wait == {}
    # The hull came to rest 4 m from a boat: it may go on away from it (waiting there is no
    # clearer), not nearer.
    away = Mover("c", (4.0, 10.0), [(30.0, 10.0)], 3.0, 100.0, moving=True)
    assert decide([dead, away], SEP, obstacles=ob, obstacle_reach_m={"a": 6.0}).wait == {}
    nearer = Mover("c", (4.0, 10.0), [(-30.0, 10.0)], 3.0, 100.0, moving=True)
    assert decide([dead, nearer], SEP, obstacles=ob, obstacle_reach_m={"a": 6.0}).wait == {"c": "a"}


def test_a_finished_boat_parks_at_the_nearest_spot_clear_of_the_routes() -> None:
    from companiond.fleet.separation import park_spot, route_distance

    route = [[(-100.0, 30.0), (100.0, 30.0)]]  # another boat's lane north of here, e = 30

    def line(a: tuple[float, float], b: tuple[float, float]) -> list[tuple[float, float]]:
        return [a, b]

    cands = [(0.0, float(e)) for e in range(0, 61, 5)]  # water known along n = 0
    # Clear already: stays.
    assert park_spot((0.0, 0.0), route, cands, 20.0, line, min_separation_m=15.0) is None
    # On the route: the nearest candidate 20 m off it, on the near side.
    spot, way = park_spot((0.0, 30.0), route, cands, 20.0, line, min_separation_m=15.0) or (
        None,
        [],
    )
    assert spot in ((0.0, 10.0), (0.0, 50.0))
    assert way == [(0.0, 30.0), spot]
    assert float(route_distance(np.asarray([spot]), route)[0]) >= 20.0
    # From beside the route (e = 38): the nearer side (e = 50, not back across to e = 10).
    spot, _ = park_spot((0.0, 38.0), route, cands, 20.0, line, min_separation_m=15.0) or (
        None,
        [],
    )
    assert spot == (0.0, 50.0)
    # Nothing clear: the farthest candidate, if farther than where it is.
    near = [(0.0, float(e)) for e in range(25, 36)]
    spot, _ = park_spot((0.0, 30.0), route, near, 20.0, line, min_separation_m=15.0) or (None, [])
    assert spot in ((0.0, 25.0), (0.0, 35.0))
    assert park_spot((0.0, 26.0), route, near, 20.0, line, min_separation_m=15.0) is None


def test_the_vectorised_comparisons_give_what_one_pair_at_a_time_gives() -> None:
    # 60 boats on random routes: the tracks, the nearest-first pick of Tracks and the
    # least distances of `least` against `track` and `closest` one pair at a time.
    rng = np.random.default_rng(7)
    movers = []
    for k in range(60):
        pos = (float(rng.uniform(0, 300)), float(rng.uniform(0, 300)))
        path = [(float(x), float(y)) for x, y in rng.uniform(0, 300, (int(rng.integers(1, 6)), 2))]
        movers.append(Mover(f"m{k}", pos, path, 3.0, 0.0, moving=True))
    tracks = Tracks()
    for m in movers:
        t = track(m, True)
        # The track: from where the boat is, along its path at its speed, then at its end.
        assert np.allclose(t[0], m.pos)
        assert math.dist(t[1], m.pos) <= 3.0 * 0.5 + 1e-9
        tracks.add(m.id, m.pos, t)
    limit, reach = 25.0, 120.0
    for m in movers:
        mine = track(m, True)
        near = [o for o in movers if o.id != m.id and math.dist(o.pos, m.pos) <= reach]
        want = next((o.id for o in near if closest(mine, track(o, True)) < limit), None)
        idx = tracks.near(m.pos, reach, skip=m.id)
        assert [tracks.ids[i] for i in idx] == [o.id for o in near]
        assert tracks.first_within(idx, mine, limit) == want
        if near:
            gaps = least(np.stack([track(o, True) for o in near]), mine)
            assert np.allclose(gaps, [closest(mine, track(o, True)) for o in near])


def test_a_boat_waiting_through_another_is_not_passed_by_the_last_of_the_chain() -> None:
    # The three-boat flight at 15 m: b3 kept station for b2, b2 for b1, and b1's lane ran
    # 9 m past b3; b1 was let pass (b3 waited for it, through b2): 9.0 m apart. Here b1's
    # lane passes b3 at 18 m (within the 20 m kept clear of a boat keeping station);
    # stopped now, b1 keeps 15 m from b3: it waits for b3.
    b1 = Mover("b1", (15.2, 36.2), [(24.4, 35.9), (53.4, 35.9), (55.5, 35.9), (57.5, 35.5)],
               3.0, 51.8, moving=True, brake=(0.4, 1.5), sog_m_s=3.07)  # fmt: skip
    b2 = Mover("b2", (30.0, 14.0), [(30.0, 30.0), (30.0, 45.0)], 3.0, 114.3,
               moving=False, yielding=True, waits_for="b1")  # fmt: skip
    b3 = Mover("b3", (43.1, 26.7), [(35.0, 20.0), (20.0, 10.0)], 3.0, 124.4,
               moving=False, yielding=True, waits_for="b2")  # fmt: skip
    d = decide([b1, b2, b3], 15.0)
    assert d.wait == {"b2": "b1", "b3": "b2", "b1": "b3"}, d
    # Too close already to stop clear of b3, b1 is let pass (stopping would be no better).
    late = Mover("b1", (27.6, 35.9), [(53.4, 35.9), (55.5, 35.9), (57.5, 35.5), (59.3, 34.4)],
                 3.0, 42.4, moving=True, brake=(0.4, 1.5), sog_m_s=3.1)  # fmt: skip
    assert "b1" not in decide([late, b2, b3], 15.0).wait


def _random_fleet(rng: np.random.Generator, n: int, side_m: float) -> list[Mover]:
    """n boats in a square: flying, keeping station for another, held, coasting, stopped."""
    ids = [f"r{k}" for k in range(n)]
    boats = []
    for bid in ids:
        pos = (float(rng.uniform(0, side_m)), float(rng.uniform(0, side_m)))
        legs = rng.uniform(-40, 40, (int(rng.integers(0, 5)), 2)).cumsum(axis=0) + pos
        path = [(float(a), float(b)) for a, b in legs]
        kind = int(rng.integers(0, 5))  # 0-1 flying, 2 keeping station, 3 coasting, 4 stopped
        boats.append(
            Mover(
                bid,
                pos,
                path,
                float(rng.uniform(0.1, 3.5)),  # slower than it brakes from, at times
                float(rng.uniform(0, 500)),
                moving=kind <= 1,
                yielding=kind == 2,
                waits_for=ids[int(rng.integers(0, n))] if kind == 2 else None,
                brake=(float(rng.uniform(0.05, 1.5)), 2.0) if rng.random() < 0.5 else None,
                sog_m_s=float(rng.uniform(0, 3.0)) if kind != 4 or rng.random() < 0.5 else None,
            )
        )
    return boats


def test_the_box_prefilter_decides_what_every_pair_compared_exactly_decides() -> None:
    # 50 seeded random fleets, dense to sparse: who waits, for whom, and every recorded
    # gap are the same with the prefilter as with every pair compared; and the fleets do
    # both wait and leave pairs to the prefilter (the comparison is not empty).
    rng = np.random.default_rng(24)
    waits = dropped = 0
    for case in range(50):
        n = int(rng.integers(2, 60))
        side = float(rng.uniform(30, 600))
        boats = _random_fleet(rng, n, side)
        hulls = {"hull": [(side / 2, side / 2), (side / 2 + 10, side / 2)]} if case % 3 else {}
        exact = decide(boats, SEP, obstacles=hulls, prefilter=False)
        fast = decide(boats, SEP, obstacles=hulls)
        assert fast.wait == exact.wait, case
        assert fast.closest_m == exact.closest_m, case
        # Each boat predicted by itself, every pair compared: the reference of both.
        ref = decide(boats, SEP, obstacles=hulls, prefilter=False, batched=False)
        assert (ref.wait, ref.closest_m) == (exact.wait, exact.closest_m), case
        waits += len(exact.wait)
        tracks = Tracks()
        for m in boats:
            tracks.add(m.id, m.pos, track(m, m.moving))
        for m in boats:
            mine = track(m, True)
            idx = tracks.near(m.pos, math.inf, skip=m.id)
            kept = tracks.may_come_within(idx, mine, SEP + 8.0)
            assert tracks.first_within(kept, mine, SEP + 8.0) == tracks.first_within(
                idx, mine, SEP + 8.0
            ), case
            dropped += idx.size - kept.size
    assert waits > 50
    assert dropped > 1000


def test_the_box_prefilter_keeps_a_boat_near_where_the_other_stops_not_where_it_flies() -> None:
    # m flies slowly (0.1 m/s: its track stays within 2.5 m) but makes 3 m/s now and brakes
    # gently: it stops 45 m on, beside A, which flies there. m keeps station short of a
    # hull, so A, flying by where m stops, waits for it: found only if the prefilter boxes
    # m's stop as well as its track.
    a = Mover("A", (0.0, 45.0), [(0.0, 46.0)], 0.1, 1000.0, moving=True)
    m = Mover(
        "m", (0.0, 0.0), [(0.0, 100.0)], 0.1, 10.0, moving=True, brake=(0.1, 0.0), sog_m_s=3.0
    )
    hull = {"hull": [(0.0, 3.0), (1.0, 3.0)]}
    want = {"m": "hull", "A": "m"}
    assert decide([a, m], SEP, obstacles=hull, prefilter=False).wait == want
    assert decide([a, m], SEP, obstacles=hull).wait == want


def test_a_parking_spot_is_kept_while_it_is_as_clear_as_when_chosen() -> None:
    from companiond.fleet.separation import PARK_KEEP_M, park_kept

    # No spot yet: it parks once where it is is not clear by the clearance.
    assert park_kept(20.0, None, 20.0)
    assert not park_kept(19.9, None, 20.0)
    # A spot chosen fully clear: kept until a route comes PARK_KEEP_M inside the clearance.
    assert park_kept(25.0, 24.0, 20.0)
    assert park_kept(20.0 - PARK_KEEP_M, 24.0, 20.0)
    assert not park_kept(20.0 - PARK_KEEP_M - 0.1, 24.0, 20.0)
    # The farthest when nothing was clear (18 m): kept at 18 m and a little less, not
    # chosen again every RESYNC_S (the re-park every 5 s of the three-boat flight).
    assert park_kept(18.0, 18.0, 20.0)
    assert park_kept(18.0 - PARK_KEEP_M, 18.0, 20.0)
    assert not park_kept(18.0 - PARK_KEEP_M - 0.1, 18.0, 20.0)


def test_every_boats_tracks_at_once_are_each_boats_track_bit_for_bit() -> None:
    # 300 seeded fleets: routes with repeated points, a first point where the boat is, no
    # route at all, speed 0; flying or stopping (braking figures or not, coasting or not).
    rng = np.random.default_rng(5)
    for case in range(300):
        boats = []
        for k in range(int(rng.integers(1, 40))):
            pos = (float(rng.uniform(-300, 300)), float(rng.uniform(-300, 300)))
            legs = rng.uniform(-40, 40, (int(rng.integers(0, 7)), 2)).cumsum(axis=0) + pos
            path = [(float(a), float(b)) for a, b in legs]
            if path and rng.random() < 0.3:
                path.insert(int(rng.integers(0, len(path))), path[int(rng.integers(0, len(path)))])
            if path and rng.random() < 0.1:
                path[0] = pos
            kind = int(rng.integers(0, 4))
            boats.append(
                Mover(f"b{k}", pos, path, float(rng.choice([0.0, 3.0, rng.uniform(0.05, 4)])),
                      0.0, moving=kind <= 1, yielding=kind == 2,
                      brake=(float(rng.uniform(0.05, 1.5)), 2.0) if rng.random() < 0.5 else None,
                      sog_m_s=float(rng.uniform(0, 3)) if rng.random() < 0.7 else None)
            )  # fmt: skip
        flags = [bool(rng.random() < 0.7) for _ in boats]
        want = np.stack([track(m, f) for m, f in zip(boats, flags, strict=True)])
        assert np.array_equal(tracks(boats, flags), want), case
    # A route not all finite is left to `track` (the same numbers, NaN where it has them).
    odd = [Mover("n", (0.0, 0.0), [(math.nan, 1.0)], 3.0, 0.0, moving=True)]
    assert np.array_equal(tracks(odd, True), track(odd[0], True)[None], equal_nan=True)


def test_the_held_starts_at_once_are_the_held_starts_one_by_one() -> None:
    # 40 seeded fleets: the boat each start waits for, of those within reach but itself,
    # their boxes near, and not excluded (a boat waiting for it), found for all at once
    # is the one `near`, `may_come_within` and `first_within` find for each in turn.
    rng = np.random.default_rng(11)
    found = 0
    for case in range(40):
        side = float(rng.uniform(50, 500))
        boats = _random_fleet(rng, int(rng.integers(1, 50)), side)
        flying = Tracks()
        for m in boats:
            flying.add(m.id, m.pos, track(m, m.moving))
        starts = _random_fleet(rng, int(rng.integers(1, 30)), side)
        starts = [
            Mover(f"s{k}", m.pos, m.path, 3.0, 0.0, moving=True) for k, m in enumerate(starts)
        ]
        starts.append(Mover(boats[0].id, boats[0].pos, boats[0].path, 3.0, 0.0, moving=True))
        mines = tracks(starts, True)
        exclude = rng.random((len(starts), len(flying))) < 0.2
        reach, limit = float(rng.uniform(20, 200)), SEP + 8.0
        got = flying.first_within_each(
            [m.pos for m in starts], mines, reach, limit,
            skip=[m.id for m in starts], exclude=exclude,
        )  # fmt: skip
        for r, m in enumerate(starts):
            near = flying.near(m.pos, reach, skip=m.id)
            near = flying.may_come_within(near, mines[r], limit)
            near = np.asarray([k for k in near if not exclude[r, k]], dtype=np.intp)
            assert got[r] == flying.first_within(near, mines[r], limit), (case, r)
            found += got[r] is not None
    assert found > 50


BRAKE = (0.4, 1.5)  # a real daemon's braking figures: 12.75 m from 3 m/s


def test_a_boat_keeping_station_while_it_still_brakes_is_kept_clear_of_where_it_stops() -> None:
    # S was told to keep station (for a failed boat ahead) and still brakes at 3 m/s: it
    # comes to rest 12.75 m on. j's lane passes that stop 11.25 m off, its position 24 m off.
    # Taken as standing where it is (the old rule), S held nobody and j passed it at
    # 11.25 m; at its stop, j waits for it.
    s = Mover("S", (0.0, 0.0), [(100.0, 0.0)], 3.0, 50.0, moving=False, yielding=True,
              waits_for="h", brake=BRAKE, sog_m_s=3.0)  # fmt: skip
    j = Mover("j", (24.0, -60.0), [(24.0, 100.0)], 3.0, 300.0, moving=True, brake=BRAKE,
              sog_m_s=3.0)  # fmt: skip
    hull = {"h": [(45.0, 0.0), (46.0, 0.0)]}
    assert np.allclose(track(s, False), (12.75, 0.0))
    assert decide([s, j], SEP, obstacles=hull).wait == {"S": "h", "j": "S"}
    # At rest (under COAST_M_S), it is where it is.
    still = Mover("S", (0.0, 0.0), [(100.0, 0.0)], 3.0, 50.0, moving=False, yielding=True,
                  waits_for="h", brake=BRAKE, sog_m_s=0.2)  # fmt: skip
    assert np.allclose(track(still, False), (0.0, 0.0))
    assert decide([still, j], SEP, obstacles=hull).wait == {"S": "h"}


def test_a_boat_does_not_stop_within_the_separation_of_a_parked_one_for_a_margin() -> None:
    # m flies north along e = 0, x south along e = 17: they pass 17 m apart, within the
    # 20 m (separation + margin) at which the one with less work keeps station. m would
    # come to rest at (4.75, 0), 12 m from p, parked at (4.75, -12) (a boat nobody waits
    # for: its spot is chosen clear of the routes, or the clearest there was). The old rule
    # stopped m there, for minutes beside p; m flies on past p (passing it as it would
    # with no x) and keeps station once its stop is clear, if it still must.
    m = Mover("m", (-8.0, 0.0), [(100.0, 0.0)], 3.0, 100.0, moving=True, brake=BRAKE,
              sog_m_s=3.0)  # fmt: skip
    x = Mover("x", (60.0, 17.0), [(-100.0, 17.0)], 3.0, 300.0, moving=True, brake=BRAKE,
              sog_m_s=3.0)  # fmt: skip
    p = Mover("p", (4.75, -12.0), [], 3.0, 0.0, moving=False, parked=True, sog_m_s=0.0)
    assert decide([m, x], SEP).wait == {"m": "x"}  # without p: it keeps station
    d = decide([m, x, p], SEP)
    assert d.wait == {}
    assert SEP <= d.closest_m[("x", "m")] < SEP + 5.0
    # Its stop clear of p (p 16 m off): it keeps station.
    far = Mover("p", (4.75, -16.0), [], 3.0, 0.0, moving=False, parked=True, sog_m_s=0.0)
    assert decide([m, x, far], SEP).wait == {"m": "x"}
    # A failed boat (not parked: its own clearance as an obstacle) holds nobody's stop.
    dead = Mover("p", (4.75, -12.0), [], 3.0, 0.0, moving=False)
    assert decide([m, x, dead], SEP).wait == {"m": "x"}
    # x 13 m off: flying on would break the separation itself, so m stops (no better).
    x13 = Mover("x", (60.0, 13.0), [(-100.0, 13.0)], 3.0, 300.0, moving=True, brake=BRAKE,
                sog_m_s=3.0)  # fmt: skip
    assert decide([m, x13, p], SEP).wait == {"m": "x"}


def test_a_boat_let_pass_one_keeping_station_does_not_stop_beside_it_for_a_margin() -> None:
    # s keeps station for m, 12 m off m's lane: m has been let pass it (stopped, s would
    # be in m's way no less). While m passes, x comes by 17 m off: the old rule stopped m
    # beside s, and the two kept station 12 m apart (the three-boat flight's two boats
    # keeping station 14.9 m apart, settling to 14.6 m). m flies on past.
    m = Mover("m", (-8.0, 0.0), [(100.0, 0.0)], 3.0, 100.0, moving=True, brake=BRAKE,
              sog_m_s=3.0)  # fmt: skip
    x = Mover("x", (60.0, 17.0), [(-100.0, 17.0)], 3.0, 300.0, moving=True, brake=BRAKE,
              sog_m_s=3.0)  # fmt: skip
    s = Mover("s", (4.75, -12.0), [(4.75, -100.0)], 3.0, 400.0, moving=False, yielding=True,
              waits_for="m", brake=BRAKE, sog_m_s=0.0)  # fmt: skip
    assert decide([m, x, s], SEP).wait == {"s": "m"}

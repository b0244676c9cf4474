"""The separation rule: the boat with less work keeps station until the other has passed."""

from __future__ import annotations

import math

import numpy as np

from companiond.fleet.separation import Mover, Tracks, along, closest, decide, least, track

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
    """Fly kinematic boats at 3 m/s along their paths under the rule; the least distance."""
    s = dict.fromkeys(boats, 0.0)
    waiting: set[str] = set()
    best = math.inf
    dt = 0.2
    for _ in range(3000):
        now = {k: _ahead(p, s[k]) for k, p in boats.items()}
        movers = [
            Mover(k, now[k][0], now[k][1], 3.0, left[k] - s[k],
                  moving=k not in waiting and bool(now[k][1]), yielding=k in waiting)
            for k in boats
        ]  # fmt: skip
        waiting = set(decide(movers, SEP).wait)
        for k in boats:
            if k not in waiting and now[k][1]:
                s[k] += 3.0 * dt
        a, b = (_ahead(p, s[k])[0] for k, p in boats.items())
        best = min(best, math.dist(a, b))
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


def test_far_apart_boats_do_not_wait_and_a_stopped_boat_holds_nobody() -> None:
    a = Mover("a", (0.0, 0.0), [(0.0, 100.0)], 3.0, 500.0, moving=True)
    b = Mover("b", (200.0, 0.0), [(200.0, 100.0)], 3.0, 100.0, moving=True)
    assert decide([a, b], SEP).wait == {}
    dead = Mover("a", (0.0, 10.0), [(0.0, 100.0)], 3.0, 900.0, moving=False)
    b = Mover("b", (-30.0, 0.0), [(100.0, 0.0)], 3.0, 100.0, moving=True)
    assert decide([dead, b], SEP).wait == {}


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

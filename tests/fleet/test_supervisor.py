"""The supervisor on a real broker against fake boats (tests/fleet/fakeboat.py): dispatch,
re-plan on each kind of failure, bad input, separation, two supervisors, a restart."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import aiomqtt
import pytest

from companiond.config import FleetConfig, MqttConfig
from companiond.fleet.model import Assignment, Obstacle, PlannedPiece, assign, path_near
from companiond.fleet.supervisor import Supervisor, SupervisorRefusedError
from tests.daemon.broker import Broker, needs_mosquitto
from tests.fleet.fakeboat import ORIGIN, TUNING, FakeBoat, fake_boats
from tests.fleet.lanes import lanes
from tests.fleet.lanes import ll as _ll

pytestmark = needs_mosquitto  # MQTT 5: response topics, message expiry


def three_boat_survey(**kw: Any) -> Assignment:
    """Six 60 m lanes, 20 m apart, two a boat."""
    return assign(
        "pond", (ORIGIN.lat, ORIGIN.lon), 3.0, ["b1", "b2", "b3"],
        [lanes([0, 20], 0), lanes([40, 60], 2), lanes([80, 100], 4)], run="t", **kw,
    )  # fmt: skip


def fleet_cfg(**kw: Any) -> FleetConfig:
    """Short limits for tests."""
    opts: dict[str, Any] = {"discover_s": 1.0, "tick_hz": 5.0, "held_limit_s": 3.0,
                            "stuck_s": 3.0, "answer_s": 5.0}  # fmt: skip
    opts.update(kw)
    return FleetConfig(**opts)


def mqtt_cfg(port: int) -> MqttConfig:
    """The shore's broker."""
    return MqttConfig(host="127.0.0.1", port=port, reconnect_min_s=0.1, reconnect_max_s=0.5)


@contextlib.asynccontextmanager
async def events(port: int, survey: str = "pond") -> AsyncIterator[list[dict[str, Any]]]:
    """Collect the survey's events and its retained assignment."""
    got: list[dict[str, Any]] = []
    async with aiomqtt.Client("127.0.0.1", port, protocol=aiomqtt.ProtocolVersion.V5) as c:
        await c.subscribe(f"companiond/fleet/{survey}/#", qos=1)

        async def read() -> None:
            async for m in c.messages:
                if isinstance(m.payload, bytes) and m.payload:
                    # One at a time: the test reads the list while the survey flies.
                    got.append({"topic": m.topic.value, **json.loads(m.payload)})  # noqa: PERF401

        task = asyncio.create_task(read())
        try:
            yield got
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task


def _boats(port: int, **kw: dict[str, Any]) -> list[FakeBoat]:
    starts = {"b1": (-10.0, 0.0), "b2": (30.0, 0.0), "b3": (70.0, 0.0)}
    return [FakeBoat(b, port, pos=starts[b], speed_scale=10.0, **kw.get(b, {})) for b in starts]


async def _supervise(sup: Supervisor, within_s: float = 60.0) -> Assignment:
    async with asyncio.timeout(within_s):
        return await sup.run()


async def test_a_split_survey_completes_and_a_dead_boats_lanes_are_finished(
    broker: Broker,
) -> None:
    boats = _boats(broker.port)
    said: list[str] = []
    async with fake_boats(boats), events(broker.port) as evs:
        # No separation, no hull clearance: every lane of b2's goes on (with it, the parts
        # near where b2 stopped are left: test_a_boat_that_dies_mid_lane_is_kept_clear_of).
        sup = Supervisor(
            three_boat_survey(), mqtt_cfg(broker.port),
            fleet_cfg(min_separation_m=0.0, hull_clearance_m=0.0), say=said.append,
        )  # fmt: skip
        run = asyncio.create_task(_supervise(sup))
        # b2 dies on its first lane.
        while boats[1].leg < 1 or math.dist(boats[1].pos, (40.0, 0.0)) < 20:  # noqa: ASYNC110
            await asyncio.sleep(0.05)
        await boats[1].die()
        a = await run
    assert a.finished
    assert a.units_done() == set(range(6))
    assert a.boats["b2"].status == "failed"
    assert "offline" in (a.boats["b2"].reason or "")
    (r,) = a.replans
    assert r.boat == "b2"
    assert set(r.moved_m) <= {"b1", "b3"}
    assert r.units == [2, 3]
    # Every boat's commands went with a response topic of the supervisor's own; b2's lanes
    # were flown by the others after their own piece.
    starts = [c for b in boats for c in b.commands if c["command"] == "mission.start"]
    parks = [c for c in starts if c["id"].startswith("park-")]  # a finished boat moved aside
    assert len(starts) - len(parks) == 3 + len(r.moved_m)
    assert any("re-plan: b2 offline" in s for s in said)
    kinds = [e.get("kind") for e in evs if e["topic"].endswith("/events")]
    assert "replan" in kinds
    retained = [e for e in evs if e["topic"].endswith("/assignment")][-1]
    assert retained["finished"] is True
    assert retained["units_done"] == 6
    assert sup.render().splitlines()[-1].startswith("  total: 6/6 lanes")


async def test_bad_input_each_gets_a_clear_message_and_the_others_fly(broker: Broker) -> None:
    # b1 is on someone else's mission, b2 refuses its piece, "ghost" has no daemon, b3's
    # piece is over the fuel; one boat ("b4") is fine and flies what can be flown.
    boats = [
        FakeBoat("b1", broker.port, pos=(-10.0, 0.0), speed_scale=3.0,
                 mission={"state": "running", "id": "theirs", "command_id": "operator-7",
                          "leg": 0}),
        FakeBoat("b2", broker.port, pos=(30.0, 0.0), speed_scale=3.0, refuse="outside_geofence"),
        FakeBoat("b4", broker.port, pos=(290.0, 0.0), speed_scale=15.0),
    ]  # fmt: skip
    a = assign(
        "pond", (ORIGIN.lat, ORIGIN.lon), 3.0, ["b1", "b2", "ghost", "b3", "b4"],
        [lanes([0], 0), lanes([20], 1), lanes([40], 2),
         lanes([60, 80, 100, 120, 140, 160, 180, 200, 220, 240, 260, 280], 3),
         lanes([300], 15)],
        max_piece_m=800, run="t",
    )  # fmt: skip
    said: list[str] = []
    async with fake_boats(boats):
        sup = Supervisor(a, mqtt_cfg(broker.port), fleet_cfg(max_piece_m=800), say=said.append)
        a = await _supervise(sup)
    text = "\n".join(said)
    assert "b1 already on a mission (theirs" in text
    assert "unknown boat id: nothing on companiond/ghost/status" in text
    assert "refused its piece (outside_geofence: refused)" in text
    assert "fleet.max_piece_m = 800" in (a.boats["b3"].reason or "")
    assert a.boats["b1"].status == "refused"
    assert a.boats["ghost"].status == "unknown"
    assert a.boats["b2"].status == "refused"
    # b1's own mission was left alone: no command reached it.
    assert not [c for c in boats[0].commands if c["command"] == "mission.start"]
    # b4 flew its own lane and those of b1, b2 and ghost; b3's oversized piece is nobody's.
    assert a.finished
    assert a.units_done() == {0, 1, 2, 15}


async def test_a_boat_that_dies_mid_lane_is_kept_clear_of(broker: Broker) -> None:
    # Found in the three-boat flight: a dead boat's hull stays in the water (its autopilot
    # holds), and the boats given its lanes flew 0.1-12.3 m past it.
    boats = _boats(broker.port)
    async with fake_boats(boats), events(broker.port) as evs:
        # The fake boats' time runs 10 times faster: their coast is 8 s of it.
        sup = Supervisor(three_boat_survey(), mqtt_cfg(broker.port), fleet_cfg(hull_coast_s=0.8))
        run = asyncio.create_task(_supervise(sup))
        while boats[1].leg < 1 or math.dist(boats[1].pos, (40.0, 0.0)) < 20:  # noqa: ASYNC110
            await asyncio.sleep(0.05)
        await boats[1].die()
        died = {b.vid: len(b.track) for b in boats}
        a = await run
        async with asyncio.timeout(5):  # the last retained assignment, on its way to us
            while not [e for e in evs if e["topic"].endswith("/assignment")][-1]["finished"]:  # noqa: ASYNC110
                await asyncio.sleep(0.05)
    wreck = boats[1].pos  # frozen where it died: the ground truth
    assert a.finished
    assert a.boats["b2"].status == "failed"
    ob = a.obstacles["b2"]
    seg = ob.segment(a.frame)
    assert math.dist(seg[0], wreck) < 8.0  # last seen within a telemetry period of it
    # Its coast along its route (no course given): its braking stop at least (2.5 s of
    # 3 m/s without figures), 8 s of its own time at the most (0.8 s at 30 m/s).
    assert 7.0 <= math.dist(seg[0], seg[1]) <= 24.5
    assert ob.drift_m_s == 0.1
    assert ob.seen_t is not None
    assert ob.seen_t <= ob.t
    clearance = sup.cfg.hull_clearance_m
    # No re-planned lane or transit within the hull's clearance of it...
    given = [p for b in a.boats.values() for p in b.pieces if (p.note or "").startswith("from b2")]
    assert given
    for p in given:
        assert not path_near(p.local(a.frame), [seg, [wreck]], clearance), p.id
    # ... nor any boat after it died (ground truth: the fake boats' own positions).
    for b in (boats[0], boats[2]):
        after = b.track[died[b.vid] :]
        assert after
        assert min(math.dist(q, wreck) for q in after) >= clearance - 0.5, b.vid
    # The part left is reported: which lane, how long, near which boat; retained too.
    assert a.left_near
    assert {x["near"] for x in a.left_near} == {"b2"}
    assert 2 in {u for x in a.left_near for u in x["units"]}
    retained = [e for e in evs if e["topic"].endswith("/assignment")][-1]
    assert [o["boat"] for o in retained["obstacles"]] == ["b2"]
    assert retained["left_near"] == a.left_near
    (r,) = retained["replans"]
    assert r["left_near"] == a.left_near
    kinds = [e.get("kind") for e in evs if e["topic"].endswith("/events")]
    assert "obstacle" in kinds


def test_an_obstacle_is_held_until_its_boat_is_seen_again_or_an_operator_clears_it() -> None:
    said: list[str] = []
    sup = Supervisor(three_boat_survey(), mqtt_cfg(1), fleet_cfg(), say=said.append)
    tel = json.dumps({"lat": _ll(40, 20)[0], "lon": _ll(40, 20)[1], "sog_m_s": 3.0}).encode()
    for bid in ("b2", "b3"):
        sup._on_status(bid, "online")
        sup._take_telemetry(bid, tel)
    sup.fold_telemetry()
    sup._on_status("b2", "offline")  # its last will: failed, an obstacle where it was
    assert "b2" in sup.a.obstacles
    assert sup.a.obstacles["b2"].offline
    sup._on_status("b2", "online")
    sup.fold_telemetry()  # no telemetry since: still not seen
    assert "b2" in sup.a.obstacles
    sup._take_telemetry("b2", tel)
    sup.fold_telemetry()
    assert "b2" not in sup.a.obstacles
    assert any("b2 is no longer an obstacle: its telemetry is back" in s for s in said)
    # A boat failed while online (stuck) is seen all along: only an operator clears it.
    sup._fail("b3", "stuck")
    assert not sup.a.obstacles["b3"].offline
    sup._take_telemetry("b3", tel)
    sup.fold_telemetry()
    assert "b3" in sup.a.obstacles
    sup._on_clear(b"nobody")
    assert any("no failed boat of that name" in s for s in said)
    sup._on_clear(b"b3")
    assert sup.a.obstacles == {}


def test_a_retained_clear_is_not_acted_on() -> None:
    # Retained, an operator's clear would clear the hull again for every supervisor of the
    # survey to come (a restarted one too), long after anyone saw it gone.
    said: list[str] = []
    sup = Supervisor(three_boat_survey(), mqtt_cfg(1), fleet_cfg(), say=said.append)
    tel = json.dumps({"lat": _ll(40, 20)[0], "lon": _ll(40, 20)[1], "sog_m_s": 3.0}).encode()
    sup._on_status("b2", "online")
    sup._take_telemetry("b2", tel)
    sup.fold_telemetry()
    sup._on_status("b2", "offline")
    assert "b2" in sup.a.obstacles
    topic = "companiond/fleet/pond/clear"
    sup._on_message(aiomqtt.Message(topic, b"b2", 1, True, 1, None))
    assert "b2" in sup.a.obstacles
    assert any("retained message on companiond/fleet/pond/clear is not acted on" in m
               for m in said)  # fmt: skip
    sup._on_message(aiomqtt.Message(topic, b"b2", 1, False, 2, None))
    assert "b2" not in sup.a.obstacles


def test_the_obstacle_of_a_boat_failed_online_follows_it() -> None:
    # Held, stuck or aborted, its telemetry still comes: its hull is where that says (it
    # was told to hold, and drifts or glides on), not where it failed.
    sup = Supervisor(three_boat_survey(), mqtt_cfg(1), fleet_cfg(), say=lambda m: None)

    def tel(n: float, e: float, sog: float, cog: float | None = None) -> bytes:
        lat, lon = _ll(n, e)
        return json.dumps({"lat": lat, "lon": lon, "sog_m_s": sog, "cog_deg": cog}).encode()

    sup._on_status("b3", "online")
    sup._take_telemetry("b3", tel(80, 20, 2.0, 90.0))
    sup.fold_telemetry()
    sup._fail("b3", "held by its failsafe")
    ob = sup.a.obstacles["b3"]
    f = sup.frame
    assert math.dist(f.to_ned(*ob.at), (80, 20)) < 0.01
    # Gliding on east along its course, 9 s of its 2 m/s; or along the route it had ahead
    # (its piece, not started, begins at (80, 0)): a second arm.
    assert math.dist(f.to_ned(*ob.to), (80, 38)) < 0.01
    assert ob.via is not None
    assert math.dist(f.to_ned(*ob.via), (80, 2)) < 0.01
    assert len(ob.segment(f)) == 3
    sup._take_telemetry("b3", tel(83, 40, 0.0))
    sup.fold_telemetry()
    ob = sup.a.obstacles["b3"]
    assert math.dist(f.to_ned(*ob.at), (83, 40)) < 0.01
    assert math.dist(f.to_ned(*ob.to), (83, 40)) < 0.01  # at rest now
    assert ob.via is None
    assert not sup.a.obstacles["b3"].offline
    # Seen all along: it has not drifted out of sight.
    seen = sup.a.obstacles["b3"].seen_t
    assert seen is not None
    assert sup.a.obstacles["b3"].radius_m(seen) == 0.0


def test_a_hull_drifts_with_the_force_maps_current_when_faster_than_the_configured() -> None:
    tel = json.dumps({"lat": _ll(40, 20)[0], "lon": _ll(40, 20)[1], "sog_m_s": 0.0}).encode()
    for speed, drift in ((0.3, 0.3), (0.05, 0.1)):

        def current(p: tuple[float, float], v: float = speed) -> tuple[float, float]:
            return (0.0, v)  # the map's predicted current there, flowing east

        sup = Supervisor(
            three_boat_survey(), mqtt_cfg(1), fleet_cfg(hull_drift_m_s=0.1), current=current,
            say=lambda m: None,
        )  # fmt: skip
        sup._on_status("b2", "online")
        sup._take_telemetry("b2", tel)
        sup.fold_telemetry()
        sup._on_status("b2", "offline")
        ob = sup.a.obstacles["b2"]
        assert ob.drift_m_s == pytest.approx(drift)
        seen = ob.seen_t
        assert seen is not None
        assert ob.radius_m(seen + 100.0) == pytest.approx(100.0 * drift)


def test_the_survey_ends_when_every_boat_left_waits_on_a_failed_boat() -> None:
    sup = Supervisor(three_boat_survey(), mqtt_cfg(1), fleet_cfg(), say=lambda m: None)
    a = sup.a
    a.boats["b2"].status = "failed"
    a.obstacles["b2"] = Obstacle("b2", _ll(40, 20), _ll(40, 27), "offline", 1.0, True)
    for p in a.boats["b2"].pieces:
        p.state = "moved"
    a.boats["b3"].waiting_for = "b2"  # kept short of the hull
    a.boats["b1"].waiting_for = "b3"  # waiting for a boat kept short of it
    assert sup._blocked_out()
    assert {x["boat"] for x in a.left_near} == {"b1", "b3"}
    assert {x["near"] for x in a.left_near} == {"b2"}
    assert {u for x in a.left_near for u in x["units"]} == {0, 1, 4, 5}
    # One boat still free to fly: not the end.
    a.left_near.clear()
    a.boats["b1"].waiting_for = None
    assert not sup._blocked_out()
    assert a.left_near == []


async def test_a_stuck_boat_is_held_and_its_lanes_move(broker: Broker) -> None:
    boats = _boats(broker.port, b3={"frozen": True})
    async with fake_boats(boats):
        sup = Supervisor(three_boat_survey(), mqtt_cfg(broker.port), fleet_cfg())
        a = await _supervise(sup)
    assert a.boats["b3"].status == "failed"
    assert "stuck" in (a.boats["b3"].reason or "")
    # Stuck at its start (70, 0), it stays in the water: lane 4's west end, within the
    # separation of it, is left and said so; the rest of its lanes are flown. b2, if it
    # is still to fly lane 3's west end (10 m from b3) when b3 is called stuck, keeps
    # station short of b3, and its lanes are left too (how far b2 got is a race). Lane 5's
    # west end too when the fake boat, stuck, still says it makes 3 m/s: its coast (9 s of
    # that along its route) then reaches within the cut of it.
    left = {u for x in a.left_near for u in x["units"]}
    assert 4 in left
    assert left <= {2, 3, 4, 5}
    assert all(x["near"] == "b3" for x in a.left_near)
    assert a.units_done() == set(range(6)) - left
    assert "b3" in a.obstacles
    # The stuck boat, still online, was told to hold.
    assert any(c["command"] == "hold" for c in boats[2].commands)


@pytest.mark.parametrize("figures", [True, False], ids=["braking-figures", "brake-s-fallback"])
async def test_crossing_pieces_keep_the_separation(broker: Broker, figures: bool) -> None:
    # b1 flies east along n=0, b2 north along e=40: they would meet at (0, 40) together.
    # The fake boats coast to rest on the braking figures they publish (a real daemon's);
    # without figures (an older daemon) they stop at once and BRAKE_S stands in.
    a = assign(
        "pond", (ORIGIN.lat, ORIGIN.lon), 3.0, ["b1", "b2"],
        [PlannedPiece([_ll(0, -40), _ll(0, 120)], [0]),
         PlannedPiece([_ll(-80, 40), _ll(60, 40)], [1])], run="t",
    )  # fmt: skip
    brake = (TUNING.decel_m_s2, TUNING.brake_margin_m) if figures else None
    boats = [
        FakeBoat(b, broker.port, pos=p, speed_scale=3.0, brake=brake)
        for b, p in (("b1", (0.0, -40.0)), ("b2", (-80.0, 40.0)))
    ]
    async with fake_boats(boats):
        sup = Supervisor(a, mqtt_cfg(broker.port), fleet_cfg(min_separation_m=15.0))
        a = await _supervise(sup)
    assert a.units_done() == {0, 1}
    assert all((sup._brake(b) is not None) is figures for b in ("b1", "b2"))
    n = min(len(boats[0].track), len(boats[1].track))
    # The two tracks are sampled together (both at 5 Hz from the start, within a step).
    least = min(
        math.dist(p, q) for p, q in zip(boats[0].track[-n:], boats[1].track[-n:], strict=True)
    )
    assert least >= 15.0, least
    # One gave way: held before its start (the two start together here), or paused and
    # resumed.
    held = [e for e in sup.events if e["kind"] == "wait" and "holds its start" in e["text"]]
    paused = [b for b in boats if any(c["command"] == "mission.pause" for c in b.commands)]
    assert held or paused, sup.events
    for b in paused:
        assert any(c["command"] == "mission.resume" for c in b.commands)


async def test_a_boat_waiting_for_one_is_not_run_down_by_a_third(broker: Broker) -> None:
    # The three-boat flight's close passes (ground truth): a boat waiting for one (paused,
    # or held at its start) was nobody's to keep clear of, and a third flew past it. Here
    # b2 waits for b1 (they would meet at the origin) on b3's lane; b3 must wait for it.
    a = assign(
        "pond", (ORIGIN.lat, ORIGIN.lon), 3.0, ["b1", "b2", "b3"],
        [PlannedPiece([_ll(0, -60), _ll(0, 60)], [0]),
         PlannedPiece([_ll(-40, 0), _ll(40, 0)], [1]),
         PlannedPiece([_ll(-40, 50), _ll(-40, -50)], [2])], run="t",
    )  # fmt: skip
    starts = [(0.0, -60.0), (-40.0, 0.0), (-40.0, 50.0)]
    boats = [FakeBoat(b, broker.port, pos=p, speed_scale=3.0)
             for b, p in zip(["b1", "b2", "b3"], starts, strict=True)]  # fmt: skip
    async with fake_boats(boats):
        sup = Supervisor(a, mqtt_cfg(broker.port), fleet_cfg(min_separation_m=15.0))
        a = await _supervise(sup)
    assert a.units_done() == {0, 1, 2}, sup.render()
    n = min(len(b.track) for b in boats)
    least = min(
        math.dist(p, q)
        for x, y in ((0, 1), (0, 2), (1, 2))
        for p, q in zip(boats[x].track[-n:], boats[y].track[-n:], strict=True)
    )
    assert least >= 15.0, (least, sup.events)
    assert any(e["kind"] == "wait" and e["boat"] == "b3" for e in sup.events), sup.events


async def test_a_boat_that_has_finished_parks_clear_of_the_routes_still_to_be_flown(
    broker: Broker,
) -> None:
    # b1's short lane ends at (0, 30), on b2's long lane north along e = 30, which b2 flies
    # past there after b1 is done. Left where it finished, b1 sits on b2's way (nobody
    # waits for a boat that will not move); parked, it is 20 m off it.
    a = assign(
        "pond", (ORIGIN.lat, ORIGIN.lon), 3.0, ["b1", "b2"],
        [PlannedPiece([_ll(0, 0), _ll(0, 30)], [0]),
         PlannedPiece([_ll(-400, 30), _ll(60, 30)], [1])], run="t",
    )  # fmt: skip
    boats = [FakeBoat("b1", broker.port, pos=(0.0, 0.0), speed_scale=3.0),
             FakeBoat("b2", broker.port, pos=(-400.0, 30.0), speed_scale=10.0)]  # fmt: skip
    async with fake_boats(boats):
        sup = Supervisor(a, mqtt_cfg(broker.port), fleet_cfg(min_separation_m=15.0))
        a = await _supervise(sup)
    assert a.units_done() == {0, 1}
    park = [c for c in boats[0].commands if str(c.get("id", "")).startswith("park-")]
    assert len(park) == 1, boats[0].commands
    assert any(e["kind"] == "park" for e in sup.events)
    end = park[0]["mission"]["waypoints"][-1]
    spot = ORIGIN.to_ned(end["lat"], end["lon"])
    assert abs(spot[1] - 30.0) >= 15.0 + 5.0 - 0.01, spot  # clear of b2's lane + margin
    n = min(len(boats[0].track), len(boats[1].track))
    least = min(
        math.dist(p, q) for p, q in zip(boats[0].track[-n:], boats[1].track[-n:], strict=True)
    )
    assert least >= 15.0, least
    assert boats[0].mission["state"] == "done"  # keeps station at its parking spot


async def test_a_finished_boat_with_no_clear_water_parks_at_the_clearest_and_stays(
    broker: Broker,
) -> None:
    # b1's lane runs south along e = 31 and west along n = -50 to e = 20, 8 m off b2's
    # long lane, north along e = 12 and back along e = 13, which b2 flies past there after
    # b1 is done. No water known to the supervisor (the pieces' waypoints, the tracks flown:
    # b2 flies back over its own) is 20 m (separation + margin) off b2's route: b1 parks at
    # the clearest, its lane's start 18.5 m off it (the fallback), ~9 s away. It keeps
    # that spot while it is as clear as when chosen (`park_kept`): chosen again every 5 s,
    # its park was aborted on the way and sent anew (the three-boat flight's re-park every
    # 5 s, which on one turn-out passed a waiting boat at 11.5 m).
    a = assign(
        "pond", (ORIGIN.lat, ORIGIN.lon), 3.0, ["b1", "b2"],
        [PlannedPiece([_ll(0, 31.5), _ll(-50, 31), _ll(-50, 20)], [0, 0]),
         PlannedPiece([_ll(-60, 12), _ll(300, 12), _ll(300, 13), _ll(-60, 13)], [1, -1, 2])],
        run="t",
    )  # fmt: skip
    boats = [FakeBoat("b1", broker.port, pos=(0.0, 31.5), speed_scale=2.0),
             FakeBoat("b2", broker.port, pos=(-60.0, 12.0), speed_scale=10.0)]  # fmt: skip
    async with fake_boats(boats):
        sup = Supervisor(a, mqtt_cfg(broker.port), fleet_cfg(min_separation_m=15.0))
        a = await _supervise(sup)
    assert a.units_done() == {0, 1, 2}
    park = [c for c in boats[0].commands if str(c.get("id", "")).startswith("park-")]
    # Parked once (never chosen again, never aborted) at the clearest water it knew.
    assert len(park) == 1, boats[0].commands
    assert not any(c["command"] == "mission.abort" for c in boats[0].commands)
    end = park[0]["mission"]["waypoints"][-1]
    spot = ORIGIN.to_ned(end["lat"], end["lon"])
    assert math.dist(spot, (0.0, 31.5)) < 0.5, spot
    clear = sup.live["b1"].park_clear_m
    assert clear is not None
    assert 15.0 <= clear < 15.0 + 5.0, clear  # the fallback: not fully clear
    # It came to rest there and b2 passed it beyond the separation (left where it
    # finished, 8 m off b2's lane: nobody waits for a boat that will not move).
    assert math.dist(boats[0].pos, spot) < 1.0, boats[0].pos
    n = min(len(boats[0].track), len(boats[1].track))
    least = min(
        math.dist(p, q) for p, q in zip(boats[0].track[-n:], boats[1].track[-n:], strict=True)
    )
    assert least >= 15.0, least
    assert boats[0].mission["state"] == "done"


async def test_a_boat_waiting_for_one_that_dies_goes_on_and_finishes_its_lanes(
    broker: Broker,
) -> None:
    # Found when the fleet flight ran on the velocity contract: b1 kept station for b2, b2
    # was SIGKILLed, and b1 was never resumed (the failure cleared what it waited for, so
    # no "go" was ever sent), sat paused until "stuck" and failed too. The two meet far
    # from where they start (beyond the rule's 25 s horizon at 3 m/s), so both start and
    # one is paused on its way.
    a = assign(
        "pond", (ORIGIN.lat, ORIGIN.lon), 3.0, ["b1", "b2"],
        [PlannedPiece([_ll(0, -200), _ll(0, 120)], [0]),
         PlannedPiece([_ll(-240, 40), _ll(60, 40)], [1])], run="t",
    )  # fmt: skip
    boats = [FakeBoat("b1", broker.port, pos=(0.0, -200.0), speed_scale=10.0),
             FakeBoat("b2", broker.port, pos=(-240.0, 40.0), speed_scale=10.0)]  # fmt: skip
    async with fake_boats(boats):
        # The fake boats live 10x faster: a hull's 9 s coast is 0.9 s of theirs.
        cfg = fleet_cfg(min_separation_m=15.0, hull_coast_s=0.9)
        sup = Supervisor(a, mqtt_cfg(broker.port), cfg)
        run = asyncio.create_task(_supervise(sup))
        waiter = None
        while waiter is None:
            await asyncio.sleep(0.05)
            waiter = next(
                (b for b in boats if any(c["command"] == "mission.pause" for c in b.commands)),
                None,
            )
        passer = boats[1] if waiter is boats[0] else boats[0]
        await passer.die()
        a = await run
    assert a.boats[passer.vid].status == "failed"
    assert a.boats[waiter.vid].status != "failed", sup.render()
    # The dead boat's lane is finished by the waiter but for its part within the
    # separation of where the dead boat stopped (left near it, said so).
    assert a.units_done() == {0, 1} - {u for x in a.left_near for u in x["units"]}, sup.render()
    assert [x["near"] for x in a.left_near] == [passer.vid], a.left_near
    paused = [i for i, c in enumerate(waiter.commands) if c["command"] == "mission.pause"]
    resumed = [i for i, c in enumerate(waiter.commands) if c["command"] == "mission.resume"]
    assert resumed
    assert resumed[-1] > paused[0]


async def test_two_supervisors_on_one_survey_refuse_each_other(broker: Broker) -> None:
    boats = _boats(broker.port)
    async with fake_boats(boats):
        first = Supervisor(three_boat_survey(), mqtt_cfg(broker.port), fleet_cfg())
        run = asyncio.create_task(_supervise(first))
        await asyncio.sleep(2.0)
        second = Supervisor(three_boat_survey(), mqtt_cfg(broker.port), fleet_cfg())
        with pytest.raises(SupervisorRefusedError, match="supervised already"):
            await _supervise(second, 10)
        a = await run
    assert a.units_done() == set(range(6))
    # The second never commanded: every start came from the first's pieces.
    ids = {c["id"] for b in boats for c in b.commands if c["command"] == "mission.start"}
    assert ids == {p.id for b in a.boats.values() for p in b.pieces}


def _plan_file(path: Path) -> Path:
    feats = []
    for piece in (lanes([0, 20, 40], 0), lanes([60, 80, 100], 3)):
        coords = [[lon, lat] for lat, lon in piece.waypoints]
        feats.append({"type": "Feature", "geometry": {"type": "LineString",
                      "coordinates": coords}, "properties": {}})  # fmt: skip
    path.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    return path


async def test_a_killed_supervisor_restarted_carries_on_with_the_same_assignment(
    broker: Broker, tmp_path: Path
) -> None:
    import os
    import sys

    from tests.daemon.broker import REPO

    plan = _plan_file(tmp_path / "pond.geojson")
    shore = tmp_path / "shore.toml"
    shore.write_text(f"[mqtt]\nport = {broker.port}\n\n[fleet]\ndiscover_s = 1.0\n")
    boats = [FakeBoat("b1", broker.port, pos=(-10.0, 0.0), speed_scale=5.0),
             FakeBoat("b2", broker.port, pos=(50.0, 0.0), speed_scale=5.0)]  # fmt: skip
    argv = [sys.executable, "-m", "companiond", "fleet", "run", "--plan", str(plan),
            "--boats", "b1,b2", "--config", str(shore), "--no-view",
            "--summary", str(tmp_path / "summary.json")]  # fmt: skip

    async def start(name: str) -> asyncio.subprocess.Process:
        log = (tmp_path / f"{name}.log").open("wb")
        try:
            return await asyncio.create_subprocess_exec(
                *argv, cwd=REPO, env=dict(os.environ), stdout=log, stderr=log
            )
        finally:
            log.close()

    async with fake_boats(boats), events(broker.port) as evs:
        first = await start("first")
        try:
            while not any(b.mission.get("leg") == 1 for b in boats):  # noqa: ASYNC110
                await asyncio.sleep(0.1)
            retained = [e for e in evs if e["topic"].endswith("/assignment")]
            first.kill()
            await first.wait()
            before = retained[-1]
            second = await start("second")
            try:
                async with asyncio.timeout(90):
                    rc = await second.wait()
            finally:
                if second.returncode is None:
                    second.kill()
                    await second.wait()
        finally:
            if first.returncode is None:
                first.kill()
                await first.wait()
    log = (tmp_path / "second.log").read_text()
    assert rc == 0, log
    assert "carrying on with the retained assignment of 'pond'" in log
    after = [e for e in evs if e["topic"].endswith("/assignment")][-1]
    assert after["run"] == before["run"]
    assert after["finished"] is True
    assert after["units_done"] == after["units"] == 10  # a plan file: every leg a unit
    # Each boat got its piece once: the restarted supervisor sent no new mission.
    for b in boats:
        starts = {c["id"] for c in b.commands if c["command"] == "mission.start"}
        assert len(starts) == 1, b.commands
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["complete"] is True

"""Real daemons on simulated boats, one mosquitto, the supervisor: a split survey completes,
a daemon SIGKILLed mid-survey has its lanes finished by the others, and the sims' ground
truth sweeps the water (swept_coverage, the raster judge the coverage tests use).

CI flies the quick pond with two boats (about 90 s); `COMPANIOND_FLEET_FLIGHT=1` adds the
three-boat flight on the default pond at the config's 15 m separation (about 3 real-time
minutes on a loaded machine; `COMPANIOND_FLEET_SEP` overrides the separation) and
the two boats on crossing legs (a minute).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from companiond import geo
from companiond.analysis.demo import (
    DEFAULT_ORIGIN,
    FULL_POND,
    MARGIN_M,
    QUICK_POND,
    Pond,
    pond_water,
    sim_turn_radius_m,
)
from companiond.analysis.evaluate import swept_coverage
from companiond.config import FleetConfig, MqttConfig
from companiond.control.xte import Track
from companiond.coverage.plan import plan_lake
from companiond.fleet.command import Prepared, _on_water, _water_transit
from companiond.fleet.model import assign
from companiond.fleet.supervisor import Supervisor
from companiond.fleet.survey_plan import pieces_from_plan
from companiond.sim.process import SimProcess, sim_process
from tests.daemon.broker import Broker, needs_mosquitto
from tests.daemon.test_daemon import daemon_process
from tests.fleet.flightlog import FlightLog, closest_approach, explain, within

pytestmark = needs_mosquitto
SPEED = 3.0
SEPARATION_M = 10.0  # the quick pond is 40 m across: 15 m would leave one boat waiting
ORIGIN = geo.Origin(*DEFAULT_ORIGIN)


def _daemon_config(path: Path, sim: SimProcess, port: int, vid: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        f"""
[vehicle]
connection = "{sim.mavsdk_url}"

[[sensors]]
name = "sim"
port = "{sim.pty_path}"
baudrate = 115200

[mqtt]
port = {port}
protocol = "5"
vehicle_id = "{vid}"
telemetry_hz = 5
reconnect_min_s = 0.2
reconnect_max_s = 1.0

[control]
mode = "reactive"
cruise_speed_m_s = {SPEED}
lookahead_m = {sim_turn_radius_m(SPEED)}

[recorder]
dir = "{path.parent / "logs"}"
""",
        encoding="utf-8",
    )
    return path


def _heading(a: tuple[float, float], b: tuple[float, float]) -> float:
    n0, e0 = ORIGIN.to_ned(*a)
    n1, e1 = ORIGIN.to_ned(*b)
    return math.degrees(math.atan2(e1 - e0, n1 - n0)) % 360.0


@contextlib.asynccontextmanager
async def _fleet(
    tmp: Path, broker: Broker, pond: Pond, ids: list[str]
) -> AsyncIterator[tuple[Prepared, dict[str, SimProcess], dict[str, Any]]]:
    """The plan, a sim and a daemon per boat (each sim where its piece starts)."""
    water = pond_water(pond)
    plan = plan_lake(
        water,
        spacing=pond.spacing_m,
        margin=MARGIN_M,
        speed=SPEED,
        turn_radius=sim_turn_radius_m(SPEED),
        swath=pond.swath_m,
        boats=len(ids),
    )
    pieces = pieces_from_plan(plan)
    a = assign("pond", DEFAULT_ORIGIN, SPEED, ids, pieces, run="ci")
    from companiond.coverage.transit import Transits

    r = sim_turn_radius_m(SPEED)
    transits = Transits(plan.region, radius=r, clearance=min(r, pond.spacing_m / 2))
    transit = _water_transit(a, plan.frame, transits)
    water = _on_water(a, plan.frame, transits)
    prep = Prepared(a, plan.region, plan.frame, pond.swath_m, transit, water)
    async with contextlib.AsyncExitStack() as stack:
        sims: dict[str, SimProcess] = {}
        procs: dict[str, Any] = {}
        for k, (vid, piece) in enumerate(zip(ids, pieces, strict=True)):
            sims[vid] = await stack.enter_async_context(
                sim_process(
                    no_gusts=True,
                    seed=k + 1,
                    origin=piece.waypoints[0],
                    heading=_heading(piece.waypoints[0], piece.waypoints[1]),
                )
            )
            cfg = _daemon_config(tmp / vid / "c.toml", sims[vid], broker.port, vid)
            procs[vid] = await stack.enter_async_context(daemon_process(cfg, {}))
        yield prep, sims, procs


def _truth_tracks(sims: dict[str, SimProcess]) -> list[tuple[Track, geo.Origin]]:
    out = []
    for sim in sims.values():
        pts = [
            ORIGIN.to_ned(r["lat"], r["lon"]) for r in sim.truth() if r.get("mode") == "OFFBOARD"
        ]
        out.append((Track(mission="fleet", n=[p[0] for p in pts], e=[p[1] for p in pts]), ORIGIN))
    return out


def _truth(sims: dict[str, SimProcess]) -> dict[str, list[dict[str, Any]]]:
    return {vid: sim.truth() for vid, sim in sims.items()}


def _min_distance(sims: dict[str, SimProcess]) -> float:
    """The least distance between two boats at the same time, whatever their mode (truth,
    0.2 s bins: a boat held at its start sits in HOLD)."""
    return float(closest_approach(_truth(sims), ORIGIN)["gap_m"])


def _flown(sup: Supervisor, bid: str) -> float:
    """The share of its first piece a boat has flown."""
    piece = sup.a.boats[bid].pieces[0]
    if piece.state == "done":
        return 1.0
    return piece.done_m(sup.frame) / piece.length_m(sup.frame) if piece.state == "running" else 0.0


def _nearest(sup: Supervisor, bid: str) -> float:
    """How far the nearest other boat is from one, as the supervisor sees them."""
    here = sup.live[bid].pos
    others = [lv.pos for b, lv in sup.live.items() if b != bid and lv.pos is not None]
    return min((math.dist(here, q) for q in others), default=math.inf) if here else 0.0


async def _fly(
    tmp: Path,
    broker: Broker,
    pond: Pond,
    ids: list[str],
    kill: str,
    kill_at: float,
    limit_s: float,
    sep: float = SEPARATION_M,
    *,
    when: str | None = None,
    apart_m: float = 0.0,
    fleet: dict[str, Any] | None = None,
) -> tuple[
    Supervisor,
    float,
    float,
    float,
    float,
    list[dict[str, Any]],
    dict[str, list[dict[str, Any]]],
    float,
]:
    """Fly; kill `kill` once boat `when` (itself by default) has flown `kill_at` of its
    piece, and every other boat is `apart_m` from it (as the supervisor sees them). The
    supervisor, the swept share, the least distance of every two boats in the
    water (any mode, the killed one until killed), of every two in OFFBOARD, of the killed
    boat's hull (after it was killed) to any other, the hull's truth after the kill, every
    boat's truth and when the kill was (Unix time)."""

    def say(m: str) -> None:
        print(f"fleet: {m}", flush=True)

    async with _fleet(tmp, broker, pond, ids) as (prep, sims, procs):
        since = killed_at = time.time()
        sup = Supervisor(
            prep.assignment,
            MqttConfig(port=broker.port, reconnect_min_s=0.2, reconnect_max_s=1.0),
            FleetConfig(discover_s=40.0, min_separation_m=sep, stuck_s=60.0, **(fleet or {})),
            transit=prep.transit,
            water=prep.water,
            say=say,
        )
        flog = FlightLog(sup, tmp / "flight.json")
        run = asyncio.create_task(sup.run())
        try:
            async with flog.running(), asyncio.timeout(limit_s):
                # Killed once `when` has flown `kill_at` of its piece (SIGKILL: no goodbye;
                # the broker sends its last will).
                while _flown(sup, when or kill) <= kill_at or _nearest(sup, kill) < apart_m:  # noqa: ASYNC110
                    await asyncio.sleep(0.2)
                procs[kill].kill()
                killed_at = time.time()
                await run
        finally:
            if not run.done():
                run.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await run
            # Kept whatever happened: the truth, the supervisor's view and decisions.
            truth = _truth(sims)
            flog.write(truth, {"since": since, "pond": pond.name, "killed": kill})
            print(f"flight record: {flog.path}\n{explain(json.loads(flog.path.read_text()))}")
        cov, _ = swept_coverage(_truth_tracks(sims), pond_water(pond), pond.swath_m)
        # Every boat in the water whatever its mode (one held at its start sits in HOLD),
        # the killed one until it was killed; its hull after that is reported apart.
        alive = {b: [r for r in recs if b != kill or r["t"] < killed_at]
                 for b, recs in truth.items()}  # fmt: skip
        gap = float(closest_approach(alive, ORIGIN, since=since)["gap_m"])
        flying = float(closest_approach(truth, ORIGIN, modes={"OFFBOARD"}, since=since)["gap_m"])
        hull = [r for r in truth[kill] if r["t"] >= killed_at]
        wreck = min(
            float(closest_approach({kill: hull, b: truth[b]}, ORIGIN)["gap_m"])
            for b in truth
            if b != kill
        )
    print(sup.render())
    print(
        f"swept {cov:.4f} of the water; boats at least {gap:.1f} m apart ({flying:.1f} m both "
        f"in OFFBOARD); the killed boat's hull, drifting in HOLD, {wreck:.1f} m off another"
    )
    return sup, cov, gap, flying, wreck, hull, truth, killed_at


@pytest.mark.timeout(420)
async def test_two_boats_one_killed_the_other_finishes_the_quick_pond(
    broker: Broker, tmp_path: Path
) -> None:
    # b2 is killed while b1 still has work: once b1 has flown 40 % of its loop (b2 then
    # holds its start, on b1's loop, until b1 has passed; killed at its own 30 % it was
    # always after b1 had finished, and its rest was all left near its hull), and not while
    # b1 passes it (15 m apart: b1 would then be where b2's hull glides to). The sim's
    # water is still (no wind, no current): its hull drifts at 2 cm/s at the most.
    sup, cov, _, flying, wreck, hull, sup_truth, killed = await _fly(
        tmp_path, broker, QUICK_POND, ["b1", "b2"], "b2", 0.4, 300, when="b1", apart_m=15.0,
        fleet={"hull_drift_m_s": 0.02},
    )  # fmt: skip
    a = sup.a
    clearance = sup.cfg.hull_clearance_m
    assert a.finished
    # The hull was in the water after the kill (ground truth), the whole flight on.
    assert hull, "no truth record of the killed boat's hull after the kill"
    assert hull[-1]["t"] - hull[0]["t"] >= 10.0
    assert a.boats["b2"].status == "failed"
    assert "offline" in (a.boats["b2"].reason or "")
    # Every lane is done but those left near the killed boat's hull, which stays in the
    # water (said in left_near).
    left = {u for x in a.left_near for u in x["units"]}
    assert a.units_done() | left == set(range(a.units)), sup.render()
    assert all(x["near"] == "b2" for x in a.left_near)
    # b2's loop went to b1, beyond the reach of its hull (the far side of the island), and
    # b1 flew it; nobody came within the hull clearance of the hull (ground truth).
    (r,) = a.replans
    assert r.moved_m.get("b1", 0.0) > 0.0, r
    given = [p for p in a.boats["b1"].pieces if "from b2" in (p.note or "")]
    assert given
    assert all(p.state == "done" for p in given), [(p.id, p.state) for p in given]
    assert wreck >= clearance, wreck
    # The separation, on the ground truth. On this 40 m pond (loops 8 m apart) the two
    # never fly together: b2's start is held until b1 is clear by the resume margin, and b2
    # is killed while it holds it. Every time they were within the separation, b2 stood in
    # HOLD where it started (b1 flying past a boat that waits for it: 5.0 m, the geometry,
    # b2's start on b1's loop); a b2 that started, or moved, that near b1 fails here (started
    # at the pause margin and paused a tick later, it wandered to 4.5-5.0 m of b1, in
    # OFFBOARD). Killed in flight on this pond, b2's coast (27 m) leaves all its loop near
    # its hull, nothing to hand on (swept 0.80). Boats both flying: the three-boat and
    # crossing flights, and tests/fleet/test_supervisor.py.
    alive = {b: [r for r in recs if r["t"] < killed] for b, recs in sup_truth.items()}
    assert alive["b2"], "no truth record of b2 before the kill"
    held = ORIGIN.to_ned(alive["b2"][0]["lat"], alive["b2"][0]["lon"])
    close = within(alive, ORIGIN, SEPARATION_M)
    assert close  # b1 passed it (else this judges nothing)
    for c in close:
        assert c["mode"]["b2"] == "HOLD", c
        assert math.dist(c["pos"]["b2"], held) < 1.0, (c, held)
    assert flying == math.inf or flying >= SEPARATION_M, flying
    # Swept: the hull's reach (6 m, lanes cut 5 m beyond) on a 40 m pond is left. 0.919 and
    # 0.930 measured (0.979-0.983 when b1 entered its part from the far end: the turn back
    # swept water toward the hull, to 6.4 m of it); 0.848 kept 15 m clear of it; >= 0.97
    # flying past it (0.1-12.3 m).
    assert cov >= 0.9, f"the tracks swept {cov:.3f} of the water"


@pytest.mark.skipif(
    os.environ.get("COMPANIOND_FLEET_FLIGHT") != "1",
    reason="three real-time boats: COMPANIOND_FLEET_FLIGHT=1 (minutes on a loaded machine)",
)
@pytest.mark.timeout(1200)
async def test_three_boats_one_killed_the_others_finish_the_pond(
    broker: Broker, tmp_path: Path
) -> None:
    # The config's default separation (15 m), as a real fleet flies it, on the default pond
    # (74 m x 44 m): 15.2 m closest, swept 0.978, then 14.6 m (two boats keeping station)
    # in two runs of the same code (docs/fleet.md, "What is measured").
    sep = float(os.environ.get("COMPANIOND_FLEET_SEP", FleetConfig().min_separation_m))
    # The sim's water is still (no wind, no current): its hull drifts 2 cm/s at the most.
    sup, cov, gap, _, wreck, hull, _, _ = await _fly(
        tmp_path, broker, FULL_POND, ["b1", "b2", "b3"], "b2", 0.4, 900, sep=sep,
        fleet={"hull_drift_m_s": 0.02},
    )  # fmt: skip
    a = sup.a
    assert a.finished
    left = {u for x in a.left_near for u in x["units"]}
    assert a.units_done() | left == set(range(a.units)), sup.render()
    clearance = sup.cfg.hull_clearance_m
    assert hull, "no truth record of the killed boat's hull after the kill"
    assert wreck >= clearance, f"a boat came within {wreck:.1f} m of the killed boat's hull"
    assert a.boats["b2"].status == "failed"
    assert set(a.replans[0].moved_m) <= {"b1", "b3"}
    assert cov >= 0.97, f"the tracks swept {cov:.3f} of the water"
    # Every boat in the water, whatever its mode, the killed one until it was killed (its
    # drifting hull is printed, not judged: docs/fleet.md, "What is measured"). Before a
    # boat keeping station was kept clear of, 6.5 m, 0.3 m and 9.1 m (kept ground truth).
    assert gap >= sep, f"two boats came within {gap:.1f} m (flight record: {tmp_path})"


@pytest.mark.skipif(
    os.environ.get("COMPANIOND_FLEET_FLIGHT") != "1",
    reason="a minute of real-time boats: COMPANIOND_FLEET_FLIGHT=1 (CI checks the rule on "
    "fake boats: tests/fleet/test_supervisor.py)",
)
@pytest.mark.timeout(300)
async def test_two_boats_whose_pieces_cross_never_come_within_the_separation(
    broker: Broker, tmp_path: Path
) -> None:
    # An X: b1 south-west to north-east, b2 south-east to north-west, 100 m each, crossing
    # at the middle; flown together they would meet there.
    def ll(n: float, e: float) -> tuple[float, float]:
        return ORIGIN.to_geodetic(n, e)

    from companiond.fleet.model import PlannedPiece

    pieces = [
        PlannedPiece([ll(-35, -35), ll(35, 35)], [0]),
        PlannedPiece([ll(-35, 35), ll(35, -35)], [1]),
    ]
    a = assign("x", DEFAULT_ORIGIN, SPEED, ["b1", "b2"], pieces, run="ci")
    sep = 15.0
    async with contextlib.AsyncExitStack() as stack:
        sims: dict[str, SimProcess] = {}
        for k, (vid, piece) in enumerate(zip(["b1", "b2"], pieces, strict=True)):
            sims[vid] = await stack.enter_async_context(
                sim_process(no_gusts=True, seed=k + 1, origin=piece.waypoints[0],
                            heading=_heading(piece.waypoints[0], piece.waypoints[1]))
            )  # fmt: skip
            cfg = _daemon_config(tmp_path / vid / "c.toml", sims[vid], broker.port, vid)
            await stack.enter_async_context(daemon_process(cfg, {}))
        sup = Supervisor(
            a,
            MqttConfig(port=broker.port, reconnect_min_s=0.2, reconnect_max_s=1.0),
            FleetConfig(discover_s=40.0, min_separation_m=sep),
            say=lambda m: print(f"fleet: {m}", flush=True),
        )
        async with asyncio.timeout(240):
            done = await sup.run()
        gap = _min_distance(sims)
    print(f"boats at least {gap:.1f} m apart")
    assert done.units_done() == {0, 1}
    assert any(e["kind"] == "wait" for e in sup.events)
    assert gap >= sep, f"the boats came within {gap:.1f} m"

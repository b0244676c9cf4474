"""The supervisor's tick made cheaper decides what the tick as it was decides.

Offline (no broker): seeded random fleets, their telemetry, states and answers arriving
between the tick's parts (while it publishes), on a clock of the test's; the tick made once
(movers made once, tracks at once) and `reference_tick` are fed the same and must send the
same commands and leave the same model, tick by tick.
"""

from __future__ import annotations

import json
import math
import time as real_time
from typing import Any

import numpy as np
import pytest

from companiond import geo
from companiond.config import FleetConfig, MqttConfig
from companiond.fleet import supervisor as supervisor_module
from companiond.fleet.model import Piece, PlannedPiece, assign
from companiond.fleet.supervisor import Supervisor

ORIGIN = (34.05, -81.21)


class Clock:
    """The supervisor's monotonic clock, moved on by the test (its wall clock is real)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        """The test's time."""
        return self.now

    def __getattr__(self, name: str) -> Any:
        return getattr(real_time, name)


class Msg:
    """What `Supervisor._on_message` reads of an aiomqtt message."""

    def __init__(self, topic: str, payload: bytes) -> None:
        self.topic = type("T", (), {"value": topic})()
        self.payload = payload
        self.retain = False


class Fleet:
    """One random fleet's inputs, replayed the same into a supervisor."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        rng = np.random.default_rng(seed)
        self.n = int(rng.integers(3, 40))
        self.side = float(rng.uniform(60, 500))
        o = geo.Origin(*ORIGIN)
        pieces = []
        for k in range(self.n * 2):
            pts = rng.uniform(0, self.side, (int(rng.integers(2, 5)), 2))
            pieces.append(PlannedPiece([o.to_geodetic(float(a), float(b)) for a, b in pts],
                                       [k] * (len(pts) - 1)))  # fmt: skip
        self.ids = [f"b{k}" for k in range(self.n)]
        self.pieces = pieces[: self.n]
        # Some boats have a second piece after the first (their route goes on).
        self.more = {
            bid: pieces[self.n + k] for k, bid in enumerate(self.ids) if rng.random() < 0.4
        }

    def supervisor(self, *, reference: bool) -> Supervisor:
        """A supervisor of this fleet, every boat online and idle."""
        a = assign("tick", ORIGIN, 3.0, self.ids, self.pieces, run="t")
        sup = Supervisor(a, MqttConfig(), FleetConfig(), say=lambda _m: None)
        sup.reference_tick = reference
        for bid, pp in self.more.items():
            sup.a.boats[bid].pieces.append(
                Piece(f"tick-t-{bid}-2", list(pp.waypoints), list(pp.units))
            )
        for bid in self.ids:
            lv = sup.live[bid]
            lv.status = "online"
            brake = {"decel_m_s2": 0.5, "brake_margin_m": 1.5}
            lv.state = {"mission": {"state": "idle"}, "failsafe": {},
                        "health": {"autopilot_tuning": brake} if hash(bid) % 2 else {}}  # fmt: skip
        return sup


class Client:
    """Records what the supervisor publishes; while it does, other messages arrive."""

    def __init__(self, sup: Supervisor, fleet: Fleet, clock: Clock, rng: np.random.Generator):
        self.sup, self.fleet, self.clock, self.rng = sup, fleet, clock, rng
        self.sent: list[tuple[str, Any]] = []

    async def publish(self, topic: str, payload: bytes, **_kw: Any) -> None:
        """Keep it (without the random ids); at times a state or an answer arrives."""
        body = json.loads(payload)
        if isinstance(body, dict) and "command" in body:
            cid = str(body["id"])
            body = {
                **body,
                "id": cid.split("-", 1)[0] if cid.startswith(("wait-", "go-", "unpark-")) else cid,
            }
        if not topic.endswith("/assignment"):
            self.sent.append((topic, body))
        r = self.rng.random()
        if r < 0.15:
            self.arrive()
        elif r < 0.25:
            self.clock.now += 0.2  # the tick takes a while: telemetry ages meanwhile

    def arrive(self) -> None:
        """A boat's state (its mission running, paused or done) or an answer to its start."""
        sup, rng = self.sup, self.rng
        bid = self.fleet.ids[int(rng.integers(0, self.fleet.n))]
        piece = sup.a.boats[bid].current
        prefix = f"{sup.topics.root}/{bid}"
        if piece is None:
            return
        if rng.random() < 0.5:
            st = ["running", "paused", "done", "running"][int(rng.integers(0, 4))]
            state = {**(sup.live[bid].state or {}),
                     "mission": {"state": st, "command_id": piece.id, "leg": 0}}  # fmt: skip
            sup._on_message(Msg(f"{prefix}/state", json.dumps(state).encode()))  # type: ignore[arg-type]
        else:
            res = {"id": piece.id, "ok": True, "legs": len(piece.units)}
            sup._on_message(Msg(sup.topics.reply(bid), json.dumps(res).encode()))  # type: ignore[arg-type]


def _telemetry(fleet: Fleet, sup: Supervisor, rng: np.random.Generator, tick: int) -> None:
    o = geo.Origin(*ORIGIN)
    for k, bid in enumerate(fleet.ids):
        if rng.random() < 0.15:
            continue  # nothing new from this one this tick (its speed ages out)
        piece = sup.a.boats[bid].current
        base = piece.local(sup.frame)[0] if piece is not None else (0.0, 0.0)
        ang = 0.3 * tick + k
        n, e = base[0] + 6 * math.cos(ang) + rng.normal(), base[1] + 6 * math.sin(ang)
        lat, lon = o.to_geodetic(float(n), float(e))
        sog = float(rng.choice([0.0, 0.2, 1.5, 3.0], p=[0.8, 0.1, 0.05, 0.05]))
        tel = {"lat": lat, "lon": lon, "sog_m_s": sog,
               "cog_deg": float(rng.uniform(0, 360)), "leg": None, "xte_m": None,
               "failsafe": None}  # fmt: skip
        sup._take_telemetry(bid, json.dumps(tel).encode())


def _model(sup: Supervisor) -> dict[str, Any]:
    return {
        bid: (
            boat.status,
            boat.waiting_for,
            sup.live[bid].start_held_for,
            [(p.id, p.state, p.leg, tuple(p.waypoints)) for p in boat.pieces],
        )
        for bid, boat in sup.a.boats.items()
    }


async def _run(fleet: Fleet, *, reference: bool, ticks: int, monkeypatch: Any) -> list[Any]:
    clock = Clock()
    monkeypatch.setattr(supervisor_module, "time", clock)
    sup = fleet.supervisor(reference=reference)
    rng = np.random.default_rng(fleet.seed + 1)
    client = Client(sup, fleet, clock, rng)
    out = []
    for tick in range(ticks):
        _telemetry(fleet, sup, rng, tick)
        clock.now += 0.5
        await sup._tick(client)  # type: ignore[arg-type]
        out.append((client.sent, _model(sup)))
        client.sent = []
    return out


@pytest.mark.parametrize("seed", range(12))
async def test_the_tick_made_once_decides_what_the_reference_tick_decides(
    seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The fleet's tests check each tick's movers against the model (conftest); here the
    # whole tick, on 12 seeded fleets of 3-39 boats, 20 ticks each: the same commands
    # (starts, pauses, resumes, parks), the same waits and held starts, the same pieces.
    fleet = Fleet(seed)
    fast = await _run(fleet, reference=False, ticks=20, monkeypatch=monkeypatch)
    ref = await _run(fleet, reference=True, ticks=20, monkeypatch=monkeypatch)
    for k, (a, b) in enumerate(zip(fast, ref, strict=True)):
        assert a == b, (seed, k)
    # The fleets do start, hold, pause and let go (the comparison is not empty).
    sent = [body.get("command") for tick in ref for _t, body in tick[0]]
    assert "mission.start" in sent, seed
    if seed == 0:
        held = sum(1 for tick in ref for v in tick[1].values() if v[2] is not None)
        paused = sum(1 for tick in ref for v in tick[1].values() if v[1] is not None)
        assert held, held
        assert paused, paused

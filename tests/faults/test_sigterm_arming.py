"""SIGTERM while `mission.start` is arming and entering OFFBOARD: answered, boat disarmed."""

from __future__ import annotations

import asyncio
import json
import signal
from pathlib import Path

from tests.faults.rig import P, laps, payload, rig


async def test_sigterm_while_a_start_arms_answers_it_and_leaves_the_boat_disarmed(
    tmp_path: Path,
) -> None:
    async with rig(tmp_path, seed=5) as r:
        assert (await r.sim.status())["armed"] is False
        # PX4 arms, then refuses OFFBOARD: the start fails, and leaves the boat disarmed.
        await r.sim.refuse_modes({"OFFBOARD"}, result="DENIED")
        refused = await r.command(
            {
                "id": "s0",
                "command": "mission.start",
                "mission": {"waypoints": laps(1), "speed_m_s": 2.0},
            }
        )
        assert refused["ok"] is False, refused
        status = await r.sim.status()
        assert (status["armed"], status["refused"].get("OFFBOARD", 0) > 0) == (False, True)
        # PX4 arms, then never answers the switch to OFFBOARD: the start hangs there.
        await r.sim.refuse_modes({"OFFBOARD"}, result="NONE")
        body = {
            "id": "s1",
            "command": "mission.start",
            "mission": {"waypoints": laps(1), "speed_m_s": 2.0},
        }
        await r.sub.client.publish(f"{P}/cmd", json.dumps(body).encode(), qos=1)

        async def armed() -> None:
            # The sim's own view, asked over its control socket: nothing to wait on.
            while not (await r.sim.status())["armed"]:  # noqa: ASYNC110
                await asyncio.sleep(0.05)

        await asyncio.wait_for(armed(), 20)
        assert r.proc is not None
        r.proc.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(r.proc.wait(), 10) == 0
        results = [payload(m) for m in r.sub.on(f"{P}/cmd/result")]
        assert [x["id"] for x in results] == ["s0", "s1"], results  # one each, only one
        assert results[1]["ok"] is False
        assert results[1]["error"]["code"] in ("shutting_down", "preempted"), results[1]
        status = await r.sim.status()
        assert status["armed"] is False, status
        assert status["mode"] != "OFFBOARD"
        statuses = [m.payload for m in r.sub.on(f"{P}/status")]
        assert statuses[-1] == b"offline"


async def test_sigterm_during_slow_preflight_checks_leaves_the_boat_disarmed(
    tmp_path: Path,
) -> None:
    async with rig(tmp_path, seed=6) as r:
        await r.sim.slow_arm(2.0)  # PX4 answers the arm request 2 s after it
        body = {
            "id": "s1",
            "command": "mission.start",
            "mission": {"waypoints": laps(1), "speed_m_s": 2.0},
        }
        await r.sub.client.publish(f"{P}/cmd", json.dumps(body).encode(), qos=1)

        async def arming() -> None:
            # The sim's own view, asked over its control socket: nothing to wait on.
            while not (await r.sim.status())["arming"]:  # noqa: ASYNC110
                await asyncio.sleep(0.02)

        await asyncio.wait_for(arming(), 20)  # the arm request is out, its answer is not
        assert (await r.sim.status())["armed"] is False
        assert r.proc is not None
        r.proc.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(r.proc.wait(), 10) == 0
        results = [payload(m) for m in r.sub.on(f"{P}/cmd/result")]
        assert [x["id"] for x in results] == ["s1"], results
        assert results[0]["error"]["code"] in ("shutting_down", "preempted"), results[0]
        await asyncio.sleep(2.5)  # past the time the arm would have completed
        status = await r.sim.status()
        assert status["armed"] is False, status

"""A command handler and a provider that stand in for Flight in MQTT-only tests."""

from __future__ import annotations

import asyncio
import time
from typing import Any

from companiond.config import ControlConfig
from companiond.messages import (
    Command,
    CommandError,
    ErrorCode,
    MissionStart,
    Result,
    resolve_mission,
)
from companiond.published import ControlInfo, MissionInfo, State, Telemetry, WindOut


class FakeFlight:
    """Records each command it runs; answers like a real handler would."""

    def __init__(self) -> None:
        self.calls: list[Command] = []
        self.mission_state = "idle"
        self.delay_s = 0.0
        self.hang_ids: set[str] = set()  # commands that never finish
        # Commands whose handling meets a cancelled task (a flight torn down under them).
        self.cancelled_ids: set[str] = set()
        self.broken = False  # telemetry() and state() raise, as a bug would
        # Read a mission.start's mission as the daemon does (its plan's notes in the result).
        self.resolve = False
        # More keys in the successful result of the command with that id.
        self.result_extra: dict[str, dict[str, Any]] = {}

    async def handle(self, command: Command) -> Result:
        """Run (record) one command."""
        self.calls.append(command)
        if command.id in self.hang_ids:
            await asyncio.Event().wait()
        if command.id in self.cancelled_ids:
            torn = asyncio.create_task(asyncio.Event().wait())
            torn.cancel()
            await torn
        if self.delay_s:
            await asyncio.sleep(self.delay_s)
        if isinstance(command, MissionStart):
            if self.mission_state == "running":
                raise CommandError(ErrorCode.INVALID_STATE, "a mission is running")
            notes: dict[str, Any] = {}
            if self.resolve:
                request = resolve_mission(command.mission, ControlConfig())
                notes = {"notes": request.notes} if request.notes else {}
            self.mission_state = "running"
            return Result.success(command.id, command.command, legs=1, **notes, **self.result_extra)
        if command.command == "mission.abort":
            self.mission_state = "aborted"
        return Result.success(command.id, command.command, **self.result_extra.get(command.id, {}))

    def telemetry(self) -> Telemetry:
        """A plausible telemetry sample stamped now."""
        if self.broken:
            raise RuntimeError("a bug in the provider")
        return Telemetry(
            t=time.time(),
            lat=47.0,
            lon=8.0,
            heading_deg=90.0,
            sog_m_s=1.5,
            cog_deg=91.0,
            armed=True,
            flight_mode="OFFBOARD",
            connected=True,
            control_mode="reactive",
            wind=WindOut(speed_m_s=5.0, from_deg=45.0),
        )

    def state(self) -> State:
        """The mission state as the handler left it."""
        if self.broken:
            raise RuntimeError("a bug in the provider")
        return State(
            mission=MissionInfo(state=self.mission_state),
            control=ControlInfo(requested="reactive", active="reactive"),
        )

"""A fake clock and a kinematic fake vehicle for unit tests of the loop (no MAVSDK)."""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator, Awaitable

from companiond.control.loop import ControlLoop
from companiond.geo import Origin
from companiond.state import VehicleState
from companiond.vehicle.setpoints import refuse_position_speed, validate_velocity

ORIGIN = Origin(34.05, -81.21)
# PX4 shows a new mode with its next heartbeat (1 Hz on a telemetry link): half a beat on
# average. The fake reports a commanded HOLD or RTL this late, as PX4 does.
MODE_DELAY_S = 0.5
MODE_TICKS = round(MODE_DELAY_S * 10) + 1  # ticks at 10 Hz until a commanded mode shows


class FakeTime:
    """A clock that only moves when the code under test sleeps (or a fake takes time)."""

    def __init__(self, start: float = 1000.0) -> None:
        self.now = start
        self.sleeps: list[float] = []

    def clock(self) -> float:
        """The fake time."""
        return self.now

    async def sleep(self, delay: float) -> None:
        """Advance the fake time by `delay` and let other tasks run."""
        self.sleeps.append(delay)
        self.now += max(0.0, delay)
        await asyncio.sleep(0)


class FakeVehicle:
    """Moves toward each setpoint at its speed for one tick, optionally with a drift."""

    def __init__(
        self,
        clock: FakeTime,
        *,
        period_s: float = 0.1,
        drift: tuple[float, float] = (0.0, 0.0),
        start: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        self.time = clock
        self.period_s = period_s
        self.drift = drift
        self.n, self.e = start
        self.vn = self.ve = 0.0
        self.heading = 0.0
        self.flight_mode = "OFFBOARD"
        self.connected = True
        self.engaging = False
        self.sent: list[tuple[float, float, float | None]] = []  # carrot (lat, lon), speed
        self.velocities: list[tuple[float, float]] = []  # the velocity setpoints sent
        self.positions = 0  # position targets sent (none, where the speed matters)
        self.send_times: list[float] = []
        self.holds = 0
        self.kicks = 0
        self.send_cost_s = 0.0  # fake time a send takes
        self.cost_at: dict[int, float] = {}  # extra fake time taken by the n-th send
        self.refuse_next = False
        self.hold_failures = 0  # how many hold() calls fail before one succeeds
        self.rtls = 0
        self.refuse_rtl = False
        self.frozen_at: float | None = None  # the position stops updating from this time
        self.freeze_value = False  # frozen value, still "received" (else: no more samples)
        self.position_ok: bool | None = True
        self.battery: float | None = None
        self.battery_t: float | None = None  # when the last battery report came
        self._frozen: tuple[float, float, float] | None = None
        self.mode_delay_s = MODE_DELAY_S
        self._mode_due: tuple[str, float] | None = None  # a commanded mode not shown yet
        self.hold_times: list[float] = []  # fake time of each HOLD command

    def _show_mode(self) -> None:
        due = self._mode_due
        if due is not None and self.time.clock() >= due[1]:
            self.flight_mode, self._mode_due = due[0], None

    def _switch(self, mode: str) -> None:
        """PX4 takes `mode` now and reports it with its next heartbeat."""
        if self.mode_delay_s <= 0:
            self.flight_mode = mode
        else:
            self._mode_due = (mode, self.time.clock() + self.mode_delay_s)

    async def _confirmed(self) -> None:
        """Wait, as the real Vehicle does, until the commanded mode is reported (the loop's
        clock moves meanwhile; bounded, should nothing move it)."""
        for _ in range(100_000):
            self._show_mode()
            if self._mode_due is None:
                return
            await asyncio.sleep(0)

    def snapshot(self) -> VehicleState:
        """The current state, as of now (or as of the freeze, when frozen)."""
        self._show_mode()
        lat, lon = ORIGIN.to_geodetic(self.n, self.e)
        now = self.time.clock()
        rx_t = changed_t = now
        moved = 0.0
        if self.frozen_at is not None and now >= self.frozen_at:
            if self._frozen is None:
                self._frozen = (lat, lon, now)
            lat, lon, changed_t = self._frozen
            rx_t = now if self.freeze_value else changed_t
            moved = math.hypot(self.vn, self.ve) * (now - changed_t)
        else:
            self._frozen = None
        return VehicleState(
            t=now,
            lat=lat,
            lon=lon,
            v_north_m_s=self.vn,
            v_east_m_s=self.ve,
            heading_rad=self.heading,
            flight_mode=self.flight_mode,
            armed=True,
            battery_remaining=self.battery,
            connected=self.connected,
            position_t=rx_t,
            position_changed_t=changed_t,
            position_ok=self.position_ok,
            battery_t=self.battery_t,
            moved_since_change_m=moved,
        )

    async def send_setpoint(self, lat: float, lon: float, speed_m_s: float | None = None) -> None:
        """Record it and move one tick toward it at PX4's cruise (a speed is refused, as
        the real vehicle refuses it: PX4's rover would not fly it)."""
        refuse_position_speed(speed_m_s)
        self.positions += 1
        self._move(lat, lon, 3.0, None)

    async def send_velocity(
        self, v_north_m_s: float, v_east_m_s: float, *, toward: tuple[float, float]
    ) -> None:
        """Record it (as its carrot and speed) and fly one tick of it, bow along it."""
        validate_velocity(v_north_m_s, v_east_m_s)
        self.velocities.append((v_north_m_s, v_east_m_s))
        self._move(*toward, math.hypot(v_north_m_s, v_east_m_s), (v_north_m_s, v_east_m_s))

    def _move(
        self, lat: float, lon: float, speed: float, velocity: tuple[float, float] | None
    ) -> None:
        if self.refuse_next:
            self.refuse_next = False
            raise ValueError("setpoint refused by the fake")
        self.sent.append((lat, lon, speed))
        self.send_times.append(self.time.clock())
        tn, te = ORIGIN.to_ned(lat, lon)
        dn, de = tn - self.n, te - self.e
        dist = math.hypot(dn, de)
        if velocity is not None:
            # PX4 flies the vector; the fake stops on its carrot so a tick cannot pass it.
            step = min(dist, speed * self.period_s) if dist > 0 else 0.0
            if speed > 0:
                self.heading = math.atan2(velocity[1], velocity[0])
        else:
            step = min(dist, speed * self.period_s)
            self.heading = math.atan2(de, dn) if dist > 0 else self.heading
        wn = step * math.cos(self.heading) / self.period_s + self.drift[0]
        we = step * math.sin(self.heading) / self.period_s + self.drift[1]
        self.vn, self.ve = wn, we
        self.n += wn * self.period_s
        self.e += we * self.period_s
        self.time.now += self.send_cost_s + self.cost_at.get(len(self.sent) - 1, 0.0)

    def set_engaging(self, on: bool) -> None:
        """Keep it (the real Vehicle lets a start's setpoints out in a pilot's mode)."""
        self.engaging = on

    async def hold(self) -> None:
        """Count it; fail while `hold_failures` lasts or the link is down."""
        await self.hold_soon()

    def hold_soon(self) -> Awaitable[None]:
        """The HOLD command, sent now; the awaitable waits for PX4 to report it."""
        self.holds += 1
        self.hold_times.append(self.time.clock())
        if not self.connected:
            raise RuntimeError("link down (fake)")
        if self.hold_failures > 0:
            self.hold_failures -= 1
            raise RuntimeError("PX4 busy (fake)")
        if self.flight_mode in ("OFFBOARD", "MISSION"):
            self._switch("HOLD")
        return self._confirmed()

    async def return_to_launch(self) -> None:
        """Count it; refuse when told to."""
        self.rtls += 1
        if self.refuse_rtl:
            raise RuntimeError("RTL refused (fake)")
        self._switch("RTL")
        await self._confirmed()

    def drift_tick(self) -> None:
        """Let the drift carry the boat for one period (nothing commanded)."""
        self.vn, self.ve = self.drift
        self.n += self.drift[0] * self.period_s
        self.e += self.drift[1] * self.period_s

    def kick(self) -> None:
        """Count it."""
        self.kicks += 1


@contextlib.asynccontextmanager
async def running(loop: ControlLoop) -> AsyncIterator[asyncio.Task[None]]:
    """Run the loop as a task for the block; cancel and reap it after."""
    task = asyncio.create_task(loop.run())
    try:
        yield task
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def ticks(loop: ControlLoop, n: int) -> None:
    """Wait until the loop has run `n` more ticks."""
    done = asyncio.Event()
    target = loop.ticks + n

    def check() -> None:
        if loop.ticks >= target:
            done.set()

    loop.on_tick(check)
    await done.wait()

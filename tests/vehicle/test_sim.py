"""The vehicle link end to end: the real MAVSDK against the simulated boat over loopback."""

from __future__ import annotations

import asyncio
import math
import shutil
import time
from pathlib import Path

import pytest

from companiond.config import VehicleConfig
from companiond.geo import Origin
from companiond.vehicle import Vehicle, VehicleError
from companiond.vehicle import linkwatch as linkwatch_module
from companiond.vehicle import session as vehicle_module
from tests.support.net import free_udp_port
from tests.support.sim import SimProcess, sim_process
from tests.vehicle.conftest import (
    Events,
    Flyer,
    send_toward,
    truth_after,
    truth_mode_now,
    vehicle_config,
    wait_until,
)


def distance_m(origin: Origin, a: tuple[float, float], b: tuple[float, float]) -> float:
    """Metres between two lat/lon points, through the origin's tangent plane."""
    an, ae = origin.to_ned(*a)
    bn, be = origin.to_ned(*b)
    return math.hypot(an - bn, ae - be)


def position_since(v: Vehicle, t: float) -> bool:
    """True once the vehicle has a position sample newer than monotonic time `t`."""
    s = v.snapshot()
    return s is not None and s.position_t > t


def boat_distance(v: Vehicle, target: tuple[float, float]) -> float:
    """Metres from the vehicle's latest position to a lat/lon (inf before any position)."""
    s = v.snapshot()
    if s is None or v.origin is None:
        return math.inf
    return distance_m(v.origin, target, (s.lat, s.lon))


async def start_flying(v: Vehicle, north: float, east: float, speed: float | None = 2.0) -> Flyer:
    """Arm, stream a target `north`/`east` metres from PX4's origin, enter OFFBOARD."""
    assert v.origin is not None
    await v.wait_healthy(10.0)
    await v.arm()
    flyer = Flyer(v, v.origin.to_geodetic(north, east), speed)
    await send_toward(v, flyer.target, speed)
    await v.start_offboard()
    flyer.start()
    return flyer


async def test_connect_reports_origin_health_and_state(monkeypatch: pytest.MonkeyPatch) -> None:
    local_calls: list[float] = []
    on_local = vehicle_module.Vehicle._on_local

    def counting(self: Vehicle, pv: object, t: float | None = None) -> None:
        local_calls.append(time.monotonic())
        on_local(self, pv, t)

    monkeypatch.setattr(vehicle_module.Vehicle, "_on_local", counting)
    async with (
        sim_process(origin=(47.2, 8.3), heading=90.0) as sim,
        Vehicle(vehicle_config(sim)) as v,
    ):
        # PX4's own origin, not a default of ours.
        assert v.origin is not None
        assert (v.origin.lat, v.origin.lon) == pytest.approx((47.2, 8.3), abs=1e-6)
        await v.wait_healthy(10.0)
        await wait_until(lambda: v.snapshot() is not None, 5.0, "a first position")
        # The battery comes at its own (slower) rate.
        await wait_until(
            lambda: (b := v.snapshot()) is not None and b.battery_remaining is not None,
            5.0,
            "a battery report",
        )
        s = v.snapshot()
        assert s is not None
        assert v.connected
        assert s.connected
        assert distance_m(v.origin, (s.lat, s.lon), (47.2, 8.3)) < 5.0
        assert math.degrees(s.heading_rad) == pytest.approx(90.0, abs=5.0)
        assert s.flight_mode == "HOLD"
        assert not s.armed
        assert s.battery_remaining is not None
        assert 0.0 < s.battery_remaining <= 1.0
        t0 = s.position_t
        await wait_until(lambda: position_since(v, t0), 2.0, "the position to keep coming")
        # PX4's local position (only an origin-reset check) is asked for at 2 Hz, not 10.
        since = time.monotonic()
        await asyncio.sleep(2.0)
        n_local = sum(1 for t in local_calls if t >= since)
        assert 2 <= n_local <= 2.0 * vehicle_module.LOCAL_RATE_HZ + 2, n_local


async def test_no_autopilot_is_a_clear_error() -> None:
    cfg = VehicleConfig(connection=f"udpin://127.0.0.1:{free_udp_port()}", connect_timeout_s=1.0)
    with pytest.raises(VehicleError, match="no autopilot heartbeat"):
        async with Vehicle(cfg):
            pass


async def test_offboard_reaches_a_point_then_holds(sim: SimProcess) -> None:
    events = Events()
    async with Vehicle(vehicle_config(sim)) as v:
        v.on_event(events)
        # A position target: PX4 drives it at its cruise and brakes onto it.
        flyer = await start_flying(v, 15.0, 10.0, speed=None)
        assert v.flight_mode == "OFFBOARD"
        assert v.origin is not None
        await wait_until(
            lambda: boat_distance(v, flyer.target) < 3.0,
            40.0,
            "the boat to reach the target",
        )
        truth = (await truth_after(sim, time.time() - 0.5))[-1]
        assert truth["mode"] == "OFFBOARD"
        assert distance_m(v.origin, flyer.target, (truth["lat"], truth["lon"])) < 4.0
        # The setpoint was sent in PX4's local frame, with no speed (PX4 would not fly it).
        sp = v.last_setpoint
        assert sp is not None
        assert (sp.kind, sp.speed_m_s) == ("position", None)
        assert sp.north_m == pytest.approx(15.0, abs=0.01)
        assert sp.east_m == pytest.approx(10.0, abs=0.01)
        await flyer.stop()
        await v.hold()
        assert v.flight_mode == "HOLD"
        await v.hold()  # idempotent
        assert await truth_mode_now(sim) == "HOLD"
        assert not v.watchdog_tripped
        assert "mode" in events.kinds()
        assert "watchdog" not in events.kinds()


def busy(seconds: float) -> None:
    """Hold the GIL as much as pure Python can: a loop that computes and never waits."""
    end = time.monotonic() + seconds
    x = 0.0
    while time.monotonic() < end:
        x = math.sin(x) + 1.0


@pytest.mark.parametrize("stall", ["sleep", "busy"])
async def test_stalled_event_loop_is_caught_by_the_watchdog_thread(
    sim: SimProcess, stall: str
) -> None:
    events = Events()
    async with Vehicle(vehicle_config(sim)) as v:
        v.on_event(events)
        flyer = await start_flying(v, 40.0, 0.0)
        await asyncio.sleep(1.0)
        assert v.flight_mode == "OFFBOARD"
        await flyer.stop()
        v.kick()
        deadline = time.time() + v.watchdog_timeout_s
        # The control loop blocks the whole event loop: no asyncio task can run now.
        if stall == "sleep":
            time.sleep(3.0)  # noqa: ASYNC251 - the stall is the point of this test
        else:
            busy(3.0)
        truth = await truth_after(sim, deadline - 0.5)
        holds = [r for r in truth if r["mode"] == "HOLD"]
        assert holds, f"the sim never went HOLD: {[r['mode'] for r in truth]}"
        assert float(holds[0]["t"]) <= deadline + 1.5
        assert v.watchdog_tripped
        assert "control loop silent" in await events.wait_for("watchdog", 2.0)
        await wait_until(lambda: v.flight_mode == "HOLD", 3.0, "the vehicle to report HOLD")
        # Offboard can be entered again; that clears the trip.
        flyer.start()
        await asyncio.sleep(0.5)
        await v.start_offboard()
        assert not v.watchdog_tripped
        assert v.flight_mode == "OFFBOARD"
        await flyer.stop()


async def test_link_cut_mid_offboard_then_restored(sim: SimProcess) -> None:
    events = Events()
    async with Vehicle(vehicle_config(sim)) as v:
        v.on_event(events)
        flyer = await start_flying(v, 60.0, 0.0)
        await asyncio.sleep(1.0)
        cut_at = time.time()
        await sim.set_link(False)
        text = await events.wait_for("link_lost", 8.0)
        assert "sending nothing" in text
        assert not v.connected
        s = v.snapshot()
        assert s is not None
        assert not s.connected
        with pytest.raises(VehicleError, match="link to the autopilot is down"):
            await send_toward(v, flyer.target, 2.0)
        await wait_until(lambda: flyer.refused > 0, 2.0, "the loop's setpoints to be refused")
        # PX4's rule: no setpoints for COM_OF_LOSS_T and the boat holds by itself.
        truth = await truth_after(sim, cut_at)
        assert any(r["mode"] == "HOLD" for r in truth), [r["mode"] for r in truth]
        await sim.set_link(True)
        assert "back after" in await events.wait_for("link_restored", 10.0)
        assert v.connected
        t_restored = time.monotonic()
        await wait_until(lambda: position_since(v, t_restored), 3.0, "fresh positions")
        await wait_until(lambda: v.flight_mode == "HOLD", 3.0, "the vehicle to report HOLD")
        assert v.origin is not None
        await flyer.stop()
    assert events.kinds().index("link_lost") < events.kinds().index("link_restored")


@pytest.mark.parametrize("how", ["normally", "by_exception", "by_cancellation"])
async def test_leaving_in_offboard_leaves_the_boat_holding(sim: SimProcess, how: str) -> None:
    entered = asyncio.Event()
    flyers: list[Flyer] = []
    vehicles: list[Vehicle] = []

    async def fly() -> None:
        async with Vehicle(vehicle_config(sim)) as v:
            vehicles.append(v)
            # The loop keeps ticking in its own task while the context is left.
            flyers.append(await start_flying(v, 40.0, 0.0))
            await asyncio.sleep(0.5)
            assert v.flight_mode == "OFFBOARD"
            entered.set()
            if how == "by_exception":
                raise RuntimeError("the control loop crashed")
            if how == "by_cancellation":
                await asyncio.sleep(60)

    task = asyncio.create_task(fly())
    await entered.wait()
    if how == "by_cancellation":
        await asyncio.sleep(0.2)
        task.cancel()
    if how == "by_exception":
        with pytest.raises(RuntimeError, match="crashed"):
            await task
    elif how == "by_cancellation":
        with pytest.raises(asyncio.CancelledError):
            await task
    else:
        await task
    assert await truth_mode_now(sim) == "HOLD"
    # After the exit the loop's setpoints are refused with a VehicleError, nothing more.
    refused = flyers[0].refused
    await wait_until(lambda: flyers[0].refused > refused, 2.0, "a refused setpoint")
    await flyers[0].stop()
    assert not vehicles[0].connected


async def test_nan_setpoint_refused_and_nothing_sent(sim: SimProcess) -> None:
    async with Vehicle(vehicle_config(sim)) as v:
        await v.wait_healthy(10.0)
        await v.arm()
        for lat, lon, speed in [
            (math.nan, -81.21, None),
            (34.05, math.inf, 2.0),
            (34.05, -81.21, math.nan),
            (95.0, -81.21, None),
        ]:
            with pytest.raises(ValueError, match="setpoint"):
                await v.send_setpoint(lat, lon, speed)
        for vn, ve, toward in [
            (math.nan, 0.0, (34.05, -81.21)),
            (1.0, math.inf, (34.05, -81.21)),
            (30.0, 0.0, (34.05, -81.21)),
            (1.0, 0.0, (math.nan, -81.21)),
        ]:
            with pytest.raises(ValueError, match="setpoint"):
                await v.send_velocity(vn, ve, toward=toward)
        assert v.last_setpoint is None
        with pytest.raises(VehicleError, match="send a setpoint before"):
            await v.start_offboard()
        # MAVSDK itself holds no setpoint: its own start refuses.
        with pytest.raises(Exception, match="NO_SETPOINT_SET"):
            await v._offboard.start()
        assert await truth_mode_now(sim) == "HOLD"
    assert "not finite" not in sim.stderr_text()


async def test_mission_mode_flies_the_legs(sim: SimProcess) -> None:
    async with Vehicle(vehicle_config(sim)) as v:
        assert v.origin is not None
        await v.wait_healthy(10.0)
        await v.arm()
        wps = [v.origin.to_geodetic(8.0, 0.0), v.origin.to_geodetic(16.0, 0.0)]
        started = time.time()
        await v.start_mission_mode(wps, 3.0)
        assert v.flight_mode == "MISSION"
        assert not await v.mission_finished()
        await wait_until(lambda: v.flight_mode != "MISSION", 30.0, "the mission to end")
        assert await v.mission_finished()
        assert v.flight_mode == "HOLD"  # PX4 holds at the end of a mission
        truth = await truth_after(sim, started)
        assert "MISSION" in {r["mode"] for r in truth}
        assert max(float(r["n"]) for r in truth) > 12.5  # within the 3 m acceptance radius
        await v.hold()


async def test_autopilot_restart_is_picked_up_with_its_new_origin() -> None:
    events = Events()
    async with sim_process(origin=(34.05, -81.21)) as first:
        port = first.port
        async with Vehicle(vehicle_config(first)) as v:
            v.on_event(events)
            await v.wait_healthy(10.0)
            assert v.origin is not None
            assert (v.origin.lat, v.origin.lon) == pytest.approx((34.05, -81.21))
            # PX4 reboots: this process goes, another starts on the same port elsewhere.
            first.process.terminate()
            await first.process.wait()
            await events.wait_for("link_lost", 8.0)
            async with sim_process(origin=(34.06, -81.20), mavlink=f"udpout:127.0.0.1:{port}"):
                await events.wait_for("link_restored", 10.0)
                await wait_until(
                    lambda: v.origin is not None and v.origin.lat == pytest.approx(34.06),
                    10.0,
                    "the new origin",
                )
                await v.wait_healthy(10.0)
                s = v.snapshot()
                assert s is not None
                assert distance_m(v.origin, (s.lat, s.lon), (34.06, -81.20)) < 5.0


class SerialCable:
    """Two linked pseudo-terminals, `dir/ap` and `dir/gcs`, standing in for a USB-serial link."""

    def __init__(self, directory: Path) -> None:
        self.dir = directory
        self.proc: asyncio.subprocess.Process | None = None

    async def plug(self) -> None:
        """Create the pair (socat), and wait for both ends to exist."""
        self.proc = await asyncio.create_subprocess_exec(
            "socat",
            f"pty,raw,echo=0,link={self.dir / 'ap'}",
            f"pty,raw,echo=0,link={self.dir / 'gcs'}",
            stderr=asyncio.subprocess.DEVNULL,
        )
        await wait_until(
            lambda: (self.dir / "ap").exists() and (self.dir / "gcs").exists(), 5.0, "the ptys"
        )

    async def unplug(self) -> None:
        """Remove the pair: both devices go away, as when the adapter is pulled."""
        proc, self.proc = self.proc, None
        if proc is not None and proc.returncode is None:
            proc.terminate()
            await proc.wait()


@pytest.mark.skipif(shutil.which("socat") is None, reason="needs socat for linked ptys")
async def test_serial_adapter_unplugged_and_back_is_re_added(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # MAVSDK does not reopen a serial device that went away; the vehicle re-adds it.
    monkeypatch.setattr(linkwatch_module, "READD_AFTER_S", 1.0)
    events = Events()
    cable = SerialCable(tmp_path)
    await cable.plug()
    try:
        async with (
            sim_process(mavlink=str(tmp_path / "ap")),
            Vehicle(VehicleConfig(connection=f"serial://{tmp_path / 'gcs'}:57600")) as v,
        ):
            v.on_event(events)
            await v.wait_healthy(10.0)
            await cable.unplug()
            await events.wait_for("link_lost", 8.0)
            await cable.plug()
            await events.wait_for("link_restored", 15.0)
            back = time.monotonic()
            await wait_until(
                lambda: position_since(v, back),
                5.0,
                "positions over the new port",
            )
    finally:
        await cable.unplug()

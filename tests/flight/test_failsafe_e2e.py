"""The failsafe policy end to end: Flight with the real MAVSDK against the simulated boat.

Each test flies a mission, makes one thing go wrong in the sim (its control socket: a
frozen GPS, a link cut one way, a pilot's mode switch, a refused HOLD, an origin reset, a
shallow patch, a current that pushes a holding boat at the fence), and checks what the boat
did on the sim's ground truth, then that the daemon recovers without a restart.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from pathlib import Path
from typing import Any

import pytest

from companiond.boat.flight import Flight
from companiond.config import Settings, load_settings
from companiond.control.mission import MissionError
from companiond.sim.autopilot import FAILSAFE_TEXT
from companiond.vehicle import VehicleError
from tests.flight.test_e2e import SIM_ORIGIN, _truth_mode_after, _until, _wps
from tests.support.sim import SimProcess, sim_process

LINE = ((0.0, 0.0), (400.0, 0.0))


def _settings(sim: SimProcess, logs: Path, **sections: Any) -> Settings:
    base: dict[str, Any] = {
        "vehicle": {"connection": sim.mavsdk_url, "connect_timeout_s": 15.0},
        "sensors": [{"name": "sim", "port": sim.pty_path, "baudrate": 38400}],
        "recorder": {"dir": str(logs)},
        "control": {"mode": "off"},
        "mqtt": {"enabled": False},
        "mission": {"state_file": str(logs / "mission-state.json")},
    }
    for key, value in sections.items():
        base[key] = {**base.get(key, {}), **value}
    return load_settings(None, **base)


def _mode_at(sim: SimProcess, t: float) -> str | None:
    """The sim's mode in the last truth record at or before wall time t."""
    mode = None
    for rec in sim.truth():
        if rec["t"] > t:
            break
        mode = rec["mode"]
    return mode


async def _flying(flight: Flight, seconds: float = 2.0) -> None:
    await flight.start_mission(flight.build_mission(_wps(*LINE)))
    await asyncio.sleep(seconds)
    assert flight.snapshot().status.mission_state == "running"


def _samples(logs: Path) -> list[dict[str, Any]]:
    out = []
    for path in sorted(logs.glob("*.jsonl")):
        for line in path.read_text(encoding="utf-8").splitlines():
            rec = json.loads(line)
            if rec.get("type", "sample") == "sample" and "setpoint" in rec:
                out.append(rec)
    return out


async def test_a_frozen_gps_holds_within_seconds_and_no_setpoint_uses_it(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    async with sim_process(seed=11) as sim, Flight(_settings(sim, logs)) as flight:
        await _flying(flight)
        frozen_at = time.time()
        await sim.freeze_gps(True)
        await _until(lambda: flight.snapshot().status.mission_state == "paused", 5, "the pause")
        snap = flight.snapshot()
        await asyncio.sleep(3.0)
        hold_at = _truth_mode_after(sim, frozen_at, "HOLD")
        await sim.freeze_gps(False)
        await asyncio.sleep(2.0)
        assert flight.snapshot().status.mission_state == "paused"  # never resumed by itself
        await flight.resume()
        await asyncio.sleep(2.0)
        assert flight.snapshot().status.mission_state == "running"
        assert flight.vehicle.flight_mode == "OFFBOARD"
        await flight.abort()
    assert (snap.status.interrupted or "").startswith("position_stale"), snap.status.interrupted
    assert hold_at is not None
    assert hold_at - frozen_at < 3.0
    # No setpoint went out on a fix older than the limit (the recorder's own view).
    sent = [r for r in _samples(logs) if r["setpoint"] is not None]
    assert sent
    assert all((r.get("position_age_s") or 0.0) <= 1.5 for r in sent)


async def test_an_unhealthy_gps_holds(tmp_path: Path) -> None:
    async with sim_process(seed=12) as sim, Flight(_settings(sim, tmp_path / "logs")) as flight:
        await _flying(flight)
        await sim.freeze_gps(True, healthy=False)
        await _until(lambda: flight.snapshot().status.mission_state == "paused", 6, "the pause")
        await _until(lambda: flight.vehicle.flight_mode == "HOLD", 5, "HOLD")
        reason = flight.snapshot().status.interrupted or ""
    assert reason.startswith(("position_stale", "position_unhealthy")), reason


async def test_gnss_lost_holds_within_2_s_then_px4s_failsafe_is_named(tmp_path: Path) -> None:
    # Real PX4 SITL (issue 27): the fix went 0.8 s after the GNSS driver stopped, the daemon
    # drove on 5.9 s on PX4's dead reckoning, then called PX4's failsafe "a pilot".
    async with sim_process(seed=14) as sim, Flight(_settings(sim, tmp_path / "logs")) as flight:
        await _flying(flight)
        lost_at = time.time()
        await sim.set_gnss(0)  # the position keeps coming, dead-reckoned
        await _until(lambda: flight.snapshot().status.mission_state == "paused", 3, "the pause")
        paused_in = time.time() - lost_at
        reason = flight.snapshot().status.interrupted or ""
        # PX4's own failsafe follows (the sim's EKF gives up after 5.9 s): ALTCTL.
        await _until(lambda: flight.vehicle.flight_mode == "ALTCTL", 10, "PX4's failsafe")
        await asyncio.sleep(0.5)
        later = flight.snapshot().failsafe_dict()
        said = [m["text"] for m in flight.snapshot().autopilot_messages]
        hold_at = _truth_mode_after(sim, lost_at, "HOLD")
        await sim.set_gnss(3)
    assert paused_in < 2.0
    assert reason.startswith("position_unhealthy: GNSS has no 3D fix"), reason
    assert hold_at is not None
    assert hold_at - lost_at < 2.0
    names = [c["name"] for c in later["conditions"]]
    assert "px4_failsafe" in names, later
    assert "pilot" not in names
    # PX4's own words for it (STATUSTEXT) reach the state's health.autopilot_messages.
    assert FAILSAFE_TEXT in said, said


async def test_a_downlink_cut_holds_blind_and_recovers(tmp_path: Path) -> None:
    async with sim_process(seed=13) as sim, Flight(_settings(sim, tmp_path / "logs")) as flight:
        await _flying(flight)
        cut_at = time.time()
        await sim.set_link_directions(downlink=False, uplink=True)
        await asyncio.sleep(5.0)
        status = await sim.status()
        await sim.set_link_directions(downlink=True, uplink=True)
        await _until(lambda: flight.snapshot().connected, 10, "the link back")
        await _until(lambda: flight.vehicle.flight_mode == "HOLD", 5, "HOLD seen")
        snap = flight.snapshot()
        await asyncio.sleep(1.2)
        hold_at = _truth_mode_after(sim, cut_at, "HOLD")
    # The daemon could not see the boat, yet the boat held: the stop went out blind.
    assert status["mode"] == "HOLD", status
    assert hold_at is not None
    assert hold_at - cut_at < 3.5
    assert snap.status.mission_state == "paused"
    assert (snap.status.interrupted or "").startswith(("position_stale", "downlink_lost"))


async def test_an_uplink_cut_is_caught_by_px4_and_the_daemon_yields(tmp_path: Path) -> None:
    async with sim_process(seed=14) as sim, Flight(_settings(sim, tmp_path / "logs")) as flight:
        await _flying(flight)
        cut_at = time.time()
        await sim.set_link_directions(downlink=True, uplink=False)
        await _until(lambda: flight.snapshot().status.mission_state == "paused", 5, "the pause")
        snap = flight.snapshot()
        await sim.set_link_directions(downlink=True, uplink=True)
        await asyncio.sleep(2.0)
        assert flight.snapshot().status.mission_state == "paused"
        said = [m["text"] for m in flight.snapshot().autopilot_messages]
        assert FAILSAFE_TEXT in said, said  # PX4 says it held (as on SITL)
        await asyncio.sleep(1.2)
        hold_at = _truth_mode_after(sim, cut_at, "HOLD")
    # PX4's own COM_OF_LOSS_T (1 s without setpoints) holds; the daemon sees it and yields.
    assert hold_at is not None
    assert hold_at - cut_at < 2.5
    # Mostly the daemon sees PX4's HOLD first and yields; on a starved machine its own
    # position check may fire first. Either way it stops and stays stopped.
    assert (snap.status.interrupted or "").startswith(
        ("pilot: PX4 left OFFBOARD for HOLD", "position_stale")
    ), snap.status.interrupted


async def test_a_pilot_takes_over_and_flips_back_to_offboard(tmp_path: Path) -> None:
    async with sim_process(seed=15) as sim, Flight(_settings(sim, tmp_path / "logs")) as flight:
        await _flying(flight)
        await sim.pilot_mode("MANUAL")
        await _until(lambda: flight.snapshot().status.mission_state == "paused", 5, "the pause")
        reason = flight.snapshot().status.interrupted or ""
        await asyncio.sleep(2.0)
        assert (await sim.status())["mode"] == "MANUAL"  # nothing commanded over the pilot
        # A start over the pilot's head is refused without force...
        with pytest.raises(MissionError, match="pilot_in_control"):
            await flight.hold()
        # ...and the pilot flips the switch back to OFFBOARD (MAVSDK may still be streaming
        # the last setpoint): OFFBOARD with nothing commanded is nobody's, and holds.
        back = await sim.pilot_mode("OFFBOARD")
        if back:
            await _until(lambda: flight.vehicle.flight_mode == "HOLD", 5, "HOLD after the flip")
        assert (await sim.status())["mode"] in ("HOLD", "MANUAL")
        assert flight.snapshot().status.mission_state == "paused"
        await flight.abort()
    assert reason.startswith("pilot: PX4 left OFFBOARD for MANUAL"), reason


async def test_a_start_from_a_pilots_mode_needs_force(tmp_path: Path) -> None:
    async with sim_process(seed=16) as sim, Flight(_settings(sim, tmp_path / "logs")) as flight:
        await flight.vehicle.wait_healthy()
        await sim.pilot_mode("POSCTL")
        await _until(lambda: flight.vehicle.flight_mode == "POSCTL", 5, "POSCTL")
        with pytest.raises(MissionError, match="pilot_in_control"):
            await flight.start_mission(flight.build_mission(_wps(*LINE)))
        assert (await sim.status())["mode"] == "POSCTL"
        await flight.start_mission(flight.build_mission(_wps(*LINE)), force=True)
        await asyncio.sleep(1.0)
        assert flight.vehicle.flight_mode == "OFFBOARD"
        await flight.abort()


async def test_a_refused_hold_still_ends_in_hold(tmp_path: Path) -> None:
    async with sim_process(seed=17) as sim, Flight(_settings(sim, tmp_path / "logs")) as flight:
        await _flying(flight)
        await sim.refuse_modes({"HOLD"})
        asked_at = time.time()
        with pytest.raises(VehicleError):
            await flight.abort()
        # Nothing is commanded any more: the watchdog's stop ends MAVSDK's stream, and PX4's
        # own COM_OF_LOSS_T holds even though every HOLD command is refused.
        await _until(lambda: flight.vehicle.flight_mode == "HOLD", 8, "HOLD despite refusals")
        await asyncio.sleep(1.2)
        hold_at = _truth_mode_after(sim, asked_at, "HOLD")
        await sim.refuse_modes(set())
    assert hold_at is not None
    assert hold_at - asked_at < 5.0


async def test_a_pause_keeps_station_in_the_current_where_hold_would_drift(
    tmp_path: Path,
) -> None:
    options = {"current": 0.5, "current_to": 90.0, "uniform_current": True, "seed": 18}
    async with (
        sim_process(**options) as sim,
        Flight(_settings(sim, tmp_path / "logs", control={"mode": "reactive"})) as flight,
    ):
        await _until(
            lambda: (f := flight.snapshot().force) is not None and f.current_valid,
            15,
            "a current estimate",
        )
        await flight.start_mission(flight.build_mission(_wps((0, 0), (300, 0))))
        await asyncio.sleep(8.0)
        await flight.pause()
        await asyncio.sleep(1.0)
        keep = flight.snapshot().status.keeping
        assert keep is not None
        await asyncio.sleep(40.0)
        keep = flight.snapshot().status.keeping
        assert keep is not None
        point = (keep.lat, keep.lon)
        await asyncio.sleep(1.2)
        tail = [r for r in sim.truth() if r["t"] >= time.time() - 20.0]
    assert flight.snapshot().vehicle is not None
    assert all(r["mode"] == "OFFBOARD" for r in tail)
    offsets = [
        math.dist(SIM_ORIGIN.to_ned(r["lat"], r["lon"]), SIM_ORIGIN.to_ned(*point)) for r in tail
    ]
    # The last 20 s of 40 kept within 5 m of the point in 0.5 m/s (HOLD: 10 m in that time).
    assert max(offsets) < 5.0, max(offsets)


async def test_an_origin_reset_is_noticed_and_setpoints_stay_right(tmp_path: Path) -> None:
    async with sim_process(seed=19) as sim, Flight(_settings(sim, tmp_path / "logs")) as flight:
        events: list[tuple[str, str]] = []
        flight.on_event(lambda k, t: events.append((k, t)))
        await _flying(flight)
        new = SIM_ORIGIN.to_geodetic(200.0, -150.0)
        await sim.reset_origin(*new)
        await _until(lambda: any(k == "origin" for k, _ in events), 6, "the origin event")
        await _until(
            lambda: (
                (o := flight.vehicle.origin) is not None and math.dist((o.lat, o.lon), new) < 1e-6
            ),
            10,
            "the new origin",
        )
        await asyncio.sleep(4.0)
        snap = flight.snapshot()
    # Still flying the line (a stale origin would have sent it 250 m astray).
    assert snap.status.mission_state == "running"
    assert snap.status.xte_m is not None
    assert abs(snap.status.xte_m) < 5.0


async def test_shallow_water_holds(tmp_path: Path) -> None:
    async with (
        sim_process(seed=20) as sim,
        Flight(_settings(sim, tmp_path / "logs", failsafe={"min_depth_m": 1.5})) as flight,
    ):
        await _flying(flight)
        await sim.set_depth(0.8)
        await _until(lambda: flight.snapshot().status.mission_state == "paused", 8, "the pause")
        reason = flight.snapshot().status.interrupted or ""
        await _until(lambda: flight.vehicle.flight_mode == "HOLD", 5, "HOLD")
        await sim.set_depth(None)
    assert reason.startswith("shallow_water"), reason


async def test_low_battery_asks_for_rtl_and_holds_when_px4_refuses(tmp_path: Path) -> None:
    async with sim_process(seed=21) as sim, Flight(_settings(sim, tmp_path / "logs")) as flight:
        await _flying(flight)
        await sim.set_battery(10.0)
        await _until(lambda: flight.snapshot().status.mission_state == "paused", 12, "the pause")
        reason = flight.snapshot().status.interrupted or ""
        # The simulated autopilot has no RTL: the refusal becomes a HOLD.
        await _until(lambda: flight.vehicle.flight_mode == "HOLD", 8, "HOLD")
    assert reason.startswith("battery_low"), reason


async def test_a_current_pushing_a_holding_boat_out_of_the_fence_raises_the_breach(
    tmp_path: Path,
) -> None:
    corners = [(-30.0, -30.0), (-30.0, 60.0), (25.0, 60.0), (25.0, -30.0)]
    fence = [SIM_ORIGIN.to_geodetic(n, e) for n, e in corners]
    options = {"current": 1.0, "current_to": 0.0, "uniform_current": True, "seed": 22}
    async with (
        sim_process(**options) as sim,
        Flight(
            _settings(
                sim,
                tmp_path / "logs",
                mission={"geofence": fence},
                failsafe={"station_keep_s": 0.0, "drift_alarm_m": 5.0},
            )
        ) as flight,
    ):
        events: list[tuple[str, str]] = []
        flight.on_event(lambda k, t: events.append((k, t)))
        await flight.start_mission(flight.build_mission(_wps((0, 0), (0, 40))))
        await asyncio.sleep(3.0)
        await flight.pause()  # no station-keeping configured: HOLD, and the current takes it
        await _until(
            lambda: any(k == "failsafe" and "fence_breach" in t for k, t in events),
            90,
            "the breach",
        )
        snap = flight.snapshot()
    assert snap.status.drift_alarm
    assert snap.status.failsafe is not None
    assert any(c.name == "fence_breach" for c in snap.status.failsafe.conditions)
    assert any(k == "alarm" for k, _ in events)


async def test_a_restarted_daemon_reports_the_interrupted_mission_and_resumes_it_on_command(
    tmp_path: Path,
) -> None:
    logs = tmp_path / "logs"
    async with sim_process(seed=23) as sim:
        settings = _settings(sim, logs)
        async with Flight(settings) as flight:
            await flight.start_mission(flight.build_mission(_wps((0, 0), (30, 0), (30, 300))))
            await _until(lambda: flight.snapshot().status.leg == 1, 30, "leg 1")
        # The daemon died in the middle of leg 1 (leaving Flight held the boat).
        async with Flight(settings) as flight:
            snap = flight.snapshot()
            assert snap.resumable is not None
            assert snap.resumable["leg"] == 1
            await asyncio.sleep(2.0)
            assert flight.vehicle.flight_mode == "HOLD"  # nothing resumed by itself
            await flight.resume()
            await asyncio.sleep(2.0)
            after = flight.snapshot()
            await flight.abort()
    assert after.status.mission_state == "running"
    assert after.status.leg == 1
    assert after.resumable is None
    assert not (logs / "mission-state.json").exists()  # the abort forgot it


async def test_a_silent_operator_makes_the_boat_keep_station_until_resumed(tmp_path: Path) -> None:
    async with sim_process(seed=24) as sim:
        cfg = _settings(sim, tmp_path / "logs", failsafe={"operator_timeout_s": 3.0})
        async with Flight(cfg) as flight:
            await _flying(flight, seconds=1.0)
            await _until(lambda: flight.snapshot().status.keeping is not None, 6, "station-keeping")
            snap = flight.snapshot()
            assert flight.vehicle.flight_mode == "OFFBOARD"
            flight.note_operator()  # shore is back: nothing resumes by itself
            await asyncio.sleep(1.0)
            assert flight.snapshot().status.mission_state == "paused"
            await flight.resume()
            await asyncio.sleep(1.0)
            assert flight.snapshot().status.mission_state == "running"
            await flight.abort()
    assert (snap.status.interrupted or "").startswith("operator_silent"), snap.status.interrupted


async def test_shadow_mode_lets_px4_fly_and_records_what_it_would_send(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    options = {"current": 0.4, "current_to": 90.0, "uniform_current": True, "seed": 25}
    async with (
        sim_process(**options) as sim,
        Flight(_settings(sim, logs, control={"mode": "reactive"})) as flight,
    ):
        await _until(
            lambda: (f := flight.snapshot().force) is not None and f.current_valid,
            15,
            "a current estimate",
        )
        await flight.start_mission(flight.build_mission(_wps(*LINE)), "shadow")
        await asyncio.sleep(4.0)
        snap = flight.snapshot()
        status = await sim.status()
        with pytest.raises(MissionError, match="invalid_state"):
            flight.set_control_mode("reactive")  # not while PX4 flies it
        await flight.abort()
        await _until(lambda: flight.vehicle.flight_mode == "HOLD", 5, "HOLD")
    assert status["mode"] == "MISSION"
    assert snap.status.mission_state == "running"
    assert snap.status.mode_active == "shadow"
    assert snap.status.shadow_setpoint is not None
    assert flight.vehicle.last_setpoint is None  # nothing was ever sent
    shadow = [r for r in _samples(logs) if r.get("shadow_setpoint") is not None]
    assert len(shadow) > 20
    assert all(r["setpoint"] is None for r in shadow)


async def test_hold_on_an_idle_armed_boat_keeps_station_then_holds(tmp_path: Path) -> None:
    options = {"current": 0.4, "current_to": 90.0, "uniform_current": True, "seed": 26}
    async with (
        sim_process(**options) as sim,
        Flight(
            _settings(sim, tmp_path / "logs", control={"mode": "reactive"},
                      failsafe={"station_keep_s": 8.0})
        ) as flight,
    ):  # fmt: skip
        await flight.vehicle.wait_healthy()
        await flight.vehicle.arm()
        done = await flight.hold()
        assert done["station_keeping"] is True
        await asyncio.sleep(4.0)
        keeping = flight.snapshot().status.keeping
        mode_keeping = (await sim.status())["mode"]
        await _until(lambda: flight.vehicle.flight_mode == "HOLD", 15, "HOLD after keeping")
    assert keeping is not None
    assert keeping.reason == "hold command"
    assert mode_keeping == "OFFBOARD"

"""The daemon on real PX4 SITL (PX4 main, SIH Ackermann rover), as a user flies it.

Opt-in (`COMPANIOND_PX4_SITL`, see conftest.py). Flight with control off and no
instruments (PX4's SIH has no water, wind or current): the speed asked is the speed flown,
a pause keeps its rest point, a mission's end keeps station then HOLDs, an abort HOLDs, a
leg is flown on its line, and a GNSS driver stopped mid-leg stops the daemon at once and
is named in the state. Positions are PX4's own estimate (SIH's is close to its truth).
Each figure is printed (`pytest -s`); docs/tracking.md has the last run's.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from mavsdk.asyncio.plugins.param import ParamAsync

from companiond.boat.flight import Flight
from companiond.config import Settings, load_settings
from companiond.geo import Origin, bearing_of, cross_track, heading_deg, vector_from_bearing
from tests.px4.conftest import HOME, Px4

pytestmark = [pytest.mark.px4_sitl, pytest.mark.timeout(300)]

ORIGIN = Origin(*HOME)


def _settings(tmp: Path, **failsafe: Any) -> Settings:
    return load_settings(
        None,
        vehicle={"connection": "udpin://127.0.0.1:14540", "connect_timeout_s": 20.0},
        recorder={"dir": str(tmp / "logs")},
        control={"mode": "off"},
        mqtt={"enabled": False},
        mission={"state_file": str(tmp / "mission-state.json")},
        failsafe=failsafe,
    )


async def _until(cond: Callable[[], bool], timeout_s: float, what: str) -> float:
    """Wait for `cond`; the monotonic time it came true."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.05)
    return time.monotonic()


def _here(flight: Flight) -> tuple[float, float]:
    """The boat in NED metres from PX4's home."""
    s = flight.vehicle.snapshot()
    assert s is not None
    return ORIGIN.to_ned(s.lat, s.lon)


async def _start(flight: Flight, points_ne: list[tuple[float, float]], speed: float) -> None:
    """Start a mission from where the boat is (PX4's preflight checks may still be busy)."""
    await flight.vehicle.wait_healthy(30.0)
    n0, e0 = _here(flight)
    wps = [ORIGIN.to_geodetic(n0 + n, e0 + e) for n, e in points_ne]
    deadline = time.monotonic() + 40.0
    while True:
        try:  # a refused start aborts its mission: a new one each time
            await flight.start_mission(flight.build_mission(wps, speed_m_s=speed))
        except Exception as exc:  # PX4 refuses to arm until its estimator has settled
            if time.monotonic() > deadline:
                raise
            print(f"start refused ({exc}); retrying")
            await asyncio.sleep(2.0)
        else:
            return


async def _sample(flight: Flight, seconds: float) -> list[tuple[float, float, float, float]]:
    """(t, n, e, sog) at 10 Hz for `seconds`."""
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        s = flight.vehicle.snapshot()
        assert s is not None
        n, e = ORIGIN.to_ned(s.lat, s.lon)
        out.append((time.monotonic(), n, e, s.sog_m_s))
        await asyncio.sleep(0.1)
    return out


@pytest.mark.parametrize("speed", [0.8, 1.5, 3.0])
async def test_the_speed_asked_is_the_speed_flown(px4: Px4, tmp_path: Path, speed: float) -> None:
    # RO_SPEED_LIM is PX4's ceiling on every speed setpoint (3 m/s by default), and SIH's
    # rover makes 2.5-2.7 m/s of a 3 m/s setpoint with PX4's feed-forward: a survey asked at
    # 3 m/s needs the ceiling above it, as a user would set it for such a boat.
    if speed >= 3.0:
        px4.shell("param", "set", "RO_SPEED_LIM", "4.0")
    async with Flight(_settings(tmp_path)) as flight:
        await _start(flight, [(0.0, 0.0), (0.0, 400.0)], speed)
        await asyncio.sleep(25.0)  # up to speed, and the trim settled (docs/tracking.md)
        rows = await _sample(flight, 12.0)
        await flight.abort()
    sog = sum(r[3] for r in rows) / len(rows)
    made_good = math.dist(rows[0][1:3], rows[-1][1:3]) / (rows[-1][0] - rows[0][0])
    print(f"PX4 SITL: asked {speed} m/s, flew {sog:.2f} m/s (made good {made_good:.2f})")
    assert sog == pytest.approx(speed, rel=0.15)
    assert made_good == pytest.approx(speed, rel=0.15)


async def test_a_pause_keeps_the_boat_at_its_rest_point(px4: Px4, tmp_path: Path) -> None:
    async with Flight(_settings(tmp_path, station_keep_s=120.0)) as flight:
        await _start(flight, [(0.0, 0.0), (0.0, 400.0)], 2.0)
        await asyncio.sleep(15.0)
        paused_at = time.monotonic()
        await flight.pause()
        k = flight.loop.cmd.keep
        assert k is not None
        settled = await _until(lambda: k.keeper.settled, 40.0, "the boat to come to rest")
        rest = ORIGIN.to_ned(*k.point)
        rows = await _sample(flight, 60.0)
        mode = flight.vehicle.flight_mode
        await flight.abort()
    worst = max(math.dist(rest, r[1:3]) for r in rows)
    print(
        f"PX4 SITL: pause at 2 m/s came to rest in {settled - paused_at:.1f} s; kept within "
        f"{worst:.2f} m of the rest point for 60 s"
    )
    assert mode == "OFFBOARD"
    assert worst < 3.0


async def test_the_end_of_a_mission_keeps_station_then_holds(px4: Px4, tmp_path: Path) -> None:
    async with Flight(_settings(tmp_path, station_keep_s=15.0)) as flight:
        await _start(flight, [(0.0, 0.0), (0.0, 40.0)], 2.0)
        end = await _until(
            lambda: flight.snapshot().status.mission_state == "done", 90.0, "the mission's end"
        )
        end_point = _here(flight)
        keeping = flight.vehicle.flight_mode
        rows = await _sample(flight, 10.0)
        hold = await _until(lambda: flight.vehicle.flight_mode == "HOLD", 20.0, "HOLD")
    worst = max(math.dist(end_point, r[1:3]) for r in rows)
    print(
        f"PX4 SITL: mission end kept station ({keeping}) within {worst:.2f} m, HOLD after "
        f"{hold - end:.1f} s"
    )
    assert keeping == "OFFBOARD"
    assert worst < 3.0
    assert 10.0 < hold - end < 20.0


async def test_mission_abort_gives_hold(px4: Px4, tmp_path: Path) -> None:
    """An abort HOLDs; on the way, what the state publishes of PX4's tuning and the
    telemetry's course (`cog_deg`) against what PX4 gives, and the stop against the braking
    figures the fleet supervisor predicts from (v²/(2·decel) + margin)."""
    del px4
    async with Flight(_settings(tmp_path)) as flight:
        params = ParamAsync(flight.vehicle._system)
        decel = await params.get_param_float("RO_DECEL_LIM")
        yaw_rate = await params.get_param_float("RO_YAW_RATE_LIM")
        await _start(flight, [(0.0, 0.0), (0.0, 400.0)], 2.0)
        await asyncio.sleep(12.0)  # up to speed on the line, due east
        courses = await _courses(flight, 6.0)
        tuning = flight.snapshot().tuning
        assert tuning is not None
        state = tuning.state_dict()
        v0 = flight.vehicle.snapshot()
        assert v0 is not None
        p0 = _here(flight)
        t0 = time.monotonic()
        await flight.abort()
        held = await _until(lambda: flight.vehicle.flight_mode == "HOLD", 5.0, "HOLD")
        assert flight.snapshot().status.mission_state == "aborted"
        rest = await _until(lambda: _sog(flight) < 0.05, 30.0, "the boat at rest")
        stop_m = math.dist(p0, _here(flight))
    print(f"PX4 SITL: mission.abort -> HOLD in {held - t0:.2f} s")
    predicted = v0.sog_m_s**2 / (2 * state["decel_m_s2"]) + state["brake_margin_m"]
    print(
        f"PX4 SITL: RO_DECEL_LIM {decel:g} m/s², RO_YAW_RATE_LIM {yaw_rate:g} deg/s; the "
        f"state's autopilot_tuning {state}; from {v0.sog_m_s:.2f} m/s the abort stopped the "
        f"boat in {stop_m:.2f} m, {rest - t0:.1f} s (predicted stop {predicted:.2f} m)"
    )
    pub = [c[0] for c in courses if c[0] is not None]
    rx = [c[1] for c in courses if c[1] is not None]
    est = [c[2] for c in courses]
    print(
        "PX4 SITL: course on a due-east line (deg, mean ± sd, worst off 90): published "
        f"cog_deg {_spread(pub)}, the receiver's (GPS_RAW_INT) {_spread(rx)}, PX4's "
        f"velocity estimate {_spread(est)}; published = receiver in "
        f"{sum(c[0] == c[3] for c in courses)}/{len(courses)} samples"
    )
    assert state["decel_m_s2"] == pytest.approx(decel)
    assert state["sources"]["decel_m_s2"] == "vehicle RO_DECEL_LIM"
    cruise = _settings(tmp_path).control.cruise_speed_m_s
    assert state["turn_radius_m"] == pytest.approx(cruise / math.radians(yaw_rate))
    assert state["sources"]["turn_radius_m"] == "vehicle RO_YAW_RATE_LIM"
    # The telemetry's course is the receiver's when it has a fresh one from a 3D fix.
    assert len(rx) > 0.9 * len(courses)
    assert all(c[0] == c[3] for c in courses if c[1] is not None), courses
    assert stop_m <= predicted  # the supervisor's prediction is not short of PX4's stop


def _sog(flight: Flight) -> float:
    s = flight.vehicle.snapshot()
    assert s is not None
    return s.sog_m_s


async def _courses(
    flight: Flight, seconds: float
) -> list[tuple[float | None, float | None, float, float | None]]:
    """(published cog_deg, the receiver's course, PX4's estimate's course, the published
    value the receiver's course gives) in degrees, at 10 Hz."""
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        snap = flight.snapshot()
        v = snap.vehicle
        assert v is not None
        rx = None if v.gnss_course_rad is None else math.degrees(v.gnss_course_rad)
        fresh = None
        if v.gnss_course_rad is not None and v.gnss_speed_m_s is not None:
            n, e = vector_from_bearing(v.gnss_speed_m_s, v.gnss_course_rad)
            fresh = heading_deg(bearing_of(n, e))
        est = math.degrees(math.atan2(v.v_east_m_s, v.v_north_m_s)) % 360.0
        out.append((snap.cog_deg(), rx, est, fresh if fresh is not None else snap.cog_deg()))
        await asyncio.sleep(0.1)
    return out


def _spread(deg: list[float]) -> str:
    off = [((d - 90.0 + 180.0) % 360.0) - 180.0 for d in deg]
    if not off:
        return "none"
    mean = sum(off) / len(off)
    sd = math.sqrt(sum((o - mean) ** 2 for o in off) / len(off))
    return f"{90.0 + mean:.1f} ± {sd:.1f} (worst {max(off, key=abs):+.1f})"


async def test_an_80_m_leg_is_flown_on_its_line(px4: Px4, tmp_path: Path) -> None:
    # Control off follows the plain carrot on the line, less the crab measured from the
    # receiver's course (control/velocity.py CourseLoop, control/sender.py course_velocity:
    # PX4's estimator velocity swings up to 14 deg about the course on SIH); SIH has no
    # instruments for reactive mode.
    async with Flight(_settings(tmp_path)) as flight:
        await flight.vehicle.wait_healthy(30.0)
        n0, e0 = _here(flight)
        # A run-in of 60 m on the leg's own line (the boat starts facing north: its turn
        # onto the line is not scored), then the leg: 80 m east.
        a, b = (n0, e0 + 60.0), (n0, e0 + 140.0)
        await _start(flight, [(0.0, 0.0), (0.0, 60.0), (0.0, 140.0)], 2.0)
        await _until(lambda: flight.snapshot().status.leg == 1, 60.0, "the 80 m leg")
        rows = []
        while flight.snapshot().status.mission_state == "running":
            rows.extend(await _sample(flight, 0.5))
    xte = [abs(cross_track(a, b, r[1:3])[0]) for r in rows]
    worst = max(range(len(xte)), key=xte.__getitem__)
    print(
        f"PX4 SITL: 80 m leg at 2 m/s, max |xte| {xte[worst]:.2f} m over {len(xte)} samples "
        f"({cross_track(a, b, rows[worst][1:3])[1]:.0f} m along; at its start "
        f"{xte[0]:.2f} m)"
    )
    assert max(xte) < 1.5


async def test_gnss_lost_stops_the_daemon_within_2_s_and_says_so(px4: Px4, tmp_path: Path) -> None:
    async with Flight(_settings(tmp_path)) as flight:
        await _start(flight, [(0.0, 0.0), (0.0, 400.0)], 2.0)
        await asyncio.sleep(10.0)
        t0 = time.monotonic()
        px4.shell("sensor_gps_sim", "stop")
        stopped = await _until(lambda: not flight.loop.commanding, 5.0, "the daemon to stop")
        snap = flight.snapshot()
        seen = snap.vehicle
        modes = []
        for _ in range(40):  # PX4's own failsafe follows; the state names it
            modes.append(flight.vehicle.flight_mode)
            await asyncio.sleep(0.25)
        later = flight.snapshot()
        px4.shell("sensor_gps_sim", "start")
    reason = snap.status.interrupted or ""
    print(f"PX4 SITL: the daemon's autopilot_messages: {list(later.autopilot_messages)}")
    print(
        f"PX4 SITL: GNSS driver stopped; the daemon stopped commanding after "
        f"{stopped - t0:.2f} s: {reason!r}; fix type then {seen and seen.gnss_fix_type}; "
        f"modes after: {sorted(set(modes))}; failsafe {later.failsafe_dict().get('reason')!r}"
    )
    assert stopped - t0 < 2.0
    assert reason.startswith("position_unhealthy")
    assert "GNSS" in reason
    assert "pilot" not in reason
    # Whatever PX4's own failsafe does next (SITL: HOLD, then LAND), it is named as such.
    later_reason = later.failsafe_dict().get("reason") or ""
    if later.vehicle is not None and later.vehicle.flight_mode not in ("HOLD", "OFFBOARD"):
        assert later_reason.startswith("px4_failsafe: "), later_reason
    assert "pilot" not in later_reason

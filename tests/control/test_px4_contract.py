"""The daemon commands what PX4 flies: velocity setpoints wherever the speed matters.

On the corrected simulator (its autopilot reads setpoints as PX4 main's rover: a position
target at RO_SPEED_LIM, the speed sent with it ignored), in the paper's weather (0.5 m/s
current, 7 m/s gusty wind), through the daemon's own ControlLoop on the world's clock.
"""

from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest

from companiond.config import FailsafeConfig
from companiond.control.velocity import HOLD_BOW_M_S, arrival_speed_m_s, velocity_toward
from companiond.geo import bearing_of
from tests.support.hullworld import Run, fly, ground_speed, until

ROOT = Path(__file__).resolve().parents[2]
LEG = [(0.0, 0.0), (0.0, 250.0)]  # east, across the current (to 225°)


def test_velocity_toward_points_the_bow_and_keeps_it_at_zero_speed() -> None:
    vn, ve = velocity_toward((0.0, 0.0), (10.0, 10.0), 2.0, 0.0)
    assert math.hypot(vn, ve) == pytest.approx(2.0)
    assert bearing_of(vn, ve) == pytest.approx(math.radians(45.0))
    # No speed: still a vector (a zero one points PX4's yaw north), bow toward the carrot.
    vn, ve = velocity_toward((0.0, 0.0), (0.0, -8.0), 0.0, 0.0)
    assert math.hypot(vn, ve) == pytest.approx(HOLD_BOW_M_S)
    assert bearing_of(vn, ve) == pytest.approx(math.radians(270.0))
    # On top of the carrot the bow keeps its heading.
    vn, ve = velocity_toward((5.0, 5.0), (5.0, 5.0), 0.0, math.radians(90.0))
    assert bearing_of(vn, ve) == pytest.approx(math.radians(90.0))
    with pytest.raises(ValueError, match="non-finite"):
        velocity_toward((0.0, 0.0), (math.nan, 0.0), 1.0, 0.0)
    with pytest.raises(ValueError, match="negative"):
        velocity_toward((0.0, 0.0), (1.0, 0.0), -1.0, 0.0)
    assert arrival_speed_m_s(3.0, 100.0, 0.4, 0.5) == 3.0
    assert arrival_speed_m_s(3.0, 2.0, 0.4, 0.5) == pytest.approx(math.sqrt(1.6))
    assert arrival_speed_m_s(3.0, 0.0, 0.4, 0.5) == 0.5


def test_no_code_path_sends_a_position_with_a_speed_it_expects_flown() -> None:
    """The source: MAVSDK's position+velocity setpoint is used nowhere, and no call of
    `send_setpoint` passes a speed (the vehicle refuses one at run time too)."""
    offenders = []
    for path in sorted((ROOT / "companiond").rglob("*.py")):
        if "sim" in path.relative_to(ROOT / "companiond").parts[:1]:
            continue  # the simulated autopilot is the receiving end
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call) or not isinstance(node.func, ast.Attribute):
                continue
            name = node.func.attr
            where = f"{path.relative_to(ROOT)}:{node.lineno}"
            if name in ("set_position_velocity_ned", "set_position_velocity_acceleration_ned"):
                offenders.append(f"{where} {name}")
            speed_kw = any(k.arg == "speed_m_s" for k in node.keywords)
            if name == "send_setpoint" and (len(node.args) > 2 or speed_kw):
                offenders.append(f"{where} send_setpoint with a speed")
    assert offenders == []


def test_every_phase_flies_velocity_and_the_speeds_asked_are_flown() -> None:
    """A mission at 1.5 m/s, a pause kept for two minutes, the resume, the end kept then
    HOLD: every setpoint a velocity, none a position PX4 would fly at its own speed; the
    speed flown 1.5 ± 0.2 m/s, the pause within 3 m of where the boat came to rest."""
    marks: dict[str, float] = {}
    rest: dict[str, tuple[float, float]] = {}

    async def script(run: Run) -> None:
        loop, w = run.loop, run.world
        await until(run, lambda: w.t > 70.0, 120.0)
        marks["cruise_end"] = w.t
        loop.pause_mission("test: pause")
        k = loop.cmd.keep
        assert k is not None
        await until(run, lambda: k.keeper.settled, 60.0)
        marks["rest"] = w.t
        n0, e0 = w.origin.to_ned(*k.point)
        rest["point"] = (n0, e0)
        await until(run, lambda: w.t > marks["rest"] + 120.0, 130.0)
        marks["resume"] = w.t
        run.mission.resume()
        loop.notify_resumed()
        await until(run, lambda: run.mission.finished, 300.0)
        marks["end"] = w.t
        await until(run, lambda: w.autopilot.mode.name == "HOLD", 200.0)
        marks["hold"] = w.t

    cfg = FailsafeConfig(station_keep_s=150.0)
    run = fly(LEG, speed_m_s=1.5, script=script, failsafe=cfg, max_s=900.0)
    # The speed asked is flown: over ground, mid-leg (past the start, before the pause).
    cruise = run.at(30.0, marks["cruise_end"])
    sog = ground_speed(cruise)
    along = (cruise[-1][2] - cruise[0][2]) / (cruise[-1][0] - cruise[0][0])
    print(f"asked 1.5 m/s: flew {sog:.2f} m/s over ground, {along:.2f} m/s along the leg")
    assert sog == pytest.approx(1.5, abs=0.2)
    assert along == pytest.approx(1.5, abs=0.2)
    # The pause keeps the boat within 3 m of where it came to rest, for two minutes.
    n0, e0 = rest["point"]
    kept = run.at(marks["rest"], marks["rest"] + 120.0)
    worst = max(math.hypot(r[1] - n0, r[2] - e0) for r in kept)
    print(f"pause: kept within {worst:.2f} m of its rest point for 120 s")
    assert worst < 3.0
    # The end: station kept (OFFBOARD), then HOLD.
    assert {r[5] for r in run.at(marks["end"] + 1.0, marks["hold"] - 1.0)} == {"OFFBOARD"}
    # Not one position target, so nothing PX4 would have flown at its own cruise.
    assert run.vehicle.positions == 0
    assert run.vehicle.velocities > 1000
    assert run.world.autopilot.speed_ignored == 0


def test_the_old_position_with_a_speed_would_not_be_flown() -> None:
    """What the test above guards against: the same speed sent with a position target is
    ignored by PX4's rover (the corrected simulator flies RO_SPEED_LIM, 3 m/s)."""
    from companiond.sim.autopilot import Mode
    from companiond.sim.runner import SimOptions, build_world

    w = build_world(SimOptions(seed=3))
    w.advance(0.02)
    ap = w.autopilot
    ap.arm(True)
    for _ in range(round(40.0 / 0.02)):
        ap.set_position_target(0.0, 400.0, 1.5, w.t)
        if ap.mode is not Mode.OFFBOARD:
            ap.set_mode(Mode.OFFBOARD, w.t)
        w.advance(0.02)
    assert w.truth().u > 2.7
    assert ap.speed_ignored > 0


def test_the_speed_trim_learns_a_steady_speed_error_of_the_autopilot() -> None:
    from companiond.control.velocity import SpeedTrim

    # An autopilot flying 85 % of what it is sent (SIH's rover at 3 m/s in PX4 SITL).
    trim, sent, t = SpeedTrim(), 3.0, 0.0
    for _ in range(1200):  # 2 minutes at 10 Hz
        sent = trim.command(3.0, 0.85 * sent, t, 0.1)
        t += 0.1
    assert 0.85 * sent == pytest.approx(3.0, rel=trim.deadband + 0.01)
    # One that holds its speed (the simulator's PI loop, turns and gusts aside): left alone.
    held, t2 = SpeedTrim(), 0.0
    for i in range(1200):
        held.command(3.0, 3.0 * (1.0 + 0.15 * math.sin(i / 15.0)), t2, 0.1)
        t2 += 0.1
    assert held.factor == 1.0
    # A change of the speed asked: no learning until it is steady again, the factor kept.
    factor = trim.factor
    assert trim.command(1.0, 0.2, t, 0.1) == pytest.approx(factor * 1.0)
    assert trim.factor == factor
    # Bounded: an autopilot that does not move does not wind it up past its limit.
    for _ in range(3000):
        trim.command(2.0, 1.2, t, 0.1)
        t += 0.1
    assert trim.factor == trim.limits[1]
    assert trim.command(2.0, math.nan, t, 0.1) == 2.0

"""Closed loop on the simulated hull (physics, PX4-like autopilot, noisy navigation).

No MAVSDK here: the world is stepped in-process at its 50 Hz and sent a position target at
10 Hz, as the control loop does over MAVLink, so the guidance and the force estimate are
tested against the real hull dynamics and the real autopilot logic in a second or two.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companiond import geo
from companiond.analysis.evaluate import past_corner
from companiond.control.effect import DefaultEffectModel
from companiond.control.forces import ForceEstimator
from companiond.control.guidance import GuidanceParams, SlipIntegrator, carrot, turning_early
from companiond.sensors.readings import WaterSpeed, Wind
from companiond.sim.autopilot import Mode
from companiond.sim.environment import Bathymetry, CurrentField
from companiond.sim.environment import Wind as WindField
from companiond.sim.physics import HullState
from companiond.sim.world import GpsNoise, World

DT = 0.02
CRUISE = 3.0
A, B = (0.0, 0.0), (0.0, 120.0)  # a leg due east


def fly(mode: str, *, current_m_s: float = 0.5, wind_m_s: float = 0.0) -> dict[str, float]:
    """Fly A→B with a steady current from the south; xte figures.

    The boat starts cold 50 m before A on the line's extension (no crab angle yet, no force
    estimate yet): the run-in lets that start transient die out before the measured part.
    """
    world = World(
        origin=geo.Origin(47.0, 8.0),
        current=CurrentField(current_m_s, 0.0, uniform=True),  # flowing north: to the left
        wind=WindField(wind_m_s, 180.0, gusts=False),  # from the south: also to the left
        bathymetry=Bathymetry(),
        gps=GpsNoise(seed=3),
        state=HullState(n=0.0, e=-50.0, psi=math.pi / 2, u=CRUISE),
    )
    world.advance(DT)
    ap = world.autopilot
    ap.arm(True)
    ap.set_position_target(B[0], B[1], CRUISE, world.t)
    assert ap.set_mode(Mode.OFFBOARD, world.t).name == "ACCEPTED"
    est = ForceEstimator()
    params = GuidanceParams()
    slip = SlipIntegrator(params)
    model = DefaultEffectModel()
    rng = np.random.default_rng(1)
    xte: list[float] = []
    speeds: list[float] = []
    for step in range(int(100 / DT)):
        nav = world.nav
        if step % 12 == 0:  # MWV at ~4 Hz
            fwd, stbd = world.apparent_wind_body()
            angle = math.atan2(-stbd, -fwd) + rng.normal(0, 0.03)
            speed = math.hypot(fwd, stbd) + rng.normal(0, 0.2)
            est.update_wind(
                Wind(angle, max(speed, 0.0), "R", world.t, "sim"), nav.vn, nav.ve, nav.psi
            )
        if step % 25 == 0:  # VBW at 2 Hz
            s = world.state
            reading = WaterSpeed(
                s.u + rng.normal(0, 0.03), s.v + rng.normal(0, 0.03), world.t, "sim"
            )
            est.update_water(reading, nav.vn, nav.ve, nav.psi)
        if step % 5 == 0:  # the 10 Hz control loop
            pos = (nav.n, nav.e)
            x, along = geo.cross_track(A, B, pos)
            if along > 117.0:
                break
            if mode == "waypoint":
                ap.set_position_target(B[0], B[1], CRUISE, world.t)
            else:
                force = est.estimate(world.t)
                drift = model.predict(force, CRUISE) if force.current_valid else (0.0, 0.0)
                g = carrot(A, B, pos, drift, CRUISE, params, slip_m=slip.update(x, 0.1))
                ap.set_position_target(g.target_n, g.target_e, g.speed_m_s, world.t)
        world.advance(DT)
        s = world.state
        tx, talong = geo.cross_track(A, B, (s.n, s.e))
        if 10.0 <= talong <= 110.0:
            xte.append(abs(tx))
            truth = world.truth()
            speeds.append(math.hypot(truth.vn, truth.ve))
    assert len(xte) > 100, "the boat never flew the measured part of the leg"
    return {"max": max(xte), "mean": float(np.mean(xte)), "sog": float(np.mean(speeds))}


def test_reactive_guidance_cuts_cross_track_error_in_a_cross_current() -> None:
    off = fly("waypoint")
    reactive = fly("reactive")
    # The bar, met here at the guidance level: at least 60 % lower max error.
    assert reactive["max"] <= 0.4 * off["max"], (off, reactive)
    assert reactive["mean"] < 0.4 * off["mean"], (off, reactive)
    # And the boat does not slow down to get there: the carrot stays beyond braking distance.
    assert reactive["sog"] == pytest.approx(CRUISE, abs=0.25)


def test_reactive_guidance_with_wind_and_current() -> None:
    off = fly("waypoint", wind_m_s=7.0)
    reactive = fly("reactive", wind_m_s=7.0)
    assert reactive["max"] <= 0.4 * off["max"], (off, reactive)


def corner(turn_deg: float, anticipate: bool) -> float:
    """Max |xte| round one corner in calm water: the end of leg 0, then leg 1 after 10 m."""
    pts = [(0.0, -50.0), (0.0, 0.0)]
    h = math.radians(90.0 + turn_deg)
    pts.append((60.0 * math.cos(h), 60.0 * math.sin(h)))
    world = World(
        origin=geo.Origin(47.0, 8.0),
        current=CurrentField(0.0, 0.0, uniform=True),
        wind=WindField(0.0, 0.0, gusts=False),
        bathymetry=Bathymetry(),
        gps=GpsNoise(seed=1),
        state=HullState(n=0.0, e=-50.0, psi=math.pi / 2, u=CRUISE),
    )
    world.advance(DT)
    ap = world.autopilot
    ap.arm(True)
    ap.set_position_target(0.0, 0.0, CRUISE, world.t)
    ap.set_mode(Mode.OFFBOARD, world.t)
    params = GuidanceParams()
    leg = 0
    errors: list[float] = []
    for step in range(int(60 / DT)):
        nav = world.nav
        pos = (nav.n, nav.e)
        if step % 5 == 0:
            a, b = pts[leg], pts[leg + 1]
            _, along = geo.cross_track(a, b, pos)
            cut = anticipate and past_corner(pts[0], pts[1], pts[2], pos)  # as the loop does
            if leg == 0 and (math.dist(pos, b) < 3.0 or along > 50.0 or cut):
                leg = 1
                a, b = pts[1], pts[2]
            elif leg == 1 and along > 50.0:
                break
            if (
                anticipate
                and leg == 0
                and turning_early(
                    a, b, pts[2], along, speed_m_s=CRUISE, turn_radius_m=6.0, turn_lag_s=1.5
                )
            ):
                # The control loop's mechanism: within the turn lead, steer for the next leg.
                a, b = pts[1], pts[2]
            g = carrot(a, b, pos, (0.0, 0.0), CRUISE, params, final_leg=b == pts[2])
            ap.set_position_target(g.target_n, g.target_e, g.speed_m_s, world.t)
        world.advance(DT)
        s = world.state
        x, along = geo.cross_track(pts[leg], pts[leg + 1], (s.n, s.e))
        if leg == 0 or along >= 10.0:
            errors.append(abs(x))
    return max(errors)


@pytest.mark.parametrize("turn_deg", [45.0, 90.0])
def test_turn_anticipation_takes_the_overshoot_out_of_corners(turn_deg: float) -> None:
    plain = corner(turn_deg, anticipate=False)
    anticipated = corner(turn_deg, anticipate=True)
    assert plain > 1.0, "the premise: without anticipation the hull overshoots the corner"
    assert anticipated < 0.5 * plain, (plain, anticipated)

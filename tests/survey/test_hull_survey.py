"""A survey flown by the daemon's own control loop on the in-process hull, re-fly included.

The real `ControlLoop`, `ReactiveCorrector` and force estimator fly a `companiond plan lake`
survey of the demo's pond on the simulated world (`companiond.analysis.hullflight`'s
vehicle and parsed instruments, as `bench/hull.py` flies them: no MAVLink, the loop's clock
is the world's), the sim's NMEA sounder (10 Hz) parsed by the daemon's parser
into `LiveSurvey`, every sample and sounding into the daemon's `Recorder`. The survey is cut
off (its second half dropped from the mission), `mission.start`'s `refly` flies the live
coverage's holidays at the end, and the offline product judges the log; the sim's truth
track is measured against the pond's polygon (the sim does not ground), seeds 1-3. Opt-in:
about a minute of CPU (`COMPANIOND_SIM_FLIGHT=1`).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, Polygon

from companiond.analysis.demo import DEFAULT_ORIGIN, FULL_POND, pond_water
from companiond.analysis.hullflight import FlightOverError, HullVehicle, Readings
from companiond.boat.recorder import Recorder
from companiond.config import FailsafeConfig, SurveyConfig
from companiond.control.effect import DefaultEffectModel
from companiond.control.forces import ForceEstimator, ForceParams
from companiond.control.loop import ControlLoop
from companiond.control.mission import Mission
from companiond.control.reactive import ReactiveCorrector
from companiond.coverage.plan import plan_lake, survey_spacing
from companiond.sim.autopilot import Mode
from companiond.sim.environment import DROP_OFF
from companiond.sim.runner import SimOptions, build_world
from companiond.survey import grid as gr
from companiond.survey.live import LiveSurvey
from companiond.survey.soundings import load

DT = 0.05
SPEED = 2.0
# How far the hull runs on past a sharp corner before its turn bites: [autopilot] turn_lag_s
# (1.5 s) at the survey speed, as `LiveSurvey.overshoot_m` holds the re-fly to.
OVERSHOOT = 3.0
T0 = 1_800_000_000.0

pytestmark = [
    pytest.mark.sim_flight,
    # The plan's turns are flown by the kinematic boat as they are planned (~10 s of CPU),
    # then the flight (~25 s): the default 120 s is too short on a loaded machine.
    pytest.mark.timeout(400),
    pytest.mark.skipif(
        os.environ.get("COMPANIOND_SIM_FLIGHT") != "1",
        reason="a minute of CPU on the in-process hull: set COMPANIOND_SIM_FLIGHT=1 to fly it",
    ),
]


def off_water(track: np.ndarray, water: Polygon) -> tuple[float, float]:
    """Seconds of a truth track (rows of n, e at DT) off the water, and how far at most."""
    if not len(track):
        return 0.0, 0.0
    pts = shapely.points(track[:, 1], track[:, 0])
    out = ~shapely.covers(water, pts)
    far = shapely.distance(water.boundary, pts[out])
    return float(out.sum() * DT), float(far.max()) if far.size else 0.0


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_cut_off_survey_refly_flown_by_the_control_loop(tmp_path: Path, seed: int) -> None:
    water = pond_water(FULL_POND)
    # The pond in local (east, north) metres: what mission.start's plan would carry.
    local = Polygon([(e, n) for n, e in FULL_POND.shore], [[(e, n) for n, e in FULL_POND.island]])
    sp = survey_spacing(25.0, 5.0, full_coverage=True)
    radius = SPEED / math.radians(30.0)
    plan = plan_lake(
        water, spacing=sp.spacing_m, margin=1.0, turn_radius=radius, swath=sp.swath_m,
        speed=SPEED, shore_pass=True, overshoot=OVERSHOOT,
    )  # fmt: skip
    wps = plan.frame.to_lat_lon(plan.boats[0].route.waypoints())
    wps = wps[: len(wps) // 2]  # cut off: the second half is never flown
    world = build_world(SimOptions(seed=seed, origin=DEFAULT_ORIGIN, gps_sigma_m=0.1))
    world.advance(DT)
    world.autopilot.arm(True)
    hull = HullVehicle(world)
    corrector = ReactiveCorrector(
        ForceEstimator(ForceParams()), DefaultEffectModel(), vehicle_state=hull.snapshot,
        clock=lambda: world.t,
    )  # fmt: skip
    survey = LiveSurvey(
        SurveyConfig(min_holiday_m2=2.0), hull.snapshot, turn_radius_m=radius,
        clock=lambda: world.t, wall=lambda: T0 + world.t,
    )  # fmt: skip
    recorder = Recorder(tmp_path / "logs", max_buffer=10**7)
    survey.recorder = recorder

    sounder = Readings(world=world, seed=1, sonar_hz=10.0)
    sounder.corrector = corrector
    sounder.listeners = [survey.on_reading]
    mission = Mission.from_waypoints(
        wps, speed_m_s=SPEED, max_waypoints=5000, acceptance_radius_m=2.0, origin=world.origin
    )
    next_update = [0.0]
    before: list[float] = []  # the corridor swept when the re-fly begins
    # The truth track (n, e) in the survey, the turn off its last waypoint onto the re-fly's
    # first leg (the survey's own end: the boat makes it with or without a re-fly), the re-fly.
    track: dict[str, list[tuple[float, float]]] = {"survey": [], "end turn": [], "refly": []}
    turned: list[bool] = []
    psi0: dict[str, float] = {}  # the heading when the re-fly began

    async def advance(delay: float) -> None:
        for _ in range(max(1, round(delay / DT))):
            world.advance(DT)
            sounder.tick(world)
            n, e = world.state.n, world.state.e
            if not mission.appended_legs:
                phase = "survey"
            elif not turned and (
                abs(math.remainder(world.state.psi - psi0.setdefault("psi", world.state.psi),
                                   2 * math.pi)) < math.pi / 2
                or not local.covers(Point(e, n))
            ):  # fmt: skip
                phase = "end turn"  # until turned 90° off its heading there, on the water
            else:
                turned.append(True)
                phase = "refly"
            track[phase].append((n, e))
        if world.t >= next_update[0]:
            next_update[0] = world.t + 5.0
            await survey.update()
            if survey._refly_task is not None:
                await survey._refly_task  # sim time stands still while it plans
        if mission.appended_legs and not before and survey.coverage is not None:
            before.append(survey.coverage.fraction())
        if mission.finished or world.t > 3000.0:
            raise FlightOverError

    loop = ControlLoop(
        hull, mode="reactive", reactive=corrector, recorder=recorder,
        failsafe=FailsafeConfig(station_keep_s=0.0), clock=lambda: world.t, sleep=advance,
        turn_radius_m=radius,
    )  # fmt: skip

    async def run() -> None:
        first = mission.legs[0]
        lat, lon = world.origin.to_geodetic(first.a_n, first.a_e)
        await hull.send_setpoint(lat, lon)  # PX4 drives a position at its own cruise
        world.autopilot.set_mode(Mode.OFFBOARD, world.t)
        mission.start()
        await survey.begin(mission, "hull", refly=True, water=local)
        loop.attach(mission, "hull")
        with contextlib.suppress(FlightOverError):
            await loop.run()

    asyncio.run(run())
    recorder.close_sync()
    # The re-fly was flown on at the end, or its holidays reported as unreachable safely.
    assert mission.appended_legs > 0 or survey.unreachable > 0
    s = load([tmp_path / "logs"])
    grid = gr.make_grid(s, gr.GridParams(cell_m=1.0))
    # The grid against the bed at held-out points.
    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(np.isfinite(grid.depth))
    pick = rng.choice(rows.size, min(2000, rows.size), replace=False)
    x, y = grid.xy_of(rows[pick], cols[pick])
    x = x + rng.uniform(-0.5, 0.5, x.size)
    y = y + rng.uniform(-0.5, 0.5, y.size)
    lat, lon = gr.from_utm(x, y, grid.epsg)
    n, e = world.origin.to_ned_many(lat, lon)
    err = grid.sample(x, y) - world.bathymetry.depth_many(n, e)
    rms = float(np.sqrt(np.nanmean(err**2)))
    # Across the drop-off (4 m over 3 m) a node between two lanes 2 m apart is their
    # average: the step's curvature costs ~0.3 m there, which the lanes cannot resolve.
    away = np.abs(e - DROP_OFF.e_m) > 4.0
    rms_away = float(np.sqrt(np.nanmean(err[away] ** 2)))
    assert survey.coverage is not None
    after = survey.coverage.fraction()
    before0 = before[0] if before else after  # no re-fly: every holiday was unreachable
    print(
        f"flown by the loop: {len(s)} soundings, grid RMS {rms:.3f} m ({rms_away:.3f} m off "
        f"the drop-off, {100 * (~away).mean():.0f} % of the points on it), re-fly "
        f"{mission.appended_legs} legs: the corridor swept {100 * before0:.1f} % before it, "
        f"{100 * after:.1f} % after"
    )
    off = {k: off_water(np.asarray(v), local) for k, v in track.items()}
    print(
        f"seed {seed}: off the water "
        + ", ".join(f"{k} {t:.1f} s (up to {d:.2f} m)" for k, (t, d) in off.items())
        + f"; {survey.unreachable} re-fly tiles left unreachable"
    )
    assert rms_away <= 0.15
    assert rms <= 0.25  # 0.14-0.22 with the re-fly's shore lanes, now unreachable (below)
    # Safety costs coverage: the holidays left are against the shore and the island, where a
    # turn the boat overshoots does not fit (seed 1 was 99.6 % with the re-fly off the water;
    # 97.1-99.2 % now, the survey's lane ends pulled back for their turns).
    assert before0 <= after
    assert after >= 0.93
    # On the water: the re-fly within 0.1 m of it (the sim's GNSS sigma: the loop steers on
    # the fix). The survey's own turns are flown on the water less the 1 m margin by the
    # planner's kinematic boat at R and 1.3 R (`coverage.lake`, `overshoot`): the hull strayed
    # 1.45-1.68 m onto the shore before (its end turn 1.41-1.43 m), 0.60-0.72 m in session
    # 10 (0 m), 0.07-0.31 m since its lag bites at every turn's start, arcs too, and entries
    # no transit flies on the water pull the last lane back (session 11); held to that.
    assert off["refly"][1] <= 0.1
    assert off["end turn"][1] <= 0.1
    assert off["survey"][1] <= 0.5

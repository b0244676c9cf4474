"""The sim's miscalibrated instruments, end to end without MAVLink: NMEA on the sim's real
pseudo-terminal, parsed by the daemon's parser, a calibration star flown control-off on the
in-process hull (faster than real time), and `companiond calibrate` finding the errors."""

from __future__ import annotations

import math
import os
import select
from pathlib import Path
from typing import Any

import pytest

from companiond.coverage.calibration import calibration_route
from companiond.maps.calibrate import Fit, calibrate, read_observations
from companiond.sensors.nmea import LineFramer, parse_sentence
from companiond.sensors.readings import WaterSpeed, Wind
from companiond.sim.autopilot import Mode
from companiond.sim.instrument_faults import InstrumentFaults
from companiond.sim.nmea import Instruments
from companiond.sim.runner import SimOptions, build_world
from companiond.sim.world import World
from tests.calibration.synthetic import write_log

DT = 0.02
# Stated tolerances for the simulated star (gusts, a current varying ±15 % and ±10°, GPS
# noise, 2 Hz wheels and 4 Hz anemometer with their noise): scale ±0.03, angle ±1.5°.
SCALE_TOL = 0.03
ANGLE_TOL_DEG = 1.5


def _read(inst: Instruments, framer: LineFramer, t: float) -> list[Wind | WaterSpeed]:
    out: list[Wind | WaterSpeed] = []
    while select.select([inst.slave], [], [], 0)[0]:
        for line in framer.feed(os.read(inst.slave, 4096)):
            r = parse_sentence(line, t, "sim")
            if isinstance(r, Wind | WaterSpeed):
                out.append(r)
    return out


def fly_star(
    errors: InstrumentFaults, *, leg_m: float = 100.0, seed: int = 3, gusts: bool = False
) -> tuple[list[dict[str, Any]], list[bytes]]:
    """A control-off calibration star on the in-process hull: recorder-style samples, and
    every NMEA line the instruments sent."""
    route, _ = calibration_route(leg_m, 45.0)
    targets = [(float(n), float(e)) for e, n in route.xy]
    first = math.degrees(math.atan2(targets[0][1], targets[0][0]))
    world: World = build_world(
        SimOptions(
            wind_m_s=7.0,
            wind_from_deg=45.0,
            current_m_s=0.5,
            current_to_deg=225.0,
            seed=seed,
            heading_deg=first,
            gusts=gusts,
        )
    )
    inst = Instruments(world, errors=errors, seed=seed)
    inst.open()
    framer = LineFramer()
    world.advance(DT)
    ap = world.autopilot
    ap.arm(True)
    ap.set_position_target(*targets[0], 3.0, world.t)
    ap.set_mode(Mode.OFFBOARD, world.t)
    samples: list[dict[str, Any]] = []
    latest: dict[str, Wind | WaterSpeed] = {}
    lines: list[bytes] = []
    i, step = 0, 0
    try:
        while i < len(targets) and world.t < 1500.0:
            world.advance(DT)
            inst.tick()
            for r in _read(inst, framer, world.t):
                latest["wind" if isinstance(r, Wind) else r.sentence] = r
            step += 1
            nav = world.nav
            if math.dist((nav.n, nav.e), targets[i]) < 3.0:
                i += 1
                if i < len(targets):
                    ap.set_position_target(*targets[i], 3.0, world.t)
            if step % 5:
                continue
            ap.set_position_target(*targets[min(i, len(targets) - 1)], 3.0, world.t)
            sample: dict[str, Any] = {
                "type": "sample",
                "mono": world.t,
                "vn": nav.vn,
                "ve": nav.ve,
                "heading_rad": nav.psi,
                "control_mode": "off",
            }
            w, vbw = latest.get("wind"), latest.get("VBW")
            if isinstance(w, Wind):
                sample["wind_app"] = {
                    "angle_rad": w.angle_rad,
                    "speed_m_s": w.speed_m_s,
                    "reference": w.reference,
                    "port": w.port,
                    "age_s": world.t - w.t,
                }
            if isinstance(vbw, WaterSpeed):
                sample["water_vbw"] = {
                    "longitudinal_m_s": vbw.longitudinal_m_s,
                    "transverse_m_s": vbw.transverse_m_s,
                    "sentence": "VBW",
                    "port": vbw.port,
                    "age_s": world.t - vbw.t,
                }
            samples.append(sample)
    finally:
        inst.close()
    assert i == len(targets), f"the star was not finished: {i} of {len(targets)} points"
    return samples, lines


def _values(fits: list[Fit]) -> dict[str, tuple[float, float | None, bool]]:
    return {e.name: (e.value, e.sigma, e.held) for f in fits for e in f.estimates}


def test_calibrate_finds_the_injected_errors_on_a_star_flown_in_the_sim(tmp_path: Path) -> None:
    errors = InstrumentFaults(
        wheel_long_scale=1.15, wheel_trans_scale=1.15, wind_angle_offset_deg=8.0
    )
    samples, _ = fly_star(errors)
    got = _values(calibrate(read_observations([write_log(tmp_path / "s-000.jsonl", samples)])))
    assert got["water_longitudinal_scale"][0] == pytest.approx(1 / 1.15, abs=SCALE_TOL)
    assert got["wind_angle_offset_deg"][0] == pytest.approx(-8.0, abs=ANGLE_TOL_DEG)
    assert got["wind_speed_factor"][0] == pytest.approx(1.0, abs=SCALE_TOL)
    # Every value given is within 3σ of the truth it claims, or held and said so.
    truth = {
        "water_longitudinal_scale": 1 / 1.15,
        "water_longitudinal_offset_m_s": 0.0,
        "water_transverse_offset_m_s": 0.0,
        "wind_angle_offset_deg": -8.0,
        "wind_speed_factor": 1.0,
    }
    for name, value in truth.items():
        v, sigma, held = got[name]
        assert held or (sigma is not None and abs(v - value) < max(3 * sigma, 0.01)), (
            name,
            v,
            sigma,
        )

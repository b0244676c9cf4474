"""The sim's instrument errors change what its NMEA says, and by exactly the error."""

from __future__ import annotations

import math
import os
import select

import pytest

from companiond.sensors.nmea import LineFramer, NmeaError, parse_sentence
from companiond.sensors.readings import WaterSpeed, Wind
from companiond.sim import control
from companiond.sim.instrument_faults import InstrumentFaults
from companiond.sim.nmea import Instruments
from companiond.sim.physics import HullState
from companiond.sim.runner import SimBoat, SimOptions, build_world
from tests.sim.test_nmea import options, read_lines
from tests.support.sim import sim_process


def _readings(errors: InstrumentFaults, t: float = 0.0) -> tuple[Wind, WaterSpeed, WaterSpeed]:
    """One MWV, VBW and VHW of a boat at 3 m/s forward, 0.4 m/s to starboard, in 7 m/s wind."""
    world = build_world(SimOptions(wind_m_s=7.0, wind_from_deg=60.0, gusts=False, seed=1))
    world.state = HullState(psi=0.3, u=3.0, v=0.4)
    world.t = t
    inst = Instruments(world, errors=errors, seed=1)
    inst.open()  # the real pty: what is read back is what the sim sent
    try:
        inst.tick()
        data = b""
        while select.select([inst.slave], [], [], 0.05)[0]:
            data += os.read(inst.slave, 4096)
    finally:
        inst.close()
    out = [parse_sentence(line, 0.0, "sim") for line in LineFramer().feed(data)]
    wind = next(r for r in out if isinstance(r, Wind))
    vbw = next(r for r in out if isinstance(r, WaterSpeed) and r.sentence == "VBW")
    vhw = next(r for r in out if isinstance(r, WaterSpeed) and r.sentence == "VHW")
    return wind, vbw, vhw


def test_default_instruments_are_exact_plus_noise() -> None:
    assert InstrumentFaults().perfect
    _wind, vbw, vhw = _readings(InstrumentFaults())
    assert vbw.longitudinal_m_s == pytest.approx(3.0, abs=0.2)
    assert vbw.transverse_m_s == pytest.approx(0.4, abs=0.2)
    assert vhw.longitudinal_m_s == pytest.approx(vbw.longitudinal_m_s, abs=0.01)


def test_each_error_changes_the_sentences_by_itself() -> None:
    # The same seed draws the same noise: the differences are the errors, to NMEA rounding.
    base_w, base_b, _base_h = _readings(InstrumentFaults())
    faulty = InstrumentFaults(
        wheel_long_scale=1.15,
        wheel_long_offset_m_s=0.1,
        wheel_trans_scale=0.5,
        wheel_trans_offset_m_s=-0.05,
        wind_angle_offset_deg=8.0,
        wind_speed_factor=1.2,
    )
    w, b, h = _readings(faulty)
    knot = 0.006  # two decimals of knots, in m/s
    assert b.longitudinal_m_s - base_b.longitudinal_m_s == pytest.approx(0.15 * 3.0 + 0.1, abs=knot)
    assert b.transverse_m_s is not None
    assert base_b.transverse_m_s is not None
    assert b.transverse_m_s - base_b.transverse_m_s == pytest.approx(-0.5 * 0.4 - 0.05, abs=knot)
    assert h.longitudinal_m_s == pytest.approx(b.longitudinal_m_s, abs=knot)
    turn = math.degrees(w.angle_rad - base_w.angle_rad) % 360.0
    assert turn == pytest.approx(8.0, abs=0.11)
    # The speed noise is added after the factor: 1.2 × truth + noise vs truth + noise.
    truth = math.hypot(
        *build_world(SimOptions(wind_m_s=7.0, wind_from_deg=60.0)).apparent_wind_body()
    )
    assert truth > 0
    assert w.speed_m_s - base_w.speed_m_s == pytest.approx(0.2 * _apparent(), abs=0.06)


def _apparent() -> float:
    world = build_world(SimOptions(wind_m_s=7.0, wind_from_deg=60.0, gusts=False, seed=1))
    world.state = HullState(psi=0.3, u=3.0, v=0.4)
    return math.hypot(*world.apparent_wind_body())


def test_fouling_drifts_the_wheel_scales_down_over_time() -> None:
    fouled = InstrumentFaults(wheel_long_scale=1.1, wheel_fouling_per_hour=0.1)
    assert fouled.fouling(0.0) == 1.0
    assert fouled.fouling(1800.0) == pytest.approx(0.95)
    assert fouled.wheels(3.0, 0.0, 3600.0)[0] == pytest.approx(0.9 * 1.1 * 3.0)
    _, start, _ = _readings(fouled, t=0.0)
    _, later, _ = _readings(fouled, t=3600.0)
    assert start.longitudinal_m_s - later.longitudinal_m_s == pytest.approx(
        0.1 * 1.1 * 3.0, abs=0.01
    )


@pytest.mark.parametrize(
    ("field", "value"),
    [("wheel_long_scale", 0.0), ("wind_speed_factor", math.nan), ("wheel_fouling_per_hour", 2.0)],
)
def test_bad_values_are_refused_naming_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        InstrumentFaults(**{field: value})


def test_live_control_request_sets_and_refuses() -> None:
    boat = SimBoat(options())
    reply = control.handle(boat, b'{"op": "set_instrument_faults", "wind_angle_offset_deg": 8}')
    assert reply["ok"]
    assert reply["result"]["wind_angle_offset_deg"] == 8.0
    assert boat.instruments.errors.wind_angle_offset_deg == 8.0
    bad = control.handle(boat, b'{"op": "set_instrument_faults", "wheel_scale": 1.1}')
    assert not bad["ok"]
    assert "wheel_scale" in bad["error"]
    bad = control.handle(boat, b'{"op": "set_instrument_faults", "wind_speed_factor": 99}')
    assert not bad["ok"]
    assert "wind_speed_factor" in bad["error"]
    assert boat.instruments.errors.wind_speed_factor == 1.0  # a refused request changes nothing


def _parse(line: bytes) -> object:
    try:
        return parse_sentence(line.strip(), 0.0, "sim")
    except NmeaError:
        return None  # at rest, VHW's noise goes below zero, which the parser refuses


async def test_sim_cli_options_reach_the_pty() -> None:
    # At rest in calm water the wheels read their offsets; the anemometer its offset angle.
    async with sim_process(
        wheel_long_offset=0.5, wind=6.0, wind_from=0.0, no_gusts=True, wind_angle_offset=20.0
    ) as sim:
        lines = [line for _, line in await read_lines(sim.pty_path, 1.5)]
        status = await sim.status()
        await sim.set_instrument_faults(wheel_long_offset_m_s=0.0)
        later = [line for _, line in await read_lines(sim.pty_path, 1.2)]
    assert status["instrument_faults"]["wheel_long_offset_m_s"] == 0.5
    readings = [_parse(line) for line in lines]
    vbw = [r for r in readings if isinstance(r, WaterSpeed) and r.sentence == "VBW"]
    mwv = [r for r in readings if isinstance(r, Wind)]
    assert vbw
    assert all(r.longitudinal_m_s == pytest.approx(0.5, abs=0.2) for r in vbw)
    assert mwv
    assert sum(math.degrees(r.angle_rad) for r in mwv) / len(mwv) == pytest.approx(20.0, abs=5)
    after = [_parse(line) for line in later]
    vbw_after = [r for r in after if isinstance(r, WaterSpeed) and r.sentence == "VBW"]
    # (The first lines read may still be the pty's backlog from before the change.)
    assert len(vbw_after) >= 2
    assert all(abs(r.longitudinal_m_s) < 0.2 for r in vbw_after[-2:])

"""The wheel scale learnt on the water: recovers what is there, refuses what is not."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import pytest

from companiond import geo
from companiond.config import Settings, WheelScaleConfig
from companiond.control.forces import ForceEstimator
from companiond.control.wheelscale import WheelScaleFilter, WheelScaleParams
from companiond.sensors.readings import WaterSpeed
from companiond.sim.instrument_faults import InstrumentFaults

Reading = tuple[float, float, float | None, float, float, float]  # t, long, trans, vn, ve, psi
Current = Callable[[float, float, float], tuple[float, float]]  # (t, n, e) -> (cn, ce)

# The tracking bench's octagon: headings 45° apart, 50 m legs at 3 m/s, turns at 0.3 rad/s.
OCTAGON = [45.0 * k for k in range(8)]


def steady(cn: float = -0.7, ce: float = -0.7) -> Current:
    """A current the same everywhere and always."""
    return lambda _t, _n, _e: (cn, ce)


def flight(
    headings_deg: Sequence[float],
    faults: InstrumentFaults,
    *,
    current: Current | None = None,
    leg_s: float = 17.0,
    speed: float = 3.0,
    leeway: float = 0.1,
    rate: float = 0.3,
    dt: float = 0.5,
    seed: int = 1,
    transverse: bool = True,
) -> Iterator[Reading]:
    """Paddle-wheel readings (VBW at 2 Hz) of a boat flying `headings_deg` in turn."""
    rng = np.random.default_rng(seed)
    cur = current or steady()
    t, n, e = 0.0, 0.0, 0.0
    psi = math.radians(headings_deg[0])
    for target_deg in headings_deg:
        target = math.radians(target_deg)
        steps = int(leg_s / dt)
        for _ in range(steps):
            err = geo.wrap_pi(target - psi)
            psi += max(-rate * dt, min(rate * dt, err))
            bn, be = geo.body_to_ned(speed, leeway, psi)
            cn, ce = cur(t, n, e)
            vn, ve = bn + cn, be + ce
            n, e = n + vn * dt, e + ve * dt
            lon, tr = faults.wheels(speed, leeway, t)
            z = rng.standard_normal(4)
            yield (
                t,
                lon + 0.05 * z[0],
                tr + 0.05 * z[1] if transverse else None,
                vn + 0.03 * z[2],
                ve + 0.03 * z[3],
                psi,
            )
            t += dt


def fly(readings: Iterator[Reading], params: WheelScaleParams | None = None) -> WheelScaleFilter:
    """Feed every reading to a fresh filter."""
    f = WheelScaleFilter(params)
    for t, lon, tr, vn, ve, psi in readings:
        f.update(t, lon, tr, v_north=vn, v_east=ve, heading_rad=psi)
    return f


@pytest.mark.parametrize("scale", [1.15, 0.9, 1.0])
def test_recovers_an_injected_wheel_scale_on_the_octagon(scale: float) -> None:
    # Tolerance: 1 % of the factor (the filter's 1σ here is ~0.8 %), two laps.
    f = fly(flight(OCTAGON * 2, InstrumentFaults(wheel_long_scale=scale)))
    assert f.in_use
    assert f.factor == pytest.approx(1.0 / scale, abs=0.01)
    assert f.scale_std < 0.015
    info = f.describe()
    assert info["in_use"] is True
    assert info["factor"] == pytest.approx(f.factor)
    assert info["updates"] == f.updates > 0


def test_flies_after_the_first_turn_not_before() -> None:
    faults = InstrumentFaults(wheel_long_scale=1.15)
    f = fly(flight([45.0], faults, leg_s=30.0))
    # One heading: scale and current along it trade off exactly; nothing is learnt.
    assert not f.in_use
    assert f.factor == 1.0
    assert f.scale_std > 0.09
    f = fly(flight([45.0, 90.0], faults, leg_s=17.0))
    assert f.in_use
    assert abs(f.factor - 1 / 1.15) < abs(1.0 - 1 / 1.15) / 2  # half-way there, at least


def test_a_scale_beyond_the_bounds_is_clipped() -> None:
    f = fly(flight(OCTAGON * 2, InstrumentFaults(wheel_long_scale=1.6)))
    assert f.scale < 0.7  # what it saw
    assert f.factor == WheelScaleParams().min_scale  # what it flies


def test_a_current_that_jumps_at_a_turn_does_not_teach_a_wrong_scale() -> None:
    # Designed to mislead: the current turns and doubles the moment the boat turns, as a
    # river's does leaving a bay for the channel. Perfect wheels: the factor flown must stay
    # near 1 throughout (a wrong one would put the jump on every later corner).
    def jump(t: float, _n: float, _e: float) -> tuple[float, float]:
        return (-0.7, -0.7) if t < 17.0 else (0.0, -1.6)

    f = WheelScaleFilter()
    flown = []
    for t, lon, tr, vn, ve, psi in flight(OCTAGON, InstrumentFaults(), current=jump):
        f.update(t, lon, tr, v_north=vn, v_east=ve, heading_rad=psi)
        flown.append(f.factor)
    assert max(abs(k - 1.0) for k in flown) < 0.03
    assert f.refused["innovation"] >= WheelScaleParams().restart_after
    assert f.restarts >= 1
    assert f.in_use  # and it learnt again from the turns after the jump
    assert abs(f.factor - 1.0) < 0.02


def test_a_jump_after_the_scale_is_learnt_forgets_it_then_learns_it_again() -> None:
    faults = InstrumentFaults(wheel_long_scale=1.15)

    def jump(t: float, _n: float, _e: float) -> tuple[float, float]:
        return (-0.7, -0.7) if t < 140.0 else (0.0, -1.6)

    f = WheelScaleFilter()
    restarted_at: float | None = None
    for t, lon, tr, vn, ve, psi in flight(OCTAGON * 2, faults, current=jump):
        before = f.restarts
        f.update(t, lon, tr, v_north=vn, v_east=ve, heading_rad=psi)
        if f.restarts > before and restarted_at is None:
            restarted_at = t
            assert f.factor == 1.0  # back to the configured correction, not to the new data
            assert not f.in_use
    assert restarted_at is not None
    assert restarted_at > 140.0
    assert f.in_use
    assert f.factor == pytest.approx(1 / 1.15, abs=0.015)


def test_a_current_that_varies_across_the_water_costs_little() -> None:
    # The hard weather's ±30 % over ~100 m: perfect wheels stay within 3 %.
    def field(_t: float, n: float, e: float) -> tuple[float, float]:
        k = 1.0 + 0.3 * math.sin(n / 30.0) * math.cos(e / 40.0)
        return -0.7 * k, -0.7 * k

    f = fly(flight(OCTAGON * 2, InstrumentFaults(), current=field))
    assert abs(f.factor - 1.0) < 0.03


def test_vhw_alone_learns_from_the_headings_and_vhw_beside_vbw_is_not_counted_twice() -> None:
    faults = InstrumentFaults(wheel_long_scale=1.15)
    f = fly(flight(OCTAGON * 2, faults, transverse=False))
    assert f.factor == pytest.approx(1 / 1.15, abs=0.02)
    both = WheelScaleFilter()
    for t, lon, tr, vn, ve, psi in flight(OCTAGON, faults):
        both.update(t, lon, tr, v_north=vn, v_east=ve, heading_rad=psi)
        both.update(t + 0.01, lon, None, v_north=vn, v_east=ve, heading_rad=psi)
    once = fly(flight(OCTAGON, faults))
    assert both.updates == once.updates
    assert both.scale == pytest.approx(once.scale)


def test_bad_readings_are_refused_and_a_silence_keeps_the_factor() -> None:
    faults = InstrumentFaults(wheel_long_scale=1.15)
    f = fly(flight(OCTAGON * 2, faults))
    k, sd = f.scale, f.scale_std
    assert not f.update(f.t or 0.0, math.nan, 0.1, v_north=3.0, v_east=0.0, heading_rad=0.0)
    assert f.refused["non_finite"] == 1
    t = (f.t or 0.0) + 100.0  # a long silence: the current is forgotten, the factor is not
    assert not f.update(t, 0.2, 0.0, v_north=0.2, v_east=0.0, heading_rad=0.0)
    assert f.refused["slow"] >= 1
    assert f.scale == k
    assert f.scale_std == pytest.approx(sd, rel=0.05)
    assert f.P[1, 1] > 1.0  # the current is unknown again
    assert f.in_use


def test_disabled_learns_nothing() -> None:
    f = fly(
        flight(OCTAGON, InstrumentFaults(wheel_long_scale=1.15)), WheelScaleParams(enabled=False)
    )
    assert f.updates == 0
    assert f.factor == 1.0


def test_the_params_fly_the_configs_defaults_and_refuse_nonsense() -> None:
    cfg = WheelScaleConfig()
    p = WheelScaleParams(**cfg.model_dump())
    assert p == WheelScaleParams()
    assert Settings().wheel_scale == cfg
    with pytest.raises(ValueError, match="max_std"):
        WheelScaleParams(max_std=0.0)
    # The config names the key it refuses.
    from companiond.config import ConfigError, load_settings

    for key, bad in (("max_std", -0.1), ("min_scale", 1.2), ("current_walk_m_s", math.nan)):
        with pytest.raises(ConfigError, match=f"wheel_scale.{key}"):
            load_settings(None, wheel_scale={key: bad})
    with pytest.raises(ValueError, match="min_scale"):
        WheelScaleParams(min_scale=1.1)


def _water(t: float, lon: float, tr: float | None) -> WaterSpeed:
    return WaterSpeed(
        t=t,
        port="wheel",
        sentence="VBW" if tr is not None else "VHW",
        longitudinal_m_s=lon,
        transverse_m_s=tr,
    )


def test_the_force_estimate_flies_the_learnt_scale() -> None:
    # Wheels 15 % high: the current estimate is 0.45 m/s off along the heading until learnt.
    faults = InstrumentFaults(wheel_long_scale=1.15)
    truth = (-0.7, -0.7)
    errors: dict[str, float] = {}
    for enabled in (False, True):
        est = ForceEstimator(wheel_scale=WheelScaleParams(enabled=enabled))
        last = 0.0
        for t, lon, tr, vn, ve, psi in flight(OCTAGON * 2, faults):
            est.update_water(_water(t, lon, tr), vn, ve, psi)
            last = t
        f = est.estimate(last)
        assert f.current_n is not None
        assert f.current_e is not None
        errors[str(enabled)] = math.dist((f.current_n, f.current_e), truth)
        info = est.describe_wheel_scale()
        assert (info["wheel"]["in_use"] if info else False) is enabled
    assert errors["False"] > 0.35
    assert errors["True"] < 0.1


def test_the_daemon_shows_what_it_learnt(tmp_path: Path) -> None:
    from companiond.boat.daemon import _state_wheel_scale
    from companiond.boat.flight import Flight
    from companiond.config import load_settings

    settings = load_settings(
        None,
        mqtt={"enabled": False},
        recorder={"dir": str(tmp_path / "logs")},
        wheel_scale={"max_std": 0.05},
    )
    flight = Flight(settings)
    est = flight.reactive.estimator
    assert est.describe_wheel_scale() == {}  # no reading yet
    for t, lon, tr, vn, ve, psi in flight_readings():
        est.update_water(_water(t, lon, tr), vn, ve, psi)
    info = flight.effect_model_info()["wheel_scale"]["wheel"]
    assert info["in_use"] is True
    assert info["factor"] == pytest.approx(1 / 1.15, abs=0.01)
    assert _state_wheel_scale({"wheel_scale": {"wheel": info}}) == {
        "wheel": {"in_use": True, "factor": round(info["factor"], 2)}
    }
    assert _state_wheel_scale({}) is None
    off = load_settings(
        None,
        mqtt={"enabled": False},
        recorder={"dir": str(tmp_path / "logs")},
        wheel_scale={"enabled": False},
    )
    est = Flight(off).reactive.estimator
    for t, lon, tr, vn, ve, psi in flight_readings():
        est.update_water(_water(t, lon, tr), vn, ve, psi)
    assert est.describe_wheel_scale() == {}


def flight_readings() -> Iterator[Reading]:
    """Two laps of the octagon with the wheels 15 % high."""
    return flight(OCTAGON * 2, InstrumentFaults(wheel_long_scale=1.15))

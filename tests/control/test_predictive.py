"""Predictive mode: the map ahead, blended with the live estimate, and every fallback."""

from __future__ import annotations

import asyncio
import contextlib
import math
import re
from pathlib import Path

import numpy as np
import pytest

from companiond import geo
from companiond.control.forces import ForceEstimator
from companiond.control.loop import ControlLoop
from companiond.control.mission import Mission
from companiond.control.predictive import (
    MAP_LIVE,
    MAP_ONLY,
    OFF,
    REACTIVE,
    PredictiveCorrector,
    PredictiveParams,
    Route,
)
from companiond.control.reactive import ReactiveCorrector
from companiond.maps.forcefit import fit_forcemap
from companiond.maps.forcemap import ForceMap, MapParams
from companiond.sensors.readings import WaterSpeed
from companiond.state import VehicleState
from tests.flight.fakes import ORIGIN, FakeTime, FakeVehicle
from tests.support.forcemap import MAP_ORIGIN, current_field, field_data, to_lat_lon

FAST = MapParams(hyper_subset=400, block_samples=100)
# A mission origin 40 m north-east of the map's: the corrector must convert between them.
MISSION = geo.Origin(*(float(v[0]) for v in to_lat_lon([40.0], [40.0])))


@pytest.fixture(scope="module")
def fmap() -> ForceMap:
    fitted, _ = fit_forcemap(field_data(3000, seed=4), params=FAST, origin=MAP_ORIGIN)
    return fitted


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def state(heading: float = 0.0, speed: float = 3.0) -> VehicleState:
    return VehicleState(
        t=0.0,
        lat=MISSION.lat,
        lon=MISSION.lon,
        v_north_m_s=speed * math.cos(heading),
        v_east_m_s=speed * math.sin(heading),
        heading_rad=heading,
        flight_mode="OFFBOARD",
        armed=True,
    )


def corrector(
    fmap: ForceMap | None, clock: Clock, params: PredictiveParams | None = None
) -> tuple[PredictiveCorrector, ReactiveCorrector]:
    reactive = ReactiveCorrector(ForceEstimator(), vehicle_state=state, clock=clock)
    return PredictiveCorrector(reactive, fmap, map_error=None, params=params), reactive


def feed_current(reactive: ReactiveCorrector, clock: Clock, cn: float, ce: float, n: int) -> None:
    """n VBW readings at 2 Hz that a boat heading north at 3 m/s reads in current (cn, ce)."""
    s = state()
    for _ in range(n):
        clock.t += 0.5
        f, st = geo.ned_to_body(s.v_north_m_s - cn, s.v_east_m_s - ce, s.heading_rad)
        reactive.on_reading(WaterSpeed(f, st, clock.t, "test"))


def route_at(pos: tuple[float, float], ahead: float = 10.0) -> Route:
    # A leg north along the mission's e = -40 (the map's e = 0), from n = -140 to +60.
    return Route(MISSION, (-140.0, -40.0), (60.0, -40.0), pos, ahead)


def map_current_at(fmap: ForceMap, n_map: float, e_map: float) -> tuple[float, float]:
    q = fmap.predict_ned([n_map], [e_map])
    assert q.current is not None
    return float(q.current.north[0]), float(q.current.east[0])


def test_the_route_runs_from_the_boat_to_the_carrot_and_stops_at_b() -> None:
    r = Route(MISSION, (0.0, 0.0), (100.0, 0.0), (20.0, 3.0), 10.0)
    pts = r.ahead(5)
    assert [p[0] for p in pts] == pytest.approx([21.0, 23.0, 25.0, 27.0, 29.0])
    assert all(p[1] == 0.0 for p in pts)
    near_b = Route(MISSION, (0.0, 0.0), (100.0, 0.0), (96.0, 0.0), 10.0).ahead(2)
    assert [p[0] for p in near_b] == pytest.approx([97.0, 99.0])


def test_map_and_live_combine_the_live_level_with_the_maps_change_ahead(fmap: ForceMap) -> None:
    clock = Clock()
    pred, reactive = corrector(fmap, clock)
    bias = (0.12, -0.08)  # today's current is the map's plus this
    # The boat at the map's n = -80, e = 0, where the current changes along the leg.
    here = map_current_at(fmap, -80.0, 0.0)
    feed_current(reactive, clock, here[0] + bias[0], here[1] + bias[1], 12)
    for _ in range(30):  # ticks at the boat's position: the map's history fills
        p = pred.predict(3.0, route=route_at((-120.0, -40.0), ahead=40.0))
        clock.t += 0.1
    assert p.source == MAP_LIVE
    assert p.source_reason is None
    assert p.drift is not None
    assert p.map_bias == pytest.approx(bias, abs=0.02)
    assert p.map_current is not None
    # The current flown is the map's ahead, shifted by the live bias: not the value here.
    ahead = np.mean([map_current_at(fmap, n, 0.0) for n in np.linspace(-77.5, -42.5, 8)], axis=0)
    assert p.force.current_n == pytest.approx(ahead[0] + bias[0], abs=0.02)
    assert p.force.current_e == pytest.approx(ahead[1] + bias[1], abs=0.02)
    live = reactive.estimate()
    assert live.current_n is not None
    assert live.current_e is not None
    assert p.force.current_n is not None
    assert p.force.current_e is not None
    # What lies ahead differs from what the boat feels now: that is the point.
    assert math.hypot(p.force.current_n - live.current_n, p.force.current_e - live.current_e) > 0.05
    assert p.model == "default+forcemap"


def test_the_map_alone_flies_when_the_live_current_is_absent(fmap: ForceMap) -> None:
    pred, _ = corrector(fmap, Clock())
    p = pred.predict(3.0, route=route_at((-40.0, -40.0)))
    assert p.source == MAP_ONLY
    assert p.drift is not None
    assert p.source_reason is not None
    assert "bias unchecked" in p.source_reason
    cn, _ = current_field(np.array([5.0]), np.array([0.0]))
    assert p.force.current_n == pytest.approx(float(cn[0]), abs=0.04)
    strict, _ = corrector(fmap, Clock(), PredictiveParams(allow_map_only=False))
    q = strict.predict(3.0, route=route_at((-40.0, -40.0)))
    assert q.source == OFF
    assert q.drift is None
    assert q.reason is not None
    assert "current estimate absent" in q.reason


def test_no_map_flies_reactive_and_says_why(tmp_path: Path) -> None:
    clock = Clock()
    reactive = ReactiveCorrector(ForceEstimator(), vehicle_state=state, clock=clock)
    feed_current(reactive, clock, 0.3, 0.1, 8)
    none = PredictiveCorrector.from_file(reactive, None)
    p = none.predict(3.0, route=route_at((-40.0, -40.0)))
    assert (p.source, p.drift is not None) == (REACTIVE, True)
    assert p.source_reason == "no force map is configured ([control] forcemap)"
    (tmp_path / "bad.skops").write_bytes(b"junk")
    bad = PredictiveCorrector.from_file(reactive, tmp_path / "bad.skops")
    p = bad.predict(3.0, route=route_at((-40.0, -40.0)))
    assert p.source == REACTIVE
    assert p.source_reason is not None
    assert p.source_reason.startswith("force map refused:")
    assert "not a readable skops file" in p.source_reason
    assert bad.describe()["loaded"] is False
    # The reactive answer is exactly reactive mode's.
    assert p.drift == reactive.predict(3.0).drift


def test_outside_the_map_flies_reactive_and_neither_flies_off(fmap: ForceMap) -> None:
    clock = Clock()
    pred, reactive = corrector(fmap, clock)
    # A leg that starts in the map and runs out of it; the boat already past its edge.
    far = Route(MISSION, (0.0, -40.0), (400.0, -40.0), (300.0, -40.0), 10.0)
    p = pred.predict(3.0, route=far)
    assert p.source == OFF  # no live estimate either
    assert p.drift is None
    assert p.source_reason is not None
    assert "outside the force map" in p.source_reason
    feed_current(reactive, clock, 0.3, 0.1, 8)
    p = pred.predict(3.0, route=far)
    assert p.source == REACTIVE
    assert p.drift is not None
    assert p.source_reason is not None
    assert "m outside the force map" in p.source_reason


def test_a_map_far_from_the_mission_flies_reactive(fmap: ForceMap) -> None:
    clock = Clock()
    pred, reactive = corrector(fmap, clock)
    feed_current(reactive, clock, 0.3, 0.1, 8)
    elsewhere = geo.Origin(34.10, -81.21)  # 5.5 km north
    p = pred.predict(3.0, route=Route(elsewhere, (0.0, 0.0), (100.0, 0.0), (10.0, 0.0), 10.0))
    assert p.source == REACTIVE
    assert p.source_reason is not None
    assert re.search(
        r"does not reach this leg \(its nearest water is 5\d{3} m away\)", p.source_reason
    )


def test_an_uncertain_map_flies_reactive(fmap: ForceMap) -> None:
    clock = Clock()
    pred, reactive = corrector(fmap, clock, PredictiveParams(current_std_max_m_s=1e-4))
    feed_current(reactive, clock, 0.3, 0.1, 8)
    p = pred.predict(3.0, route=route_at((-40.0, -40.0)))
    assert p.source == REACTIVE
    assert p.source_reason is not None
    assert "uncertain ahead" in p.source_reason
    # The default threshold trusts the same water.
    ok, live = corrector(fmap, clock)
    feed_current(live, clock, 0.3, 0.1, 8)
    assert ok.predict(3.0, route=route_at((-40.0, -40.0))).source == MAP_LIVE


def test_no_route_flies_reactive(fmap: ForceMap) -> None:
    clock = Clock()
    pred, reactive = corrector(fmap, clock)
    feed_current(reactive, clock, 0.3, 0.1, 8)
    p = pred.predict(3.0)
    assert (p.source, p.source_reason) == (REACTIVE, "no route ahead was given")


def test_a_refused_drift_falls_back(fmap: ForceMap) -> None:
    clock = Clock()
    pred, reactive = corrector(fmap, clock)
    feed_current(reactive, clock, 0.3, 0.1, 8)
    p = pred.predict(math.nan, route=route_at((-40.0, -40.0)))
    assert p.source == OFF
    assert p.drift is None
    assert p.source_reason is not None
    assert "drift was refused" in p.source_reason


def test_params_are_checked() -> None:
    with pytest.raises(ValueError, match="current_std_max_m_s"):
        PredictiveParams(current_std_max_m_s=0.0)
    with pytest.raises(ValueError, match="route_points"):
        PredictiveParams(route_points=0)


# -- in the control loop (fake clock, kinematic fake vehicle: tests/flight/fakes.py) ---------


async def _fly(loop: ControlLoop, ticks: int) -> None:
    task = asyncio.create_task(loop.run())
    done = asyncio.Event()
    target = loop.ticks + ticks
    loop.on_tick(lambda: done.set() if loop.ticks >= target else None)
    try:
        await asyncio.wait_for(done.wait(), 20)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def _loop_with(
    fmap: ForceMap | None, start: tuple[float, float], *, instruments: bool = True
) -> tuple[ControlLoop, FakeVehicle]:
    ft = FakeTime()
    veh = FakeVehicle(ft, drift=(0.0, 0.2), start=start)
    reactive = ReactiveCorrector(ForceEstimator(), vehicle_state=veh.snapshot, clock=ft.clock)
    predictive = PredictiveCorrector(reactive, fmap, map_error="no force map is loaded (test)")

    def feed() -> None:
        t, h = ft.clock(), veh.heading
        f, s = geo.ned_to_body(veh.vn - veh.drift[0], veh.ve - veh.drift[1], h)
        reactive.on_reading(WaterSpeed(f, s, t, "fake"))

    loop = ControlLoop(
        veh,
        rate_hz=10.0,
        mode="predictive",
        reactive=reactive,
        predictive=predictive,
        clock=ft.clock,
        sleep=ft.sleep,
    )
    if instruments:
        loop.on_tick(feed)
    wps = [ORIGIN.to_geodetic(start[0] + d, start[1]) for d in (0.0, 3000.0)]
    m = Mission.from_waypoints(wps, speed_m_s=3.0, max_waypoints=10, origin=ORIGIN)
    m.start()
    loop.attach(m, "m")
    return loop, veh


async def test_the_loop_flies_predictive_where_the_map_serves_and_says_so(fmap: ForceMap) -> None:
    assert ORIGIN == MAP_ORIGIN  # the fake vehicle flies on the map's water
    loop, _ = _loop_with(fmap, (-120.0, 0.0))
    events: list[tuple[str, str]] = []
    loop.on_event(lambda k, t: events.append((k, t)))
    await _fly(loop, 40)
    st = loop.status()
    assert st.mode_active == "predictive"
    assert st.fallback_reason is None
    assert st.note is not None
    assert st.note.startswith("source map+live")
    assert st.model == "default+forcemap"
    assert st.drift is not None
    # Flown on past the map's edge (+150 m and its reach): reactive, and the state says why.
    await _fly(loop, 1200)
    st = loop.status()
    assert st.mode_active == "reactive"
    assert st.fallback_reason is not None
    assert "outside the force map" in st.fallback_reason
    assert any(k == "fallback" and "outside the force map" in t for k, t in events)


async def test_the_loop_without_a_map_flies_reactive_and_says_why() -> None:
    loop, _ = _loop_with(None, (0.0, 0.0))
    await _fly(loop, 40)
    st = loop.status()
    assert st.mode_active == "reactive"
    assert st.fallback_reason == "no force map is loaded (test)"


def test_a_daemon_with_a_bad_map_still_builds_and_flies_reactive(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from companiond.boat.flight import Flight
    from companiond.config import load_settings

    (tmp_path / "bad.skops").write_bytes(b"junk")
    settings = load_settings(
        None,
        control={"mode": "predictive", "forcemap": str(tmp_path / "bad.skops")},
        recorder={"enabled": False},
    )
    flight = Flight(settings)  # builds; nothing connects until it is entered
    assert flight.loop.predictive is flight.predictive
    assert flight.predictive.forcemap is None
    assert flight.predictive.map_error is not None
    assert flight.predictive.map_error.startswith("force map refused:")
    assert "predictive mode will fly reactive" in caplog.text


def test_a_daemon_loads_a_good_map(fmap: ForceMap, tmp_path: Path) -> None:
    from companiond.boat.flight import Flight
    from companiond.config import load_settings

    path = fmap.save(tmp_path / "map.skops")
    settings = load_settings(
        None, control={"mode": "predictive", "forcemap": str(path)}, recorder={"enabled": False}
    )
    flight = Flight(settings)
    assert flight.predictive.forcemap is not None
    assert flight.predictive.describe()["loaded"] is True


async def test_the_loop_flies_the_map_alone_without_instruments_and_says_so(fmap: ForceMap) -> None:
    loop, _ = _loop_with(fmap, (-120.0, 0.0), instruments=False)
    await _fly(loop, 20)
    st = loop.status()
    assert st.mode_active == "predictive"
    assert st.note is not None
    assert st.note.startswith("source map")
    assert st.fallback_reason is not None
    assert "the map alone, its bias unchecked" in st.fallback_reason

"""A boat's predicted stop: from the braking figures its state publishes, else `BRAKE_S`."""

from __future__ import annotations

import json
import logging
import math

import pytest

from companiond.config import MqttConfig
from companiond.fleet.separation import BRAKE_S, Mover, decide, stop_m, track
from companiond.fleet.supervisor import Supervisor
from tests.daemon.test_payloads import TUNING, _adapter
from tests.fleet.test_supervisor import fleet_cfg, three_boat_survey

PATH = [(100.0, 0.0)]  # due north, far enough to stop on


def _mover(brake: tuple[float, float] | None, speed: float = 3.0) -> Mover:
    return Mover("b1", (0.0, 0.0), PATH, speed, 50.0, moving=True, brake=brake)


def test_the_stop_is_v2_over_2_decel_plus_the_margin_with_the_figures() -> None:
    m = _mover((0.5, 2.0))
    assert stop_m(m) == pytest.approx(3.0**2 / (2 * 0.5) + 2.0)  # 11 m, not 7.5 m
    rest = track(m, False)
    assert rest.shape[1] == 2
    assert rest[0] == pytest.approx([11.0, 0.0])
    assert rest[-1] == pytest.approx([11.0, 0.0])
    # A hard-braking boat stops short of what the constant says.
    assert stop_m(_mover((2.0, 0.5))) == pytest.approx(9.0 / 4.0 + 0.5)


def test_without_the_figures_the_stop_is_brake_s_of_the_speed() -> None:
    m = _mover(None)
    assert stop_m(m) == pytest.approx(3.0 * BRAKE_S)
    assert track(m, False)[-1] == pytest.approx([3.0 * BRAKE_S, 0.0])
    # A boat already stopped stays where it is, figures or not.
    still = Mover("b1", (5.0, 5.0), PATH, 3.0, 50.0, moving=False, brake=(0.5, 2.0))
    assert track(still, False)[-1] == pytest.approx([5.0, 5.0])


def _supervisor() -> Supervisor:
    mqtt = MqttConfig(host="127.0.0.1", port=1)  # never connected: only the state is read
    return Supervisor(three_boat_survey(), mqtt, fleet_cfg())


def test_the_supervisor_reads_the_figures_a_daemon_publishes(
    caplog: pytest.LogCaptureFixture,
) -> None:
    sup = _supervisor()
    # The state payload as the daemon builds and serialises it (tests/daemon/test_payloads).
    sup._on_state("b1", _adapter().state().to_json())
    sup.live["b1"].pos = (0.0, 0.0)
    with caplog.at_level(logging.INFO, logger="companiond.fleet.supervisor"):
        movers = {m.id: m for m in sup._movers()}
    assert movers["b1"].brake == (TUNING.decel_m_s2, TUNING.brake_margin_m)
    assert "no braking figures" not in caplog.text


@pytest.mark.parametrize(
    "tuning",
    [
        None,  # an older daemon: no autopilot_tuning at all
        {"sources": {}, "mismatches": []},  # an older daemon: only where they came from
        {"decel_m_s2": 0.0, "brake_margin_m": 1.0},  # not a deceleration
        {"decel_m_s2": "fast", "brake_margin_m": 1.0},
        {"decel_m_s2": True, "brake_margin_m": 1.0},
        {"decel_m_s2": 1.0},  # no margin
        {"decel_m_s2": 1.0, "brake_margin_m": -1.0},
    ],
)
def test_a_boat_without_usable_figures_falls_back_and_is_logged_once(
    caplog: pytest.LogCaptureFixture, tuning: dict[str, object] | None
) -> None:
    sup = _supervisor()
    state = {"mission": {}, "health": {"autopilot_tuning": tuning}}
    sup._on_state("b2", json.dumps(state).encode())
    sup.live["b2"].pos = (0.0, 0.0)
    with caplog.at_level(logging.INFO, logger="companiond.fleet.supervisor"):
        for _ in range(3):  # three ticks
            movers = {m.id: m for m in sup._movers()}
            assert movers["b2"].brake is None
            assert stop_m(movers["b2"]) == pytest.approx(movers["b2"].speed_m_s * BRAKE_S)
    said = [r for r in caplog.records if "no braking figures" in r.getMessage()]
    assert len(said) == 1
    assert "b2" in said[0].getMessage()
    assert math.isfinite(stop_m(movers["b2"]))


def test_the_stop_is_from_the_boats_own_speed_not_the_surveys() -> None:
    # Slowed to 1.5 m/s (a turn, a head current), a boat flying a 3 m/s survey stops in
    # 1.5²/0.8 + 1.5 = 4.3 m, not the 12.75 m of the survey's speed; pushed to 4 m/s, 21.5 m.
    slow = Mover("b1", (0.0, 0.0), PATH, 3.0, 50.0, moving=True, brake=(0.4, 1.5), sog_m_s=1.5)
    assert stop_m(slow) == pytest.approx(1.5**2 / 0.8 + 1.5)
    assert track(slow, False)[0] == pytest.approx([1.5**2 / 0.8 + 1.5, 0.0])
    fast = Mover("b1", (0.0, 0.0), PATH, 3.0, 50.0, moving=True, brake=(0.4, 1.5), sog_m_s=4.0)
    assert stop_m(fast) == pytest.approx(4.0**2 / 0.8 + 1.5)
    # Without figures, BRAKE_S of its own speed; without its speed, the survey's.
    assert stop_m(Mover("b1", (0.0, 0.0), PATH, 3.0, 50.0, moving=True, sog_m_s=1.5)) == (
        pytest.approx(1.5 * BRAKE_S)
    )
    assert stop_m(_mover((0.4, 1.5))) == pytest.approx(3.0**2 / 0.8 + 1.5)
    # The moving prediction still flies the route at the survey's speed.
    assert track(slow, True)[2] == pytest.approx([3.0, 0.0])


def test_the_supervisor_brakes_each_boat_from_its_own_telemetry_speed() -> None:
    sup = _supervisor()
    sup._on_state("b1", _adapter().state().to_json())
    sup._on_state("b2", _adapter().state().to_json())
    for bid, sog in (("b1", 1.5), ("b2", 4.0)):
        tel = {"lat": 34.05, "lon": -81.21, "sog_m_s": sog}
        sup._take_telemetry(bid, json.dumps(tel).encode())
    sup.fold_telemetry()
    movers = {m.id: m for m in sup._movers()}
    decel, margin = TUNING.decel_m_s2, TUNING.brake_margin_m
    assert movers["b1"].sog_m_s == 1.5
    assert stop_m(movers["b1"]) == pytest.approx(1.5**2 / (2 * decel) + margin)
    assert stop_m(movers["b2"]) == pytest.approx(4.0**2 / (2 * decel) + margin)
    assert movers["b1"].speed_m_s == movers["b2"].speed_m_s == sup.a.speed_m_s
    # Its telemetry gone quiet: its speed then is not its speed now; the survey's stands in.
    tel_mono = sup.live["b1"].tel_mono
    assert tel_mono is not None
    sup.live["b1"].tel_mono = tel_mono - 60.0
    quiet = {m.id: m for m in sup._movers()}["b1"]
    assert quiet.sog_m_s is None
    assert stop_m(quiet) == pytest.approx(sup.a.speed_m_s**2 / (2 * decel) + margin)


def test_a_boat_stopped_for_its_own_reasons_but_still_coasting_is_not_where_it_is() -> None:
    # The three-boat flight, 15 m separation: b1's park aborted (to send it another) at
    # 2.5 m/s was taken as standing where it was; b3, waiting for it, was let go and the two
    # passed at 8.3 m.
    coasting = Mover("b1", (0.0, 0.0), PATH, 3.0, 0.0, moving=False, brake=(0.4, 1.5), sog_m_s=2.5)
    assert track(coasting, False)[0] == pytest.approx([2.5**2 / 0.8 + 1.5, 0.0])
    still = Mover("b1", (0.0, 0.0), PATH, 3.0, 0.0, moving=False, brake=(0.4, 1.5), sog_m_s=0.2)
    assert track(still, False)[0] == pytest.approx([0.0, 0.0])
    # b3 a little way past where b1 would stop, about to fly across its bow: it waits.
    b3 = Mover("b3", (20.0, -20.0), [(20.0, 40.0)], 3.0, 100.0, moving=True)
    assert decide([coasting, b3], 15.0).wait == {"b3": "b1"}
    assert decide([still, b3], 15.0).wait == {}


def test_the_supervisor_gives_a_coasting_boat_without_a_route_its_way_on() -> None:
    sup = _supervisor()
    sup._on_state("b1", _adapter().state().to_json())
    lv = sup.live["b1"]
    sup.a.boats["b1"].pieces.clear()  # nothing left to fly (say, its park just aborted)
    for n in (0.0, 2.5):  # a second apart, northward
        lv.track.append((n, 0.0))
    lat, lon = sup.frame.to_geodetic(5.0, 0.0)
    tel = {"sog_m_s": 2.5, "lat": lat, "lon": lon}
    sup._take_telemetry("b1", json.dumps(tel).encode())
    sup.fold_telemetry()
    m = {m.id: m for m in sup._movers()}["b1"]
    assert not m.moving
    assert m.path
    assert m.path[0][0] > 50.0  # on northward
    assert m.path[0][1] == pytest.approx(0.0, abs=0.5)
    rest = track(m, False)[0]
    assert rest == pytest.approx([5.0 + 2.5**2 / (2 * TUNING.decel_m_s2) + TUNING.brake_margin_m,
                                  0.0], abs=0.5)  # fmt: skip

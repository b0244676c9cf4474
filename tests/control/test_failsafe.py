"""The failsafe table: each condition raised and cleared, priorities, hysteresis, config."""

from __future__ import annotations

import dataclasses
import math

import pytest

from companiond.config import ConfigError, FailsafeConfig, load_settings
from companiond.control.failsafe import Action, FailsafePolicy, Inputs

FLYING = Inputs(
    now=0.0,
    commanding=True,
    connected=True,
    flight_mode="OFFBOARD",
    position_age_s=0.1,
    position_ok=True,
    gnss_fix_type=3,
    gnss_satellites=14,
    gnss_eph_m=0.5,
    boat_inside_fence=True,
    operator_silent_s=1.0,
    battery=0.9,
    depth_m=5.0,
)


def _at(base: Inputs, t: float, **changes: object) -> Inputs:
    return dataclasses.replace(base, now=t, **changes)  # type: ignore[arg-type]


def _decide(policy: FailsafePolicy, t: float, **changes: object) -> tuple[str, list[str]]:
    """The action and the active conditions (latched ones left out)."""
    d = policy.evaluate(_at(FLYING, t, **changes))
    return d.action.slug, [c.name for c in d.conditions if not c.latched]


def test_all_well_continues() -> None:
    d = FailsafePolicy().evaluate(FLYING)
    assert d.action is Action.CONTINUE
    assert d.conditions == ()
    assert d.reason is None


@pytest.mark.parametrize(
    ("changes", "name", "action"),
    [
        ({"position_age_s": 3.0}, "position_stale", "hold"),
        ({"position_age_s": math.inf}, "position_stale", "hold"),
        ({"position_age_s": None}, "position_stale", "hold"),
        ({"position_ok": False}, "position_unhealthy", "hold"),
        ({"gnss_fix_type": 0, "gnss_satellites": 0}, "position_unhealthy", "hold"),
        ({"gnss_fix_type": 2}, "position_unhealthy", "hold"),
        ({"gnss_eph_m": 4.5}, "position_unhealthy", "hold"),
        ({"connected": False}, "downlink_lost", "hold"),
        ({"flight_mode": "MANUAL"}, "pilot", "hands_off"),
        ({"flight_mode": "HOLD"}, "pilot", "hands_off"),
        ({"boat_inside_fence": False}, "fence_breach", "hold"),
        ({"stopping": True}, "stopping", "hold"),
        ({"instruments_reason": "current estimate absent"}, "instruments", "fallback"),
        ({"commanding": False, "flight_mode": "OFFBOARD"}, "offboard_not_ours", "hold"),
    ],
)
def test_each_condition_raises_its_action_and_clears(
    changes: dict[str, object], name: str, action: str
) -> None:
    p = FailsafePolicy(FailsafeConfig(clear_s=2.0))
    got, names = _decide(p, 0.0, **changes)
    assert (got, names[0]) == (action, name)
    assert p.last.reason is not None
    assert p.last.reason.startswith(f"{name}: ")
    # Cleared: the action lifts after clear_s (at once for the facts that latch nothing).
    base = {"commanding": False} if name == "offboard_not_ours" else {}
    _later, names = _decide(p, 0.5, **{**base, "flight_mode": "HOLD"} if base else {})
    immediate = name in ("pilot", "stopping", "instruments", "offboard_not_ours")
    assert (name in names) is not immediate
    _, names = _decide(p, 3.0, **({"flight_mode": "HOLD"} if base else {}))
    assert name not in names
    # The latching ones stay listed, acting no more, until the operator resumes.
    latching = name in ("pilot", "position_stale", "position_unhealthy")
    assert [c.name for c in p.last.latched] == ([name] if latching else [])
    p.reset()
    assert p.evaluate(_at(FLYING, 3.1)).conditions == ()


@pytest.mark.parametrize(
    ("changes", "name"),
    [
        ({"position_age_s": 3.0}, "position_stale"),
        ({"position_ok": False}, "position_unhealthy"),
        ({"flight_mode": "MANUAL"}, "pilot"),
        ({"operator_silent_s": 100.0}, "operator_silent"),
    ],
)
def test_a_condition_whose_action_ends_the_commanding_stays_while_its_cause_does(
    changes: dict[str, object], name: str
) -> None:
    # Fails on e5a0e61: these fired only while the loop commanded, so their own action
    # (which ends the commanding) made the state say `continue` while the cause remained.
    p = FailsafePolicy(FailsafeConfig(clear_s=2.0, operator_timeout_s=60.0))
    first, _ = _decide(p, 0.0, **changes)
    assert first != "continue"
    after = {"commanding": False, "flight_mode": "HOLD", **changes}  # the boat holds now
    for t in (0.1, 2.5, 10.0):
        action, names = _decide(p, t, **after)
        assert (action, names[:1]) == (first, [name])


def test_no_gnss_fix_is_unhealthy_at_once_while_px4_still_reports_a_position() -> None:
    # PX4 dead-reckons: the position is fresh and PX4's health still says ok.
    p = FailsafePolicy()
    d = p.evaluate(_at(FLYING, 0.0, gnss_fix_type=1, gnss_satellites=3))
    assert d.action is Action.HOLD
    assert d.reason is not None
    assert "no 3D fix" in d.reason
    assert "dead-reckoning" in d.reason
    eph = FailsafePolicy(FailsafeConfig(max_eph_m=5.0))
    assert eph.evaluate(_at(FLYING, 0.0, gnss_eph_m=4.5)).action is Action.CONTINUE
    assert eph.evaluate(_at(FLYING, 0.1, gnss_eph_m=5.5)).action is Action.HOLD
    # Unknown accuracy (no h_acc) is not judged.
    assert FailsafePolicy().evaluate(_at(FLYING, 0.0, gnss_eph_m=None)).action is Action.CONTINUE


def test_px4_leaving_offboard_without_a_position_is_named_px4s_failsafe_not_a_pilot() -> None:
    d = FailsafePolicy().evaluate(_at(FLYING, 0.0, flight_mode="ALTCTL", gnss_fix_type=0))
    assert d.action is Action.HANDS_OFF
    assert d.primary is not None
    assert d.primary.name == "px4_failsafe"
    assert "PX4's own failsafe" in d.primary.reason
    assert "pilot" not in [c.name for c in d.conditions]
    d = FailsafePolicy().evaluate(_at(FLYING, 0.0, flight_mode="ALTCTL", position_ok=False))
    assert d.primary is not None
    assert d.primary.name == "px4_failsafe"
    # After the daemon's own HOLD, PX4 takes the boat on (SITL: HOLD -> LAND): still named.
    d = FailsafePolicy().evaluate(
        _at(FLYING, 0.0, commanding=False, flight_mode="LAND", gnss_fix_type=0)
    )
    assert d.primary is not None
    assert d.primary.name == "px4_failsafe"
    assert "PX4 is in LAND" in d.primary.reason
    quiet = _at(FLYING, 0.0, commanding=False, flight_mode="HOLD", gnss_fix_type=0)
    assert FailsafePolicy().evaluate(quiet).action is Action.CONTINUE
    d = FailsafePolicy().evaluate(_at(FLYING, 0.0, flight_mode="MANUAL"))
    assert d.reason is not None
    assert d.reason.startswith("pilot: ")
    assert "a pilot has the boat" in d.reason


def test_battery_and_depth_wait_their_delay_and_a_sag_does_not_trigger() -> None:
    cfg = FailsafeConfig(battery_reserve=0.2, battery_delay_s=5.0, min_depth_m=1.5)
    p = FailsafePolicy(cfg)
    assert _decide(p, 0.0, battery=0.1)[0] == "continue"  # a sag under load...
    assert _decide(p, 1.0, battery=0.5)[0] == "continue"  # ...that recovers
    assert _decide(p, 2.0, battery=0.1)[0] == "continue"
    assert _decide(p, 7.5, battery=0.1) == ("rtl", ["battery_low"])
    p2 = FailsafePolicy(cfg)
    assert _decide(p2, 0.0, depth_m=0.8)[0] == "continue"
    assert _decide(p2, 1.2, depth_m=0.8) == ("hold", ["shallow_water"])
    # Unknown or non-finite readings are not a shallow patch.
    assert _decide(FailsafePolicy(cfg), 9.0, depth_m=math.nan)[0] == "continue"


def test_checks_that_are_off_by_config_never_fire() -> None:
    p = FailsafePolicy(FailsafeConfig(battery_reserve=0.0, min_depth_m=0.0))
    assert _decide(p, 0.0, battery=0.01, depth_m=0.1, operator_silent_s=1e6)[0] == "continue"
    assert _decide(p, 100.0, battery=0.01, depth_m=0.1, operator_silent_s=1e6)[0] == "continue"


def test_operator_silence_keeps_station_by_default() -> None:
    p = FailsafePolicy(FailsafeConfig(operator_timeout_s=60.0))
    assert _decide(p, 0.0, operator_silent_s=30.0)[0] == "continue"
    assert _decide(p, 1.0, operator_silent_s=61.0) == ("station_keep", ["operator_silent"])
    # Not commanding: nobody is waiting on the operator.
    q = FailsafePolicy(FailsafeConfig(operator_timeout_s=60.0))
    assert _decide(q, 0.0, operator_silent_s=600.0, commanding=False, flight_mode="HOLD")[0] == (
        "continue"
    )


def test_the_most_severe_action_wins_and_every_condition_is_listed() -> None:
    p = FailsafePolicy(FailsafeConfig(operator_timeout_s=10.0))
    action, names = _decide(
        p, 0.0, operator_silent_s=20.0, boat_inside_fence=False, flight_mode="MANUAL"
    )
    assert action == "hands_off"  # a pilot has the boat: nothing is commanded over them
    assert names == ["pilot", "fence_breach", "operator_silent"]
    action, names = _decide(p, 0.1, operator_silent_s=20.0, boat_inside_fence=False)
    assert action == "hold"
    assert names[0] == "fence_breach"


def test_a_flickering_input_does_not_chatter() -> None:
    p = FailsafePolicy(FailsafeConfig(clear_s=2.0))
    # Stale every other tick at 10 Hz.
    actions = [_decide(p, 0.1 * k, position_age_s=3.0 if k % 2 else 0.1)[0] for k in range(1, 41)]
    assert set(actions) == {"hold"}


def test_reset_forgets_the_timers() -> None:
    p = FailsafePolicy(FailsafeConfig(clear_s=5.0))
    _decide(p, 0.0, boat_inside_fence=False)
    assert _decide(p, 1.0)[0] == "hold"
    p.reset()
    assert _decide(p, 1.1)[0] == "continue"


def test_the_condition_carries_its_age_for_the_state() -> None:
    p = FailsafePolicy()
    p.evaluate(_at(FLYING, 10.0, boat_inside_fence=False))
    d = p.evaluate(_at(FLYING, 12.5, boat_inside_fence=False))
    assert d.as_dict(now=12.5)["conditions"][0]["for_s"] == pytest.approx(2.5)


def test_engaging_suppresses_the_mode_rules() -> None:
    p = FailsafePolicy()
    assert _decide(p, 0.0, engaging=True, flight_mode="HOLD")[0] == "continue"
    assert _decide(p, 0.1, engaging=True, commanding=False)[0] == "continue"


def test_actions_and_limits_are_validated_in_the_config() -> None:
    with pytest.raises(ConfigError, match=r"failsafe\.fence_action"):
        load_settings(None, failsafe={"fence_action": "panic"})
    with pytest.raises(ConfigError, match=r"failsafe\.battery_reserve"):
        load_settings(None, failsafe={"battery_reserve": 1.5})
    with pytest.raises(ConfigError, match=r"failsafe\.max_position_age_s"):
        load_settings(None, failsafe={"max_position_age_s": 0})
    s = load_settings(None, failsafe={"depth_action": "rtl", "min_depth_m": 1.0})
    assert Action.of(s.failsafe.depth_action) is Action.RTL


def test_px4_leaving_offboard_for_hold_at_the_fence_is_named_its_geofence_not_a_pilot() -> None:
    # PX4's geofence acts before the edge (GF_PREDICT) with its GF_ACTION (HOLD here).
    for edge in (2.5, -1.0):
        d = FailsafePolicy().evaluate(_at(FLYING, 0.0, flight_mode="HOLD", fence_edge_m=edge))
        assert d.action is Action.HANDS_OFF
        assert d.primary is not None
        assert d.primary.name == "px4_failsafe"
        assert "PX4's geofence" in d.primary.reason
        assert "pilot" not in [c.name for c in d.conditions]
    # Far from the edge a HOLD is PX4's failsafe or a pilot, as before; so is a pilot's
    # MANUAL at the edge (a person took the boat).
    far = FailsafePolicy().evaluate(_at(FLYING, 0.0, flight_mode="HOLD", fence_edge_m=40.0))
    assert far.primary is not None
    assert far.primary.name == "pilot"
    hand = FailsafePolicy().evaluate(_at(FLYING, 0.0, flight_mode="MANUAL", fence_edge_m=1.0))
    assert hand.primary is not None
    assert hand.primary.name == "pilot"

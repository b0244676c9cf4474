"""The telemetry and state payloads, byte for byte, from one full flight snapshot (the wire
contract of docs/interfaces.md: a refactor of the state's shape must not move a byte)."""

from __future__ import annotations

import json
from dataclasses import fields
from typing import Any, cast

from companiond.boat.daemon import FlightAdapter
from companiond.boat.flight import Flight
from companiond.boat.recorder import RecorderStats
from companiond.boat.snapshot import FlightSnapshot
from companiond.config import Settings
from companiond.control.failsafe import Action, Condition, Decision
from companiond.control.forces import ForceEstimate
from companiond.control.status import KeepInfo, LoopStatus
from companiond.control.steering import SetpointInfo
from companiond.control.tuning import Tuning
from companiond.sensors.counting import PortCounters
from companiond.state import VehicleState

VEHICLE = VehicleState(
    t=100.0,
    lat=34.05,
    lon=-81.21,
    v_north_m_s=1.5,
    v_east_m_s=-0.5,
    heading_rad=0.3,
    flight_mode="OFFBOARD",
    armed=True,
    battery_remaining=0.75,
    position_t=0.0,  # no receipt time: `t` is the snapshot's
)
FORCE = ForceEstimate(
    t=100.0,
    wind_n=-3.0,
    wind_e=4.0,
    current_n=0.2,
    current_e=0.1,
    wind_valid=True,
    current_valid=True,
    current_partial=False,
    wind_sigma_m_s=0.25,
    current_sigma_m_s=float("nan"),  # not finite: null on the wire
    reason=None,
)
STATUS = LoopStatus(
    mode_requested="predictive",
    mode_active="reactive",
    fallback_reason="no force map",
    note="wind absent",
    mission_id="m-7",
    mission_state="running",
    interrupted=None,
    leg=2,
    xte_m=-1.25,
    setpoint=SetpointInfo(n=10.0, e=20.0, lat=34.0501, lon=-81.2098, speed_m_s=2.5),
    drift=(0.5, -0.25),
    offset_m=0.75,
    slip_m=0.1,
    model="default",
    stats=None,
    failsafe=Decision(
        Action.STATION_KEEP,
        (Condition("gnss", Action.STATION_KEEP, "fix lost", since=90.0),),
    ),
    keeping=KeepInfo(34.05, -81.21, "gnss", error_m=2.5, remaining_s=12.0),
    holding="HOLD: keep over",
    held_at=(34.0499, -81.2101),
    drift_since_hold_m=3.6,
    drift_alarm=True,
    shadow_setpoint=SetpointInfo(n=1.0, e=2.0, lat=34.06, lon=-81.22, speed_m_s=2.0),
)
EFFECT = {
    "name": "adaptive",
    "adaptive": {"in_use": True, "parameters": {"k_wind": 0.0312, "k_current": 0.987}},
    "wheel_scale": {"paddle": {"in_use": False, "factor": 1.034}},
}
SENSORS = {
    "weathershield": PortCounters(
        lines=120,
        parsed=100,
        bad_checksum=3,
        unknown_sentence=7,
        overlong=1,
        non_ascii=2,
        malformed=4,
        no_data=3,
        connected=True,
        unknown_types=("GGA", "XDR"),
    )
}
RECORDER = RecorderStats(
    path="/tmp/x.jsonl", files=1, records=10, bytes=2000, dropped=0, buffered=2,
    error="disk full", last_flush_mono=99.0,
)  # fmt: skip
TUNING = Tuning(
    decel_m_s2=1.0,
    brake_margin_m=0.5,
    turn_radius_m=4.0,
    turn_lag_s=0.6,
    sources={"decel_m_s2": "vehicle RO_DECEL_LIM", "turn_radius_m": "config"},
    mismatches=("RO_MAX_THR_SPEED differs",),
)
MISSION = {"waypoints": [[34.05, -81.21], [34.06, -81.21], [34.06, -81.2]], "n_legs": 2,
           "speed_m_s": 2.5}  # fmt: skip
RESUMABLE = {"mission_id": "m-6", "state": "paused"}
AUTOPILOT_MESSAGE = {"t": 1_700_000_000.2, "severity": "critical", "text": "Geofence violation",
                     "repeats": 3}  # fmt: skip


def snapshot() -> FlightSnapshot:
    """A snapshot with every part filled in."""
    return FlightSnapshot(
        t=1_700_000_000.5,
        vehicle=VEHICLE,
        connected=True,
        watchdog_tripped=False,
        status=STATUS,
        mission=MISSION,
        force=FORCE,
        effect_model=EFFECT,
        sensors=SENSORS,
        sensor_status={"weathershield": "ok"},
        recorder=RECORDER,
        resumable=RESUMABLE,
        tuning=TUNING,
        autopilot_messages=(AUTOPILOT_MESSAGE,),
    )


class _Flight:
    """Just what FlightAdapter reads of a Flight: its snapshot."""

    def __init__(self, snap: FlightSnapshot) -> None:
        self.snap = snap
        self.taken = 0

    def snapshot(self, *, loop_stats: bool = True) -> FlightSnapshot:
        self.taken += 1
        return self.snap


def _adapter() -> FlightAdapter:
    adapter = FlightAdapter(Settings())
    adapter.flight = cast(Flight, _Flight(snapshot()))
    adapter.status_text = "flying"
    adapter._mission_commands["m-7"] = "cmd-1"
    return adapter


TELEMETRY: dict[str, Any] = {
    "t": 1700000000.5,
    "lat": 34.05,
    "lon": -81.21,
    "heading_deg": 17.188733853924695,
    "sog_m_s": 1.5811388300841898,
    "cog_deg": 341.565051177078,
    "armed": True,
    "flight_mode": "OFFBOARD",
    "connected": True,
    "control_mode": "reactive",
    "control_mode_requested": "predictive",
    "wind": {"speed_m_s": 5.0, "from_deg": 306.86989764584405, "sigma_m_s": 0.25},
    "current": {"speed_m_s": 0.223606797749979, "to_deg": 26.56505117707799, "sigma_m_s": None},
    "setpoint": {"lat": 34.0501, "lon": -81.2098},
    "leg": 2,
    "xte_m": -1.25,
    "mission_state": "running",
    "battery_pct": 75.0,
    "failsafe": "station_keep",
    "failsafe_reason": "gnss: fix lost",
    "drift_since_hold_m": 3.6,
    "sensors": {
        "weathershield": {
            "lines": 120,
            "parsed": 100,
            "no_data": 3,
            "unknown_sentence": 7,
            "bad_checksum": 3,
            "malformed": 4,
            "overlong": 1,
            "non_ascii": 2,
        }
    },
    "effect_model": EFFECT,
}

STATE: dict[str, Any] = {
    "control": {"active": "reactive", "fallback_reason": "no force map", "requested": "predictive"},
    "failsafe": {
        "action": "station_keep",
        "conditions": [{"action": "station_keep", "name": "gnss", "reason": "fix lost"}],
        "drift_alarm": True,
        "drift_since_hold_m": 4,
        "held_at": [34.0499, -81.2101],
        "holding": "HOLD: keep over",
        "keeping": {"lat": 34.05, "lon": -81.21, "reason": "gnss"},
        "reason": "gnss: fix lost",
    },
    "health": {
        "armed": True,
        "autopilot_messages": [AUTOPILOT_MESSAGE],
        "autopilot_tuning": {
            # The figures themselves too: the fleet supervisor predicts each boat's stop.
            "brake_margin_m": 0.5,
            "decel_m_s2": 1.0,
            "mismatches": ["RO_MAX_THR_SPEED differs"],
            "sources": {"decel_m_s2": "vehicle RO_DECEL_LIM", "turn_radius_m": "config"},
            "turn_radius_m": 4.0,
        },
        "effect_adaptive": {"in_use": True, "parameters": {"k_current": 0.99, "k_wind": 0.03}},
        "effect_model": "adaptive",
        "flight_mode": "OFFBOARD",
        "recorder_error": "disk full",
        "sensor_unknown_types": {"weathershield": ["GGA", "XDR"]},
        "sensors": {"weathershield": "ok"},
        "status": "flying",
        "vehicle_connected": True,
        "version": "VERSION",
        "watchdog_tripped": False,
        "wheel_scale": {"paddle": {"factor": 1.03, "in_use": False}},
    },
    "mission": {
        "command_id": "cmd-1",
        "id": "m-7",
        "interrupted": None,
        "leg": 2,
        "legs": 2,
        "resumable": RESUMABLE,
        "speed_m_s": 2.5,
        "state": "running",
        "waypoints": 3,
    },
}


def test_telemetry_payload_is_pinned_key_for_key_and_in_order() -> None:
    telemetry = _adapter().telemetry()
    assert telemetry is not None
    payload = telemetry.to_json()
    assert payload == json.dumps(TELEMETRY, separators=(",", ":")).encode()


def test_state_payload_is_pinned_byte_for_byte() -> None:
    state = json.loads(_adapter().state().to_json())
    assert state["health"].pop("version")
    state["health"]["version"] = "VERSION"
    assert json.dumps(state, sort_keys=True) == json.dumps(STATE, sort_keys=True)
    assert _adapter().state().to_json() == _adapter().state().to_json()  # sorted, stable


def test_the_snapshots_dict_carries_the_telemetry_contracts_top_level_keys() -> None:
    d = snapshot().as_dict()
    for key in ("t", "lat", "lon", "heading_deg", "sog_m_s", "cog_deg", "armed", "flight_mode"):
        assert d[key] == TELEMETRY[key]
    assert d["control_mode"] == "reactive"
    assert d["wind"]["from_deg"] == TELEMETRY["wind"]["from_deg"]
    assert d["setpoint"] == {"lat": 34.0501, "lon": -81.2098, "speed_m_s": 2.5}
    assert d["failsafe"]["keeping"]["error_m"] == 2.5  # the dict keeps what the state rounds
    assert d["shadow_setpoint"] == {"lat": 34.06, "lon": -81.22}
    assert d["autopilot_tuning"] == TUNING.as_dict()


def test_one_snapshot_serves_a_ticks_telemetry_and_state_and_a_command_takes_a_new_one() -> None:
    adapter = _adapter()
    flight = cast(_Flight, adapter.flight)
    assert adapter.telemetry() is not None
    adapter.state()
    assert flight.taken == 1  # built once, serialised twice
    assert adapter.telemetry() is not None
    assert flight.taken == 2  # each telemetry tick takes the state afresh
    adapter.invalidate()  # a command or an event
    adapter.state()
    assert flight.taken == 3


def test_the_snapshot_composes_the_loops_status_rather_than_copying_it() -> None:
    snap = snapshot()
    assert snap.status is STATUS
    assert not {f.name for f in fields(FlightSnapshot)} & {f.name for f in fields(LoopStatus)}

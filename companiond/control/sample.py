"""The recorder's sample of one tick (the format is `companiond.samplelog`'s)."""

from __future__ import annotations

import logging
from typing import Any

from companiond.control.commanding import Commanding
from companiond.control.failsafe import Action, Decision
from companiond.control.lifecycle import Where
from companiond.control.ports import Events, ReadingSource
from companiond.control.reactive import ReactiveCorrector
from companiond.control.steering import SetpointInfo
from companiond.state import VehicleState


def begin(
    t_unix: float, mono: float, snap: VehicleState | None, readings: ReadingSource | None
) -> dict[str, Any]:
    """The sample's time, vehicle and instrument fields, taken at the tick's start."""
    sample: dict[str, Any] = {"t": t_unix, "mono": mono}
    _vehicle_fields(sample, snap, mono)
    if readings is not None:
        _reading_fields(sample, readings, mono)
    return sample


def complete(
    sample: dict[str, Any],
    *,
    cmd: Commanding,
    where: Where | None,
    control_mode: str | None,
    force: dict[str, Any] | None,
    setpoint: SetpointInfo | None,
    shadow_sp: SetpointInfo | None,
    decision: Decision,
) -> None:
    """Add what the tick did: position on the mission, setpoints, keeping, failsafe."""
    if where is not None:
        o = where.origin
        sample.update(n=where.pos[0], e=where.pos[1], origin=[o.lat, o.lon])
    f = cmd.flying
    fl = f or cmd.last_flown
    sample["control_mode"] = control_mode if f is not None else None
    sample["force"] = force
    sample["setpoint"] = setpoint.as_dict() if setpoint is not None else None
    if shadow_sp is not None:
        sample["shadow_setpoint"] = shadow_sp.as_dict()
    if cmd.keep is not None:
        lat, lon = cmd.keep.point
        sample["keep"] = {"lat": lat, "lon": lon, "settled": cmd.keep.keeper.settled}
    if decision.action is not Action.CONTINUE:
        sample["failsafe"] = {"action": decision.action.slug, "reason": decision.reason}
    if cmd.drift_m is not None:
        sample["drift_since_hold_m"] = cmd.drift_m
    if where is not None and fl is not None:
        p = where.progress
        sample.update(leg=p.leg, leg_a=list(p.a), leg_b=list(p.b), xte_m=p.xte_m)
    else:
        sample.update(leg=None, leg_a=None, leg_b=None, xte_m=None)
    sample["mission"] = fl.mission_id if fl is not None else None
    sample["mission_state"] = str(fl.mission.state) if fl is not None else None


def force_dict(reactive: ReactiveCorrector | None, events: Events) -> dict[str, Any] | None:
    """The live force estimate, JSON-ready; None without one."""
    if reactive is None:
        return None
    try:
        return reactive.estimate().as_dict()
    except Exception:
        events.log_every("force", "force estimate unavailable", logging.ERROR)
        return None


def _vehicle_fields(sample: dict[str, Any], snap: VehicleState | None, mono: float) -> None:
    if snap is None:
        sample.update(
            lat=None,
            lon=None,
            n=None,
            e=None,
            origin=None,
            vn=None,
            ve=None,
            heading_rad=None,
            flight_mode=None,
            armed=None,
            connected=False,
        )
        return
    sample.update(
        lat=snap.lat,
        lon=snap.lon,
        n=None,
        e=None,
        origin=None,
        vn=snap.v_north_m_s,
        ve=snap.v_east_m_s,
        heading_rad=snap.heading_rad,
        flight_mode=snap.flight_mode,
        armed=snap.armed,
        connected=snap.connected,
        position_age_s=(mono - snap.position_t) if snap.position_t else None,
        battery=snap.battery_remaining,
    )


def _reading_fields(sample: dict[str, Any], src: ReadingSource, mono: float) -> None:
    w = src.latest_wind(mono)
    sample["wind_app"] = (
        None
        if w is None
        else {
            "angle_rad": w.angle_rad,
            "speed_m_s": w.speed_m_s,
            "reference": w.reference,
            "port": w.port,
            "age_s": mono - w.t,
        }
    )
    d = src.latest_depth(mono)
    sample["depth_m"] = None if d is None else d.depth_m
    # The latest reading, and the latest VBW: a VHW sent after each VBW would hide it.
    for key, ws in (
        ("water", src.latest_water(mono)),
        ("water_vbw", src.latest_water(mono, "VBW")),
    ):
        sample[key] = (
            None
            if ws is None
            else {
                "longitudinal_m_s": ws.longitudinal_m_s,
                "transverse_m_s": ws.transverse_m_s,
                "sentence": ws.sentence,
                "port": ws.port,
                "age_s": mono - ws.t,
            }
        )

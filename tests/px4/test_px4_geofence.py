"""A plan's geofence on real PX4 SITL (PX4 main, SIH Ackermann rover): PX4 accepts the
polygons and circles the daemon uploads, gives them back, and what it does at a breach; and
once PX4 (its geofence, or a pilot's RTL) has the boat, it stays out of OFFBOARD while the
daemon is hands-off, as PX4's own ulog shows (`tests/px4/ulog_modes.py`).

Opt-in (`COMPANIOND_PX4_SITL`, see conftest.py); figures are printed (`pytest -s`) and
docs/failsafe.md has the last run's.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from mavsdk.asyncio.plugins.geofence import FenceType, GeofenceAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

from companiond.boat.flight import Flight
from companiond.fence import Zone
from companiond.vehicle import VehicleError
from tests.px4.conftest import Px4
from tests.px4.test_px4_sitl import ORIGIN, _here, _settings, _start
from tests.px4.ulog_modes import hands_off

pytestmark = [pytest.mark.px4_sitl, pytest.mark.timeout(300)]

# How long MAVSDK streams the last setpoint after PX4 left OFFBOARD (SITL: 0.8 s).
MAVSDK_TAIL_S = 2.0


def _square(n0: float, e0: float, half_m: float) -> tuple[tuple[float, float], ...]:
    pts = ((-half_m, -half_m), (-half_m, half_m), (half_m, half_m), (half_m, -half_m))
    return tuple(ORIGIN.to_geodetic(n0 + n, e0 + e) for n, e in pts)


async def test_px4_takes_the_plans_zones_and_acts_at_a_breach(px4: Px4, tmp_path: Path) -> None:
    async with Flight(_settings(tmp_path)) as flight:
        await flight.vehicle.wait_healthy(30.0)
        n0, e0 = _here(flight)
        system = flight.vehicle._system
        params = ParamAsync(system)
        gf_action = await params.get_param_int("GF_ACTION")
        zones = [
            Zone(True, polygon=_square(n0, e0 + 100.0, 150.0)),
            Zone(False, center=ORIGIN.to_geodetic(n0 + 20.0, e0 + 100.0), radius_m=5.0),
        ]
        wps = [ORIGIN.to_geodetic(n0, e0 + e) for e in (0.0, 200.0)]
        deadline = time.monotonic() + 40.0
        while True:
            try:  # PX4 refuses to arm until its estimator has settled
                await flight.start_mission(flight.build_mission(wps, speed_m_s=2.0), zones=zones)
                break
            except Exception as exc:
                if time.monotonic() > deadline:
                    raise
                print(f"start refused ({exc}); retrying")
                await asyncio.sleep(2.0)
        fence = GeofenceAsync(system)
        back = None
        for _ in range(20):  # the upload runs beside the start
            back = await fence.download_geofence()
            if back.polygons and back.circles:
                break
            await asyncio.sleep(0.5)
        assert back is not None
        assert [(len(p.points), p.fence_type) for p in back.polygons] == [(4, FenceType.INCLUSION)]
        assert [c.fence_type for c in back.circles] == [FenceType.EXCLUSION]
        assert abs(back.circles[0].radius - 5.0) < 0.01
        await asyncio.sleep(3.0)
        assert flight.vehicle.flight_mode == "OFFBOARD"  # the boat inside: nothing happens
        # A breach, behind the daemon's back: PX4 alone gets a fence the boat is about to
        # leave (a 12 m square around it, the boat heading east at 2 m/s).
        texts: list[str] = []

        async def collect() -> None:
            async for t in TelemetryAsync(system).subscribe_status_text():
                texts.append(str(t.text))  # noqa: PERF401 (it never ends)

        reader = asyncio.create_task(collect())
        n1, e1 = _here(flight)
        t0 = time.monotonic()
        await flight.vehicle.upload_geofence((), [Zone(True, polygon=_square(n1, e1, 6.0))])
        watch = await _watch_hands_off(flight, t0)
        reader.cancel()
        snap = flight.snapshot()
        _, e2 = _here(flight)
        await fence.clear_geofence()
    fence_texts = [t for t in texts if "fence" in t.lower()]
    # The daemon's own: PX4's text reaches the state's health.autopilot_messages.
    ours = [m for m in snap.autopilot_messages if "fence" in m["text"].lower()]
    print(f"PX4 SITL: the daemon's autopilot_messages: {list(snap.autopilot_messages)}")
    print(
        f"PX4 SITL: GF_ACTION={gf_action}; fence of 1 polygon + 1 circle accepted and given "
        f"back; breach of a 12 m square: modes {watch.modes}, "
        f"texts {fence_texts}, boat {e2 - e1:.1f} m east of where the fence was set, "
        f"daemon: {snap.status.mission_state} ({snap.status.interrupted})"
    )
    assert fence_texts, texts
    assert ours, snap.autopilot_messages
    assert any(m not in ("OFFBOARD", None) for _, m, _ in watch.modes), watch.modes  # PX4 acted
    _assert_stays_out(px4, watch)


async def test_after_a_pilots_rtl_the_boat_stays_out_of_offboard(px4: Px4, tmp_path: Path) -> None:
    """A pilot (PX4's own shell here: `commander mode auto:rtl`) sends the boat home mid-leg:
    the daemon lets go, sends nothing that takes it back, and PX4 flies RTL to its end."""
    async with Flight(_settings(tmp_path)) as flight:
        await _start(flight, [(0.0, 0.0), (0.0, 200.0)], 2.0)
        await asyncio.sleep(5.0)
        assert flight.vehicle.flight_mode == "OFFBOARD"
        t0 = time.monotonic()
        said = px4.shell("commander", "mode", "auto:rtl")
        watch = await _watch_hands_off(flight, t0)
        snap = flight.snapshot()
    print(
        f"PX4 SITL: a pilot's RTL ({said.strip()!r}): modes {watch.modes}; daemon: "
        f"{snap.status.mission_state} ({snap.status.interrupted}); stray setpoint {watch.stray}"
    )
    assert snap.status.mission_state == "paused", snap.status
    assert "pilot" in (snap.status.interrupted or ""), snap.status
    _assert_stays_out(px4, watch)


@dataclass
class _Watch:
    """What the daemon saw from a moment on: (s, mode, armed) and a stray setpoint's fate."""

    modes: list[tuple[float, str | None, bool]]
    stray: str | None


async def _watch_hands_off(flight: Flight, t0: float, limit_s: float = 75.0) -> _Watch:
    """Watch PX4's modes from `t0` until its RTL has ended (PX4 lands the rover at home and
    disarms it) and 4 s more. Once PX4 flies RTL with the daemon hands-off, one stray
    setpoint is tried (a late tick, a station keeping that should not be running): the
    vehicle must refuse it, as a stream would let PX4 slip back into OFFBOARD."""
    modes: list[tuple[float, str | None, bool]] = []
    stray: str | None = None
    seen_rtl = False
    disarmed_at: float | None = None
    while (now := time.monotonic()) - t0 < limit_s:
        mode = flight.vehicle.flight_mode
        s = flight.vehicle.snapshot()
        armed = bool(s is not None and s.armed)
        if not modes or modes[-1][1:] != (mode, armed):
            modes.append((round(now - t0, 2), mode, armed))
        seen_rtl = seen_rtl or mode == "RTL"
        if mode == "RTL" and stray is None and s is not None:
            try:
                await flight.vehicle.send_velocity(0.5, 0.0, toward=(s.lat, s.lon))
            except VehicleError as exc:
                stray = f"refused: {exc}"
            else:
                stray = "sent"
        if seen_rtl and not armed and disarmed_at is None:
            disarmed_at = now
        if disarmed_at is not None and now - disarmed_at > 4.0:
            break
        await asyncio.sleep(0.1)
    return _Watch(modes, stray)


def _assert_stays_out(px4: Px4, watch: _Watch) -> None:
    """After PX4 (its failsafe or a pilot) took the boat, it stays out of OFFBOARD while the
    daemon is hands-off: PX4's own ulog says what it flew and what it was sent."""
    assert any(m == "RTL" for _, m, _ in watch.modes), watch.modes
    assert watch.stray is not None, watch.modes
    assert watch.stray.startswith("refused"), watch.stray
    px4.stop()
    h = hands_off(str(px4.ulog()))
    assert h.left_t is not None
    rel = [(round(t - h.left_t, 2), m, a) for t, m, a in h.modes]
    cmds = [(round(c[0] - h.left_t, 2), *c[1:]) for c in h.commands]
    print(
        f"PX4 SITL ulog after PX4 took the boat: modes {rel}; the daemon's commands {cmds}; "
        f"offboard setpoints {len(h.setpoints)}, the last "
        f"{(h.setpoints[-1] - h.left_t) if h.setpoints else 0.0:+.2f} s; "
        f"disarmed OFFBOARD (PX4's own, back to the intended mode) {h.disarmed_offboard}"
    )
    assert not h.offboard_asked(), cmds  # the daemon never asked for OFFBOARD (or to arm)
    assert h.armed_offboard_s == 0.0, rel  # and PX4 was never armed in OFFBOARD again
    # MAVSDK streams the last setpoint on by itself until its heartbeat shows the mode
    # (measured +0.8 s); nothing after that (the stray one was refused).
    assert not [t for t in h.setpoints if t > h.left_t + MAVSDK_TAIL_S], h.setpoints
    # PX4 shows its intended mode, OFFBOARD, once its RTL disarms the rover; the daemon
    # puts it in HOLD (`offboard_not_ours`), so a later arming is not in OFFBOARD.
    assert all(b - a < 2.0 for a, b in h.disarmed_offboard), h.disarmed_offboard
    assert rel[-1][1] != "OFFBOARD", rel

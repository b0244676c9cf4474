"""A plan's geofence on real PX4 SITL (PX4 main, SIH Ackermann rover): PX4 accepts the
polygons and circles the daemon uploads, gives them back, and what it does at a breach.

Opt-in (`COMPANIOND_PX4_SITL`, see conftest.py); figures are printed (`pytest -s`) and
docs/failsafe.md has the last run's.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import pytest
from mavsdk.asyncio.plugins.geofence import FenceType, GeofenceAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

from companiond.boat.flight import Flight
from companiond.fence import Zone
from tests.px4.conftest import Px4
from tests.px4.test_px4_sitl import ORIGIN, _here, _settings

pytestmark = [pytest.mark.px4_sitl, pytest.mark.timeout(300)]


def _square(n0: float, e0: float, half_m: float) -> tuple[tuple[float, float], ...]:
    pts = ((-half_m, -half_m), (-half_m, half_m), (half_m, half_m), (half_m, -half_m))
    return tuple(ORIGIN.to_geodetic(n0 + n, e0 + e) for n, e in pts)


async def test_px4_takes_the_plans_zones_and_acts_at_a_breach(px4: Px4, tmp_path: Path) -> None:
    del px4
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
        modes: list[tuple[float, str | None]] = []
        while time.monotonic() - t0 < 15.0:
            mode = flight.vehicle.flight_mode
            if not modes or modes[-1][1] != mode:
                modes.append((time.monotonic() - t0, mode))
            await asyncio.sleep(0.1)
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
        f"back; breach of a 12 m square: modes {[(round(t, 2), m) for t, m in modes]}, "
        f"texts {fence_texts}, boat {e2 - e1:.1f} m east of where the fence was set, "
        f"daemon: {snap.status.mission_state} ({snap.status.interrupted})"
    )
    assert fence_texts, texts
    assert ours, snap.autopilot_messages
    assert any(m not in ("OFFBOARD", None) for _, m in modes), modes  # PX4 acted on it

"""`companiond fly`: one mission flown from a waypoint file, the boat left in HOLD."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Sequence
from typing import Any

from companiond.boat.flight import Flight
from companiond.config import ControlMode, Settings
from companiond.control.mission import MissionError, MissionState
from companiond.control.xte import Evaluation
from companiond.vehicle import VehicleError

log = logging.getLogger("companiond.boat.flight")


def read_waypoints(path: str | Any) -> tuple[list[tuple[float, float]], float | None]:
    """Waypoints (and an optional speed) from JSON: a list of [lat, lon] or {lat, lon}, or
    ``{"waypoints": [...], "speed_m_s": 3.0}``. Raises MissionError("invalid_waypoints")."""
    import json
    from pathlib import Path

    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise MissionError("invalid_waypoints", f"{path}: {exc.strerror or exc}") from exc
    except json.JSONDecodeError as exc:
        raise MissionError("invalid_waypoints", f"{path}: not valid JSON: {exc}") from exc
    speed = None
    if isinstance(doc, dict):
        speed = doc.get("speed_m_s")
        doc = doc.get("waypoints")
        if speed is not None and (isinstance(speed, bool) or not isinstance(speed, int | float)):
            raise MissionError("invalid_speed", f"{path}: speed_m_s must be a number")
    if not isinstance(doc, list):
        raise MissionError("invalid_waypoints", f"{path}: expected a list of waypoints")
    out: list[tuple[float, float]] = []
    for i, item in enumerate(doc):
        is_obj = isinstance(item, dict) and {"lat", "lon"} <= set(item)
        w = [item["lat"], item["lon"]] if is_obj else item
        if not (
            isinstance(w, list | tuple)
            and len(w) == 2
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in w)
        ):
            raise MissionError(
                "invalid_waypoints", f"{path}: waypoint {i} is not [lat, lon] or {{lat, lon}}"
            )
        out.append((float(w[0]), float(w[1])))
    return out, None if speed is None else float(speed)


# How long `fly` waits for a current estimate before a reactive mission starts anyway.
ESTIMATE_WAIT_S = 15.0


async def _wait_for_estimate(flight: Flight, timeout_s: float) -> None:
    """Give the instruments a moment, so a reactive mission does not start on `off`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        force = flight.reactive.estimate()
        if force.current_valid and not force.current_partial:
            return
        await asyncio.sleep(0.2)
    log.warning(
        "no current estimate after %.0f s (%s): starting; the loop flies `off` until there is",
        timeout_s,
        flight.reactive.estimate().reason,
    )


async def fly(
    settings: Settings,
    waypoints: Sequence[tuple[float, float]],
    *,
    speed_m_s: float | None = None,
    control_mode: ControlMode | None = None,
    timeout_s: float | None = None,
    skip_m: float = 0.0,
) -> tuple[MissionState | None, Evaluation | None]:
    """Fly one mission and leave the boat in HOLD; return its end state and figures."""
    async with Flight(settings) as flight:
        mission = flight.build_mission(waypoints, speed_m_s=speed_m_s)
        mode = control_mode or settings.control.mode
        if mode != "off" and settings.sensors:
            await _wait_for_estimate(flight, ESTIMATE_WAIT_S)
        await flight.start_mission(mission, control_mode)
        try:
            state = await flight.wait_mission_end(or_interrupted=True, timeout_s=timeout_s)
        except TimeoutError:
            log.error("mission not finished after %.0f s: aborting", timeout_s or 0.0)  # noqa: TRY400
            await flight.abort()
            state = MissionState.ABORTED
        if state is MissionState.PAUSED:
            log.error("mission interrupted: %s", flight.snapshot().status.interrupted)
        if state is not MissionState.DONE and not mission.finished:
            await flight.abort()
        report = flight.mission_report(skip_m=skip_m)
    return state, report


def run_fly_command(
    config: Any,
    waypoints_path: Any,
    *,
    mode: ControlMode | None = None,
    speed_m_s: float | None = None,
    timeout_s: float | None = None,
    skip_m: float = 0.0,
) -> int:
    """`companiond fly`: 0 when the mission completed, 1 when it did not, 2 on bad input."""
    import sys

    from companiond.config import ConfigError, load_settings

    try:
        settings = load_settings(config)
        wps, file_speed = read_waypoints(waypoints_path)
    except (ConfigError, MissionError) as exc:
        print(f"fly: {exc}", file=sys.stderr)
        return 2
    try:
        state, report = asyncio.run(
            fly(
                settings,
                wps,
                speed_m_s=speed_m_s if speed_m_s is not None else file_speed,
                control_mode=mode,
                timeout_s=timeout_s,
                skip_m=skip_m,
            )
        )
    except MissionError as exc:
        print(f"fly: mission refused: {exc.message} ({exc.code})", file=sys.stderr)
        return 2
    except VehicleError as exc:
        print(f"fly: {exc}", file=sys.stderr)
        return 1
    print(f"mission {state}")
    if report is not None and report.overall.samples:
        print(report.table())
    return 0 if state is MissionState.DONE else 1

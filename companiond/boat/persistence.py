"""The mission kept on disk: what is saved on each change, and a saved mission rebuilt."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

from companiond.boat.missionstate import StoreWriter
from companiond.control.mission import Mission


def persist(
    store: StoreWriter,
    mission: Mission | None,
    mission_id: str | None,
    *,
    control: str,
    interrupted: str | None,
) -> None:
    """Keep the mission's state and leg on disk (or forget it once it ended), off this thread."""
    if mission is None or mission_id is None:
        return
    if mission.finished:
        store.clear()
        return
    store.save(
        {
            "id": mission_id,
            "state": str(mission.state),
            "leg": mission.active_leg if mission.active_leg is not None else 0,
            "waypoints": [[w.lat, w.lon] for w in mission.waypoints],
            "speed_m_s": mission.speed_m_s,
            "control": control,
            "interrupted": interrupted,
            "t": time.time(),
        }
    )


BuildMission = Callable[..., Mission]


def rebuild(rec: dict[str, Any], build: BuildMission) -> Mission:
    """The mission a previous run left, rebuilt with `build`, on its leg, paused."""
    waypoints: Sequence[tuple[float, float]] = [tuple(w) for w in rec["waypoints"]]
    mission = build(waypoints, speed_m_s=rec["speed_m_s"])
    mission.start()
    for _ in range(int(rec["leg"])):
        mission.advance_leg()
    mission.pause()
    return mission

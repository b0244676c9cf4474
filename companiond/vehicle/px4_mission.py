"""A survey as a PX4 mission (MISSION mode): the autopilot-alone baseline and shadow mode."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Final

# MAVLink numbers of the raw mission items.
MAV_FRAME_MISSION: Final = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: Final = 6
MAV_CMD_NAV_WAYPOINT: Final = 16
MAV_CMD_DO_CHANGE_SPEED: Final = 178
SPEED_TYPE_GROUND: Final = 1


def mission_items(
    waypoints: Sequence[tuple[float, float]], speed_m_s: float, acceptance_radius_m: float
) -> list[Any]:
    """MAVSDK MissionRaw items: the speed first (DO_CHANGE_SPEED), then one NAV_WAYPOINT each."""
    from mavsdk.asyncio.plugins.mission_raw import MissionItem

    items = [
        MissionItem(
            seq=0,
            frame=MAV_FRAME_MISSION,
            command=MAV_CMD_DO_CHANGE_SPEED,
            current=1,
            autocontinue=1,
            param1=float(SPEED_TYPE_GROUND),
            param2=float(speed_m_s),
            param3=-1.0,
        )
    ]
    items += [
        MissionItem(
            seq=i,
            frame=MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            command=MAV_CMD_NAV_WAYPOINT,
            autocontinue=1,
            param2=float(acceptance_radius_m),
            param4=math.nan,  # yaw: PX4 chooses
            x=round(lat * 1e7),
            y=round(lon * 1e7),
        )
        for i, (lat, lon) in enumerate(waypoints, start=1)
    ]
    return items

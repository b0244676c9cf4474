"""The autopilot's geofence, as PX4 keeps it: MAVLink fence items turned into shapes.

Items are MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION/EXCLUSION (5001/5002, param1 = the
polygon's vertex count, repeated on every vertex) and FENCE_CIRCLE_INCLUSION/EXCLUSION
(5003/5004, param1 = radius in metres). As in PX4, a position is inside when it is inside
at least one inclusion (if there are any) and outside every exclusion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from shapely import Point, Polygon, prepared

from companiond import geo
from companiond.sim.autopilot import MissionItem

POLYGON_INCLUSION = 5001
POLYGON_EXCLUSION = 5002
CIRCLE_INCLUSION = 5003
CIRCLE_EXCLUSION = 5004
FENCE_COMMANDS = frozenset(
    {POLYGON_INCLUSION, POLYGON_EXCLUSION, CIRCLE_INCLUSION, CIRCLE_EXCLUSION}
)


@dataclass(frozen=True, slots=True)
class Fence:
    """The uploaded fence items and their shapes in the world's local NED (north, east)."""

    items: tuple[MissionItem, ...]
    inclusions: tuple[prepared.PreparedGeometry, ...]
    exclusions: tuple[prepared.PreparedGeometry, ...]

    @classmethod
    def from_items(cls, items: list[MissionItem], origin: geo.Origin) -> Fence:
        """Validate and build a fence; ValueError says which item is wrong and why."""
        inclusions: list[prepared.PreparedGeometry] = []
        exclusions: list[prepared.PreparedGeometry] = []
        i = 0
        while i < len(items):
            item = items[i]
            if item.command not in FENCE_COMMANDS:
                raise ValueError(f"fence item {i}: command {item.command} is not a fence item")
            lat, lon = item.x / 1e7, item.y / 1e7
            if not geo.valid_lat_lon(lat, lon):
                raise ValueError(f"fence item {i}: position ({lat}, {lon}) is not a valid lat/lon")
            if item.command in (CIRCLE_INCLUSION, CIRCLE_EXCLUSION):
                if not (math.isfinite(item.param1) and item.param1 > 0.0):
                    raise ValueError(f"fence item {i}: circle radius {item.param1!r} must be > 0")
                shape = Point(origin.to_ned(lat, lon)).buffer(item.param1, quad_segs=32)
                target = inclusions if item.command == CIRCLE_INCLUSION else exclusions
                target.append(prepared.prep(shape))
                i += 1
                continue
            count = int(item.param1) if math.isfinite(item.param1) else 0
            if count < 3:
                raise ValueError(f"fence item {i}: a polygon needs >= 3 vertices, got {count}")
            vertices = items[i : i + count]
            if len(vertices) < count or any(
                v.command != item.command or int(v.param1) != count for v in vertices
            ):
                raise ValueError(
                    f"fence items {i}..{i + count - 1}: a polygon of {count} vertices needs "
                    f"{count} consecutive items of command {item.command} with param1 {count}"
                )
            points = []
            for k, v in enumerate(vertices, i):
                vlat, vlon = v.x / 1e7, v.y / 1e7
                if not geo.valid_lat_lon(vlat, vlon):
                    raise ValueError(f"fence item {k}: ({vlat}, {vlon}) is not a valid lat/lon")
                points.append(origin.to_ned(vlat, vlon))
            polygon = Polygon(points)
            if not polygon.is_valid:
                raise ValueError(f"fence items {i}..{i + count - 1}: the polygon crosses itself")
            target = inclusions if item.command == POLYGON_INCLUSION else exclusions
            target.append(prepared.prep(polygon))
            i += count
        return cls(tuple(items), tuple(inclusions), tuple(exclusions))

    def inside(self, n: float, e: float) -> bool:
        """Whether the local position (n, e) is allowed by the fence."""
        p = Point(n, e)
        if self.inclusions and not any(s.covers(p) for s in self.inclusions):
            return False
        return not any(s.contains(p) for s in self.exclusions)

    def __len__(self) -> int:
        return len(self.items)

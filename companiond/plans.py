"""QGroundControl `.plan` files: the waypoints, speed changes and notes a boat can fly.

A plan's `mission.items` are read in order:

- `SimpleItem` NAV_WAYPOINT (16) is a waypoint: latitude and longitude in `params[4..5]`,
  or, in the older item format QGroundControl still loads, in `"coordinate": [lat, lon,
  alt]`. Altitudes and frames are ignored (a boat flies on the water).
- NAV_LOITER_UNLIM/TURNS/TIME/TO_ALT (17, 18, 19, 31) and NAV_SPLINE_WAYPOINT (82) have a
  position: the boat passes through it as a waypoint, and a note says what is not done
  (the loiter is not held, the spline is flown straight). Skipping them would cut the
  corner the plan's author drew.
- NAV_TAKEOFF (22, which QGroundControl puts first in PX4 plans), NAV_LAND (21),
  NAV_RETURN_TO_LAUNCH (20), NAV_DELAY (93) and the VTOL take-off/landing (84, 85) are
  skipped with a note: the boat starts where it is and ends every mission in HOLD.
- DO_CHANGE_SPEED (178) sets the speed of the legs that follow it (`params[1]` m/s, -1 no
  change, -2 back to the mission's speed; a climb/descent speed is skipped).
- Any other DO_/CONDITION_/camera command (number 112 or more) is skipped with a note, except
  DO_JUMP (177), which is refused: it repeats part of the plan, and companiond flies each
  waypoint once.
- `ComplexItem`s of the transect kind (`survey`, `CorridorScan`) are read from the items
  QGroundControl computed and stored with them (`TransectStyleComplexItem.Items`: the
  lanes, turn-arounds and camera commands), by the same rules. A complex item without
  stored items (a `StructureScan`, whose orbit QGroundControl computes only when it loads
  the plan) is refused, saying which item and what to do. Landing patterns are skipped.
- A waypoint on top of the previous one (closer than `DUPLICATE_M`) is dropped with a note:
  QGroundControl emits such pairs where a survey's turn-around distance is zero.

The plan's `geoFence` is read too: `polygons` (`polygon`: [[lat, lon], ...]) and `circles`
(`circle`: {`center`: [lat, lon], `radius`: metres}), each an inclusion or an exclusion
(`inclusion`); the daemon applies them with `mission.geofence` (`companiond.fence`). Its
`rallyPoints.points` ([lat, lon, alt]) are kept and reported; the boat does not fly them.

Anything else is refused with a `PlanError` whose `code` is `invalid_plan`,
`unsupported_plan_item` or `invalid_coordinate` and whose message names the item (its index
in `mission.items`, and in the complex item's stored items) and what to do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Final

from companiond import geo
from companiond.fence import Zone

MAV_CMD_NAV_WAYPOINT: Final = 16
MAV_CMD_DO_CHANGE_SPEED: Final = 178
MAV_CMD_DO_JUMP: Final = 177
# MAVLink numbers NAV_ commands below 112 (MAV_CMD_NAV_LAST = 95); 112+ are CONDITION_/DO_.
FIRST_NON_NAV_COMMAND: Final = 112

# NAV_ commands with a position the boat passes through, and what it does not do there.
_PASS_THROUGH: Final = {
    17: ("NAV_LOITER_UNLIM", "the loiter is not held"),
    18: ("NAV_LOITER_TURNS", "the loiter turns are not flown"),
    19: ("NAV_LOITER_TIME", "the loiter time is not held"),
    31: ("NAV_LOITER_TO_ALT", "the loiter is not held"),
    82: ("NAV_SPLINE_WAYPOINT", "it is reached on a straight leg, not a spline"),
}
# NAV_ commands skipped: a boat starts where it is and ends every mission in HOLD.
_SKIPPED_NAV: Final = {
    20: "NAV_RETURN_TO_LAUNCH",
    21: "NAV_LAND",
    22: "NAV_TAKEOFF",
    84: "NAV_VTOL_TAKEOFF",
    85: "NAV_VTOL_LAND",
    93: "NAV_DELAY",
}
_TRANSECT_TYPES: Final = ("survey", "CorridorScan")
_LANDING_TYPES: Final = ("fwLandingPattern", "vtolLandingPattern")

DUPLICATE_M: Final = 0.1
"""A waypoint closer than this to the previous one is the same point."""


class PlanError(ValueError):
    """A plan that cannot be flown; `code` is the result's error slug, `message` for a person."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


@dataclass(frozen=True, slots=True)
class PlanRoute:
    """What a plan flies: waypoints, speed changes by leg, and notes on what was not taken."""

    waypoints: list[tuple[float, float]]
    # (first leg it applies to, speed in m/s or None for "back to the mission speed").
    speed_changes: list[tuple[int, float | None]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    zones: list[Zone] = field(default_factory=list)  # the plan's geofence
    rally_points: list[tuple[float, float]] = field(default_factory=list)


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _as_float(v: float) -> float:
    # JSON integers are unbounded; one too large for a float is out of range anyway.
    try:
        return float(v)
    except OverflowError:
        return math.inf if v > 0 else -math.inf


# What a note or an error echoes of the plan's own text: enough to find the item, never the
# item's whole field (a 120 kB complexItemType made every note, and the result, 1.2 MB).
SHOWN_CHARS = 64


def shown(value: Any) -> str:
    """`value` as a note shows it (a string as it is, else its repr), cut to SHOWN_CHARS."""
    text = value if isinstance(value, str) else repr(value)
    if len(text) <= SHOWN_CHARS:
        return text
    return f"{text[:SHOWN_CHARS]}... ({len(text) - SHOWN_CHARS} more characters cut)"


class _Reader:
    """Walks the items once, collecting waypoints, speed changes and notes."""

    def __init__(self) -> None:
        self.waypoints: list[tuple[float, float]] = []
        self.speed_changes: list[tuple[int, float | None]] = []
        self.notes: list[str] = []

    def item(self, item: Any, where: str) -> None:
        if not isinstance(item, dict):
            raise PlanError("invalid_plan", f"{where} is not an object")
        kind = item.get("type")
        if kind == "ComplexItem":
            self._complex(item, where)
        elif kind == "SimpleItem":
            self._simple(item, where)
        else:
            raise PlanError(
                "invalid_plan",
                f"{where} has type {shown(repr(kind))}, expected SimpleItem or ComplexItem",
            )

    def _complex(self, item: dict[str, Any], where: str) -> None:
        ctype = item.get("complexItemType")
        where = f"{where} ({shown(ctype)})"
        if ctype in _LANDING_TYPES:
            self.notes.append(f"{where}: landing pattern skipped (the mission ends in HOLD)")
            return
        transect = item.get("TransectStyleComplexItem")
        stored = transect.get("Items") if isinstance(transect, dict) else None
        if not isinstance(stored, list) or not stored:
            if ctype in _TRANSECT_TYPES:
                why = "holds no stored items (TransectStyleComplexItem.Items)"
                fix = "open it in QGroundControl and save the plan again, or "
            elif ctype == "StructureScan":
                why = "is a structure scan, whose orbit QGroundControl does not store in the plan"
                fix = ""
            else:
                why = "is a complex item companiond does not know, with no stored items"
                fix = ""
            raise PlanError(
                "unsupported_plan_item",
                f"{where} {why}: {fix}convert it to waypoints in QGroundControl (the item's "
                "'Convert to simple items') or send waypoints",
            )
        before = len(self.waypoints)
        for j, sub in enumerate(stored):
            self.item(sub, f"{where} stored item {j}")
        if len(self.waypoints) == before:
            raise PlanError("unsupported_plan_item", f"{where}: its stored items hold no waypoint")

    def _simple(self, item: dict[str, Any], where: str) -> None:
        command = item.get("command")
        if not isinstance(command, int) or isinstance(command, bool):
            raise PlanError("invalid_plan", f"{where} has no integer 'command'")
        if command == MAV_CMD_NAV_WAYPOINT:
            self._waypoint(item, f"{where} (NAV_WAYPOINT)")
        elif command in _PASS_THROUGH:
            name, what = _PASS_THROUGH[command]
            if self._waypoint(item, f"{where} ({name})"):
                self.notes.append(f"{where}: {name} ({command}) flown as a waypoint; {what}")
        elif command in _SKIPPED_NAV:
            name = _SKIPPED_NAV[command]
            self.notes.append(
                f"{where}: {name} ({command}) skipped (the boat starts where it is and ends "
                "the mission in HOLD)"
            )
        elif command == MAV_CMD_DO_CHANGE_SPEED:
            self._speed(item, where)
        elif command == MAV_CMD_DO_JUMP:
            raise PlanError(
                "unsupported_plan_item",
                f"{where} is DO_JUMP (177), which repeats part of the plan; companiond flies "
                "each waypoint once: repeat the waypoints in the plan instead",
            )
        elif command >= FIRST_NON_NAV_COMMAND:
            self.notes.append(
                f"{where}: MAV_CMD {command} skipped (a DO_/CONDITION_/camera command; "
                "companiond flies the waypoints only)"
            )
        else:
            raise PlanError(
                "unsupported_plan_item",
                f"{where} is NAV command {command}, which companiond cannot fly; it flies "
                "NAV_WAYPOINT (16) and passes loiter positions: replace it with waypoints",
            )

    def _waypoint(self, item: dict[str, Any], where: str) -> bool:
        """Add the item's position; False when it repeats the previous waypoint."""
        coordinate = item.get("coordinate")
        params = item.get("params")
        if coordinate is not None:
            # The older item format: "coordinate": [lat, lon, alt], params without them.
            if not isinstance(coordinate, list) or len(coordinate) < 2:
                raise PlanError("invalid_plan", f"{where}: 'coordinate' is not [lat, lon, alt]")
            lat, lon = coordinate[0], coordinate[1]
            field_name = "coordinate[0..1]"
        elif isinstance(params, list) and len(params) >= 6:
            lat, lon = params[4], params[5]
            field_name = "params[4..5]"
        else:
            raise PlanError(
                "invalid_plan",
                f"{where} has neither 'params' with latitude and longitude at [4] and [5] "
                "nor a 'coordinate' [lat, lon, alt]",
            )
        if not (_number(lat) and _number(lon)):
            raise PlanError(
                "invalid_coordinate", f"{where} has no numeric latitude/longitude in {field_name}"
            )
        lat, lon = _as_float(lat), _as_float(lon)
        if not geo.valid_lat_lon(lat, lon):
            raise PlanError(
                "invalid_coordinate",
                f"{where} has latitude {lat}, longitude {lon}: expected -90..90 and -180..180",
            )
        if self.waypoints:
            prev = self.waypoints[-1]
            n, e = geo.Origin(prev[0], prev[1]).to_ned(lat, lon)
            if math.hypot(n, e) < DUPLICATE_M:
                self.notes.append(f"{where}: repeats the previous waypoint, dropped")
                return False
        self.waypoints.append((lat, lon))
        return True

    def _speed(self, item: dict[str, Any], where: str) -> None:
        params = item.get("params")
        if not isinstance(params, list) or len(params) < 2:
            raise PlanError("invalid_plan", f"{where} (DO_CHANGE_SPEED) needs params[0..1]")
        kind, speed = params[0], params[1]
        where = f"{where} (DO_CHANGE_SPEED)"
        if _number(kind) and kind in (2, 3):
            self.notes.append(f"{where}: a climb/descent speed, skipped")
            return
        if not _number(speed) or not math.isfinite(_as_float(speed)):
            raise PlanError("invalid_plan", f"{where}: params[1] (speed) is not a number")
        leg = max(len(self.waypoints) - 1, 0)
        if speed == -1:
            return  # "no change", as QGroundControl writes it
        if speed == -2:
            self.speed_changes.append((leg, None))
        elif speed > 0:
            self.speed_changes.append((leg, _as_float(speed)))
        else:
            self.notes.append(f"{where}: speed {speed} m/s is not a speed to fly, skipped")


def read_plan(plan: dict[str, Any]) -> PlanRoute:
    """The route of a QGroundControl plan object; raises PlanError saying which item and why."""
    mission = plan.get("mission")
    if not isinstance(mission, dict) or not isinstance(mission.get("items"), list):
        raise PlanError(
            "invalid_plan",
            "a QGroundControl plan needs 'mission': {'items': [...]} (is this a .plan file?)",
        )
    if plan.get("fileType", "Plan") != "Plan":
        kind = shown(repr(plan.get("fileType")))
        raise PlanError("invalid_plan", f"fileType is {kind}, expected 'Plan'")
    reader = _Reader()
    for i, item in enumerate(mission["items"]):
        reader.item(item, f"plan item {i}")
    zones = _geofence(plan.get("geoFence"))
    rally = _rally(plan.get("rallyPoints"))
    notes = list(reader.notes)
    if zones:
        notes.append(
            "the plan's geofence is applied with mission.geofence: "
            + ", ".join(z.describe() for z in zones)
        )
    if rally:
        notes.append(f"{len(rally)} rally point(s) kept and reported, not flown")
    return PlanRoute(reader.waypoints, reader.speed_changes, notes, zones, rally)


def _latlon(v: Any, where: str) -> tuple[float, float]:
    if not (isinstance(v, list) and len(v) >= 2 and _number(v[0]) and _number(v[1])):
        raise PlanError("invalid_plan", f"{where} is not [lat, lon]")
    lat, lon = _as_float(v[0]), _as_float(v[1])
    if not geo.valid_lat_lon(lat, lon):
        raise PlanError("invalid_coordinate", f"{where} ({lat}, {lon}) is not a valid lat/lon")
    return lat, lon


def _geofence(fence: Any) -> list[Zone]:
    """The zones of a plan's `geoFence` (QGroundControl's Plan view); [] when it has none."""
    if fence is None:
        return []
    if not isinstance(fence, dict):
        raise PlanError("invalid_plan", "geoFence is not an object")
    zones: list[Zone] = []
    for i, item in enumerate(fence.get("polygons") or []):
        where = f"geoFence polygon {i}"
        if not isinstance(item, dict) or not isinstance(item.get("polygon"), list):
            raise PlanError("invalid_plan", f"{where} has no 'polygon': [[lat, lon], ...]")
        pts = tuple(_latlon(v, f"{where} vertex {k}") for k, v in enumerate(item["polygon"]))
        if len(pts) < 3:
            raise PlanError("invalid_plan", f"{where} has {len(pts)} vertices, at least 3 needed")
        zones.append(Zone(bool(item.get("inclusion", True)), polygon=pts))
    for i, item in enumerate(fence.get("circles") or []):
        where = f"geoFence circle {i}"
        circle = item.get("circle") if isinstance(item, dict) else None
        if not isinstance(circle, dict):
            raise PlanError("invalid_plan", f"{where} has no 'circle': {{center, radius}}")
        center = _latlon(circle.get("center"), f"{where} center")
        given: Any = circle.get("radius")
        radius = _as_float(given) if _number(given) else math.nan
        if not (math.isfinite(radius) and radius > 0):
            raise PlanError("invalid_plan", f"{where} radius {given!r} is not a positive number")
        zones.append(Zone(bool(item.get("inclusion", True)), center=center, radius_m=radius))
    return zones


def _rally(rally: Any) -> list[tuple[float, float]]:
    if rally is None:
        return []
    points = rally.get("points") if isinstance(rally, dict) else None
    if not isinstance(points, list):
        raise PlanError("invalid_plan", "rallyPoints has no 'points': [[lat, lon, alt], ...]")
    return [_latlon(v, f"rally point {i}") for i, v in enumerate(points)]


def leg_speeds(
    route: PlanRoute, base_m_s: float, min_m_s: float, max_m_s: float
) -> tuple[list[float] | None, list[str]]:
    """Per-leg speeds from the route's speed changes (None when it has none), and notes.

    A speed outside [min_m_s, max_m_s] is limited to it, with a note: a drone plan's 15 m/s
    is a request for full speed, not a reason to refuse the plan.
    """
    if not route.speed_changes:
        return None, []
    n_legs = max(len(route.waypoints) - 1, 0)
    changes = dict(route.speed_changes)  # the last change at a leg wins
    notes: list[str] = []
    speeds: list[float] = []
    current = base_m_s
    for leg in range(n_legs):
        if leg in changes:
            wanted = changes[leg]
            current = base_m_s if wanted is None else wanted
            if not min_m_s <= current <= max_m_s:
                limited = min(max(current, min_m_s), max_m_s)
                notes.append(
                    f"DO_CHANGE_SPEED to {current} m/s from leg {leg} limited to {limited} m/s "
                    f"(the configured limits are [{min_m_s}, {max_m_s}])"
                )
                current = limited
        speeds.append(current)
    return speeds, notes

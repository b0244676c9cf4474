"""MQTT payloads: commands and their results, as pydantic v2 models (telemetry and state:
`companiond.published`).

The shapes follow `docs/interfaces.md` (the MQTT contract). A command is one JSON object
`{"id": "<client chosen>", "command": "<name>", ...}` whose other keys depend on the name:

- `mission.start`: `mission` is `{"waypoints": [{"lat", "lon"}, ...], "speed_m_s"?,
  "control"?}` or `{"plan": <a QGroundControl .plan object>, "speed_m_s"?, "control"?}`;
  speed defaults to `control.cruise_speed_m_s`, control to `control.mode`.
  `"force": true` takes the boat from a pilot's mode (MANUAL, POSCTL, ...), which is
  refused without it.
- `hold`: keep station where the boat is (pausing a mission), then HOLD; `force` as above.
- `mission.pause`, `mission.resume`, `mission.abort`, `ping`: no other keys.
- `control.mode`: `mode` is `off`, `reactive`, `predictive` or `shadow`.
- `forcemap.set`: `map_b64` (a `.skops` force map's bytes, base64) and `sha256` (of those
  bytes): predictive mode flies this map from now on (the shore's shared map, issue 24).

Unknown keys are refused (a typo must not pass silently). Every command is answered with
one `Result`: `{"id", "ok": true, "command", ...}` or `{"id", "ok": false, "error":
{"code", "message"}}`; the codes are the slugs in `ErrorCode`.

A QGroundControl plan is read by `companiond.plans` (waypoints, surveys and corridor scans
from their stored items, the older item format, DO_CHANGE_SPEED by leg); what it skips is
listed in the result's `notes`, and what it refuses says which item and why.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    StrictBool,
    Tag,
    TypeAdapter,
    ValidationError,
)

from companiond.config import ControlConfig, ControlMode
from companiond.fence import Zone
from companiond.plans import PlanError, PlanRoute, leg_speeds, read_plan, shown

MAX_ID_LENGTH = 128


class ErrorCode(StrEnum):
    """The error slugs a result may carry."""

    INVALID_JSON = "invalid_json"
    INVALID_PARAMS = "invalid_params"
    UNKNOWN_COMMAND = "unknown_command"
    PAYLOAD_TOO_LARGE = "payload_too_large"
    RETAINED_COMMAND = "retained_command"
    BUSY = "busy"
    RATE_LIMITED = "rate_limited"
    INTERNAL_ERROR = "internal_error"
    INVALID_SPEED = "invalid_speed"
    INVALID_COORDINATE = "invalid_coordinate"
    INVALID_PLAN = "invalid_plan"
    UNSUPPORTED_PLAN_ITEM = "unsupported_plan_item"
    OUTSIDE_GEOFENCE = "outside_geofence"
    TOO_MANY_WAYPOINTS = "too_many_waypoints"
    TOO_FEW_WAYPOINTS = "too_few_waypoints"
    ZERO_LENGTH_LEG = "zero_length_leg"
    LEG_TOO_LONG = "leg_too_long"
    MISSION_TOO_LONG = "mission_too_long"
    START_TOO_FAR = "start_too_far"
    INVALID_STATE = "invalid_state"
    NO_MISSION = "no_mission"
    TIMEOUT = "timeout"
    VEHICLE_UNAVAILABLE = "vehicle_unavailable"
    INVALID_GEOFENCE = "invalid_geofence"
    INVALID_FORCEMAP = "invalid_forcemap"
    PILOT_IN_CONTROL = "pilot_in_control"
    ARMING_DISABLED = "arming_disabled"
    PREEMPTED = "preempted"
    SHUTTING_DOWN = "shutting_down"
    DUPLICATE_ID = "duplicate_id"


class CommandError(Exception):
    """A command that cannot be carried out; `code` is a slug, `message` is for a person."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class StrictModel(BaseModel):
    """A payload model: unknown keys refused, frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True)


# Strict: a JSON number only (an integer is fine); `true` or `"3"` are refused, not read as 1 or 3.
Latitude = Annotated[float, Field(ge=-90.0, le=90.0, allow_inf_nan=False, strict=True)]
Longitude = Annotated[float, Field(ge=-180.0, le=180.0, allow_inf_nan=False, strict=True)]
Speed = Annotated[float, Field(gt=0.0, allow_inf_nan=False, strict=True)]
CommandId = Annotated[str, Field(min_length=1, max_length=MAX_ID_LENGTH)]


class WaypointIn(StrictModel):
    """One waypoint of a mission command."""

    lat: Latitude
    lon: Longitude


class WaypointMission(StrictModel):
    """A mission given as a list of waypoints."""

    waypoints: list[WaypointIn] = Field(min_length=1)
    speed_m_s: Speed | None = None
    control: ControlMode | None = None


class PlanMission(StrictModel):
    """A mission given as a QGroundControl `.plan` object."""

    plan: dict[str, Any]
    speed_m_s: Speed | None = None
    control: ControlMode | None = None


def _mission_kind(v: Any) -> str | None:
    if isinstance(v, dict):
        return "plan" if "plan" in v else "waypoints"
    if isinstance(v, WaypointMission | PlanMission):
        return "plan" if isinstance(v, PlanMission) else "waypoints"
    return None


MissionSpec = Annotated[
    Annotated[WaypointMission, Tag("waypoints")] | Annotated[PlanMission, Tag("plan")],
    Discriminator(
        _mission_kind,
        custom_error_type="invalid_mission",
        custom_error_message="mission must be an object with 'waypoints' or 'plan'",
    ),
]


class _Command(StrictModel):
    id: CommandId


class MissionStart(_Command):
    """Start a mission, replacing none: a running mission must be aborted first."""

    command: Literal["mission.start"]
    mission: MissionSpec
    force: StrictBool = False
    # At the end of the survey, fly its holidays (the live coverage's) before station keeping.
    refly: StrictBool = False


class MissionPause(_Command):
    """Pause the running mission: the boat holds where it is."""

    command: Literal["mission.pause"]


class MissionResume(_Command):
    """Resume a paused mission."""

    command: Literal["mission.resume"]


class MissionAbort(_Command):
    """Abort the mission: the boat leaves offboard for HOLD."""

    command: Literal["mission.abort"]


class ControlModeCommand(_Command):
    """Switch the drift correction live."""

    command: Literal["control.mode"]
    mode: ControlMode


class Hold(_Command):
    """Keep station where the boat is (a running mission is paused), then HOLD."""

    command: Literal["hold"]
    force: StrictBool = False


class ForceMapSet(_Command):
    """Fly predictive mode on this force map from now on (until the daemon restarts)."""

    command: Literal["forcemap.set"]
    # The .skops file's bytes, base64; and their SHA-256, so a cut payload is refused.
    map_b64: str = Field(min_length=4)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")


class Ping(_Command):
    """Answered with `pong`; checks the command path end to end."""

    command: Literal["ping"]


Command = Annotated[
    MissionStart
    | MissionPause
    | MissionResume
    | MissionAbort
    | Hold
    | ControlModeCommand
    | ForceMapSet
    | Ping,
    Field(discriminator="command"),
]
COMMAND_NAMES: tuple[str, ...] = (
    "mission.start",
    "mission.pause",
    "mission.resume",
    "mission.abort",
    "hold",
    "control.mode",
    "forcemap.set",
    "ping",
)
# Commands that make the boat safer: they have a lane of their own, never behind a start.
SAFETY_COMMANDS = frozenset({"mission.abort", "mission.pause", "hold"})
_COMMAND_ADAPTER: TypeAdapter[Command] = TypeAdapter(Command)


class ErrorInfo(StrictModel):
    """Why a command failed."""

    code: str
    message: str


class Result(BaseModel):
    """The one answer to a command; extra keys carry what a successful command reports."""

    model_config = ConfigDict(extra="allow", frozen=True)

    id: str | None
    ok: bool
    command: str | None = None
    error: ErrorInfo | None = None

    @classmethod
    def success(cls, cmd_id: str, command: str, **data: Any) -> Result:
        """A successful result with optional extra keys."""
        return cls(id=cmd_id, ok=True, command=command, **data)

    @classmethod
    def failure(
        cls, cmd_id: str | None, code: str, message: str, command: str | None = None
    ) -> Result:
        """A failed result with an error slug and a message for a person."""
        return cls(
            id=cmd_id, ok=False, command=command, error=ErrorInfo(code=code, message=message)
        )

    def to_json(self) -> bytes:
        """The UTF-8 JSON payload; `id` is always there (null when the command had none)."""
        body = self.model_dump(mode="json", exclude_none=True)
        return json.dumps({"id": self.id, **body}).encode()


# What a result may hold: a text longer than RESULT_TEXT_CHARS is cut, a list longer than
# RESULT_LIST_ITEMS too, each cut marked; a result still over its byte limit keeps only
# id, ok, command and error, and says so in `truncated`.
RESULT_TEXT_CHARS = 1024
RESULT_LIST_ITEMS = 100


def _cut(value: Any) -> Any:
    if isinstance(value, str):
        extra = len(value) - RESULT_TEXT_CHARS
        return value if extra <= 0 else f"{value[:RESULT_TEXT_CHARS]}... ({extra} characters cut)"
    if isinstance(value, list):
        items = [_cut(v) for v in value[:RESULT_LIST_ITEMS]]
        if len(value) > RESULT_LIST_ITEMS:
            items.append(f"... ({len(value) - RESULT_LIST_ITEMS} more items cut)")
        return items
    if isinstance(value, dict):
        return {_cut(str(k)): _cut(v) for k, v in value.items()}
    return value


def bounded_payload(result: Result, max_bytes: int) -> bytes:
    """The result's JSON within `max_bytes`: long texts and lists cut, else the bare result."""
    payload = result.to_json()
    if len(payload) <= RESULT_TEXT_CHARS:
        return payload  # no text in it can be over the limit, and it is small
    body = _cut(json.loads(payload))
    payload = json.dumps(body).encode()
    if len(payload) <= max_bytes:
        return payload
    bare: dict[str, Any] = {k: body[k] for k in ("id", "ok", "command", "error") if k in body}
    bare["truncated"] = (
        f"the result was {len(payload)} bytes, over the {max_bytes} this link may send; "
        "its other fields are left out"
    )
    payload = json.dumps(bare).encode()
    if len(payload) > max_bytes and "error" in bare:
        bare["error"] = {"code": body["error"]["code"], "message": "(cut: too long to send)"}
        payload = json.dumps(bare).encode()
    return payload


def _format_loc(loc: Sequence[int | str]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


def _describe(err: ValidationError) -> str:
    parts: list[str] = []
    for e in err.errors()[:5]:
        loc = list(e["loc"])
        # Tagged unions put their tag in the location: the command name first, and the
        # mission kind right after "mission"; neither is a key the sender wrote.
        if loc and loc[0] in COMMAND_NAMES:
            loc = loc[1:]
        if len(loc) >= 2 and loc[0] == "mission" and loc[1] in ("waypoints", "plan"):
            loc = [loc[0], *loc[2:]]
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key (check its spelling)"
        elif e["type"] == "missing":
            msg = "required key is missing"
        where = _format_loc(loc)
        parts.append(f"{where}: {msg}" if where else msg)
    more = err.error_count() - len(parts)
    if more > 0:
        parts.append(f"and {more} more problem(s)")
    return "; ".join(parts)


# The id's JSON string literal, escapes and all.
_ID_IN_TEXT = re.compile(rb'"id"\s*:\s*("(?:[^"\\]|\\.)*")')


def peek_id(payload: bytes) -> tuple[str | None, bool]:
    """Best-effort `id` of a payload that is not a valid command, and whether it was cut.

    A readable id longer than MAX_ID_LENGTH comes back cut to it (True); an id in a payload
    that is not JSON is read from its first 2 KiB. (None, False) when there is none.
    """
    try:
        data = json.loads(payload)
    except (ValueError, RecursionError):
        return peek_head_id(payload)
    return _cut_id(data.get("id") if isinstance(data, dict) else None)


def peek_head_id(payload: bytes) -> tuple[str | None, bool]:
    """The `id` read from the first 2 KiB of a payload too big (or broken) to parse."""
    m = _ID_IN_TEXT.search(payload[:2048])
    if m is None:
        return None, False
    try:
        value = json.loads(m.group(1))
    except ValueError:
        return None, False  # a broken escape: not readable
    return _cut_id(value)


def _cut_id(value: object) -> tuple[str | None, bool]:
    if not isinstance(value, str) or not value:
        return None, False
    if len(value) > MAX_ID_LENGTH:
        return value[:MAX_ID_LENGTH], True
    return value, False


def truncated_note(cut: bool) -> str:
    """What to add to an error message whose result carries a cut id."""
    return f" (the id is longer than {MAX_ID_LENGTH} characters; shown cut to them)" if cut else ""


class DuplicateKeyError(ValueError):
    """A JSON object with one key twice: which value was meant cannot be told."""

    def __init__(self, key: str) -> None:
        super().__init__(f"the key {key!r} appears twice in one object")
        self.key = key


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise DuplicateKeyError(key)
            seen.add(key)
    return out


# Built once: json.loads with a hook builds a decoder per call (+6 us on a ping).
_STRICT = json.JSONDecoder(object_pairs_hook=_unique_keys)


def strict_loads(text: str) -> Any:
    """`json.loads` that refuses an object with a duplicate key, at any depth."""
    return _STRICT.decode(text)


# A safety command is a few dozen bytes; a payload past this is read in its turn.
SAFETY_MAX_BYTES = 4096


def safety_command(payload: bytes | bytearray) -> str | None:
    """The payload's top-level `command` when it is a safety command, as `parse_command`
    reads it (strict JSON, UTF-8); None for anything else, a plan's inner `command` too."""
    if len(payload) > SAFETY_MAX_BYTES:
        return None
    try:
        data = strict_loads(bytes(payload).decode("utf-8"))
    except (ValueError, RecursionError):
        return None
    name = data.get("command") if isinstance(data, dict) else None
    return name if isinstance(name, str) and name in SAFETY_COMMANDS else None


def parse_command(payload: bytes) -> Command:
    """Validate one command payload; raise CommandError with the code and what to fix."""
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CommandError(
            ErrorCode.INVALID_JSON, f"the payload is not UTF-8 text (byte {exc.start})"
        ) from None
    try:
        strict_loads(text)  # ~2.5 us on a ping: the price of refusing a key given twice
    except DuplicateKeyError as exc:
        # Parsers differ on which value wins (the last here, the first elsewhere): refused.
        raise CommandError(
            ErrorCode.INVALID_JSON,
            f"the payload is not valid JSON for a command: {exc} (which value is meant "
            "cannot be told)",
        ) from None
    except (ValueError, RecursionError):
        pass  # not JSON: pydantic's parser says what is wrong, below
    try:
        return _COMMAND_ADAPTER.validate_json(payload)
    except ValidationError as exc:
        first = exc.errors()[0]
        kind = first["type"]
        if kind == "json_invalid":
            raise CommandError(
                ErrorCode.INVALID_JSON, f"the payload is not valid JSON ({first['msg']})"
            ) from None
        if kind in ("dict_type", "model_type", "model_attributes_type"):
            raise CommandError(
                ErrorCode.INVALID_JSON, "a command must be one JSON object"
            ) from None
        if kind == "union_tag_not_found":
            raise CommandError(
                ErrorCode.INVALID_PARAMS,
                "command: required key is missing; expected one of " + ", ".join(COMMAND_NAMES),
            ) from None
        if kind == "union_tag_invalid":
            try:
                data = json.loads(payload)
            except ValueError:
                data = None
            name = data.get("command") if isinstance(data, dict) else None
            raise CommandError(
                ErrorCode.UNKNOWN_COMMAND,
                f"unknown command {shown(repr(name))}; expected one of " + ", ".join(COMMAND_NAMES),
            ) from None
        raise CommandError(ErrorCode.INVALID_PARAMS, _describe(exc)) from None


# --- mission.start: from a request to the validated inputs of Mission.from_waypoints --------


@dataclass(frozen=True, slots=True)
class MissionRequest:
    """What a `mission.start` asks for, checked against the configured limits."""

    waypoints: list[tuple[float, float]]
    speed_m_s: float
    control_mode: ControlMode
    notes: list[str] = field(default_factory=list)
    # Speed of each leg where the plan changes it (DO_CHANGE_SPEED); None: speed_m_s throughout.
    leg_speeds: list[float] | None = None
    zones: list[Zone] = field(default_factory=list)  # the plan's geofence, if any
    rally_points: list[tuple[float, float]] = field(default_factory=list)


def plan_waypoints(plan: dict[str, Any]) -> tuple[list[tuple[float, float]], list[str]]:
    """The waypoints of a QGroundControl plan and notes on skipped items (see plans.py)."""
    route = _read_plan(plan)
    return route.waypoints, route.notes


def _read_plan(plan: dict[str, Any]) -> PlanRoute:
    try:
        return read_plan(plan)
    except PlanError as exc:
        raise CommandError(exc.code, exc.message) from None


def resolve_mission(spec: WaypointMission | PlanMission, control: ControlConfig) -> MissionRequest:
    """Waypoints, speed and control mode of a mission request, checked against the config."""
    notes: list[str] = []
    route: PlanRoute | None = None
    if isinstance(spec, PlanMission):
        route = _read_plan(spec.plan)
        waypoints, notes = route.waypoints, list(route.notes)
    else:
        waypoints = [(w.lat, w.lon) for w in spec.waypoints]
    speed = spec.speed_m_s if spec.speed_m_s is not None else control.cruise_speed_m_s
    if not control.min_speed_m_s <= speed <= control.max_speed_m_s:
        raise CommandError(
            ErrorCode.INVALID_SPEED,
            f"speed_m_s {speed} is outside the configured limits "
            f"[{control.min_speed_m_s}, {control.max_speed_m_s}]",
        )
    speeds: list[float] | None = None
    if route is not None and route.speed_changes:
        if spec.speed_m_s is not None:
            notes.append(
                f"speed_m_s {speed} given: the plan's DO_CHANGE_SPEED items are not applied"
            )
        else:
            speeds, speed_notes = leg_speeds(
                route, speed, control.min_speed_m_s, control.max_speed_m_s
            )
            notes += speed_notes
    mode: ControlMode = spec.control if spec.control is not None else control.mode
    return MissionRequest(
        waypoints=waypoints,
        speed_m_s=speed,
        control_mode=mode,
        notes=notes,
        leg_speeds=speeds,
        zones=list(route.zones) if route is not None else [],
        rally_points=list(route.rally_points) if route is not None else [],
    )

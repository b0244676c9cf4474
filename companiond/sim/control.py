"""The sim's live control channel: JSON lines on a Unix socket, one reply per request.

A request is one JSON object on one line, `{"op": NAME, ...arguments}` (an optional "id" is
echoed back); the reply is `{"ok": true, "result": ...}` once the fault is applied (the sim
loop runs in the same event loop, so the next step sees it), or `{"ok": false, "error":
"..."}` for a request that is malformed, unknown or out of range. Nothing a client sends can
stop the sim. The operations are the `SimBoat` fault methods (see `OPS`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from companiond.sim.runner import SimBoat

log = logging.getLogger(__name__)

MAX_LINE = 64 * 1024


def _arg(args: dict[str, Any], name: str, kind: str, default: Any = ...) -> Any:
    """Argument `name` checked against `kind` (bool, bool?, number, str, number?, strings)."""
    if name not in args:
        if default is ...:
            raise ValueError(f"missing argument {name!r}")
        return default
    value = args[name]
    if kind in ("bool", "bool?") and isinstance(value, bool):
        return value
    if kind == "bool?" and value is None:
        return None
    if kind in ("number", "number?"):
        if value is None and kind == "number?":
            return None
        if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
    if kind == "str" and isinstance(value, str):
        return value
    if kind == "strings" and isinstance(value, list) and all(isinstance(v, str) for v in value):
        return set(value)
    raise ValueError(f"argument {name!r} = {value!r}: expected {kind}")


def _link(b: SimBoat, a: dict[str, Any]) -> None:
    b.set_link(_arg(a, "up", "bool"))


def _directions(b: SimBoat, a: dict[str, Any]) -> None:
    b.set_link_directions(_arg(a, "downlink", "bool"), _arg(a, "uplink", "bool"))


def _freeze(b: SimBoat, a: dict[str, Any]) -> None:
    b.freeze_gps(_arg(a, "frozen", "bool"), _arg(a, "healthy", "bool", True))


def _gnss(b: SimBoat, a: dict[str, Any]) -> None:
    fix, sats, eph = (
        _arg(a, "fix_type", "number"),
        _arg(a, "satellites", "number?", None),
        _arg(a, "eph_m", "number?", None),
    )
    if fix != int(fix) or (sats is not None and sats != int(sats)):
        raise ValueError("fix_type and satellites are whole numbers")
    b.set_gnss(int(fix), None if sats is None else int(sats), eph)


def _pilot(b: SimBoat, a: dict[str, Any]) -> bool:
    return b.pilot_mode(_arg(a, "mode", "str"))


def _gcs_mission(b: SimBoat, a: dict[str, Any]) -> int:
    points = a.get("waypoints")
    if not isinstance(points, list) or not all(
        isinstance(p, list) and len(p) == 2 and all(isinstance(x, int | float) for x in p)
        for p in points
    ):
        raise ValueError(f"argument 'waypoints' = {points!r}: expected [[lat, lon], ...]")
    return b.gcs_mission(
        [(float(p[0]), float(p[1])) for p in points], arm=_arg(a, "arm", "bool", False)
    )


def _refuse_modes(b: SimBoat, a: dict[str, Any]) -> None:
    b.refuse_modes(_arg(a, "modes", "strings"), _arg(a, "result", "str", "TEMPORARILY_REJECTED"))


def _refuse_arm(b: SimBoat, a: dict[str, Any]) -> None:
    b.refuse_arm(_arg(a, "refuse", "bool"))


def _slow_arm(b: SimBoat, a: dict[str, Any]) -> None:
    b.slow_arm(_arg(a, "seconds", "number"))


def _origin(b: SimBoat, a: dict[str, Any]) -> None:
    b.reset_origin(_arg(a, "lat", "number"), _arg(a, "lon", "number"))


def _battery(b: SimBoat, a: dict[str, Any]) -> None:
    b.set_battery(_arg(a, "percent", "number"))


def _depth(b: SimBoat, a: dict[str, Any]) -> None:
    b.set_depth(_arg(a, "depth_m", "number?"))


def _silence(b: SimBoat, a: dict[str, Any]) -> None:
    b.silence(sounder=_arg(a, "sounder", "bool?", None), battery=_arg(a, "battery", "bool?", None))


def _wind(b: SimBoat, a: dict[str, Any]) -> None:
    b.set_wind(_arg(a, "speed_m_s", "number"), _arg(a, "from_deg", "number"))


def _current(b: SimBoat, a: dict[str, Any]) -> None:
    b.set_current(_arg(a, "speed_m_s", "number"), _arg(a, "to_deg", "number"))


def _instrument_faults(b: SimBoat, a: dict[str, Any]) -> dict[str, float]:
    return b.set_instrument_faults(**{k: _arg(a, k, "number") for k in a})


def _status(b: SimBoat, a: dict[str, Any]) -> dict[str, Any]:
    return b.status()


OPS: dict[str, Callable[[SimBoat, dict[str, Any]], Any]] = {
    "set_link": _link,
    "set_link_directions": _directions,
    "freeze_gps": _freeze,
    "set_gnss": _gnss,
    "pilot_mode": _pilot,
    "gcs_mission": _gcs_mission,
    "refuse_modes": _refuse_modes,
    "refuse_arm": _refuse_arm,
    "slow_arm": _slow_arm,
    "reset_origin": _origin,
    "set_battery": _battery,
    "set_depth": _depth,
    "silence": _silence,
    "set_wind": _wind,
    "set_current": _current,
    "set_instrument_faults": _instrument_faults,
    "status": _status,
}


def handle(boat: SimBoat, line: bytes) -> dict[str, Any]:
    """Apply one request line to the boat; the reply (never raises)."""
    try:
        request = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        return {"ok": False, "error": f"not JSON: {exc}"}
    if not isinstance(request, dict):
        return {"ok": False, "error": 'a request is a JSON object {"op": ..., ...}'}
    reply: dict[str, Any] = {} if "id" not in request else {"id": request["id"]}
    op = request.pop("op", None)
    request.pop("id", None)
    handler = OPS.get(op) if isinstance(op, str) else None
    if handler is None:
        return {**reply, "ok": False, "error": f"unknown op {op!r}: expected one of {list(OPS)}"}
    try:
        result = handler(boat, request)
    except (ValueError, TypeError, RuntimeError) as exc:
        return {**reply, "ok": False, "error": f"{op}: {exc}"}
    return {**reply, "ok": True, "result": result}


def _remove_stale(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        if path.is_socket():
            path.unlink()


async def serve(path: Path, boat: SimBoat) -> asyncio.Server:
    """Listen on the Unix socket `path` (replacing a stale one) for requests to `boat`."""

    async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while line := await reader.readline():
                reply = handle(boat, line)
                if not reply["ok"]:
                    log.warning("control request refused: %s", reply["error"])
                writer.write(json.dumps(reply).encode() + b"\n")
                await writer.drain()
        except ValueError:  # a line over MAX_LINE: say so, then hang up
            log.warning("control request over %d bytes: connection closed", MAX_LINE)
            with contextlib.suppress(ConnectionError):
                writer.write(b'{"ok": false, "error": "request line too long"}\n')
                await writer.drain()
        except ConnectionError as exc:
            log.warning("control client dropped: %s", exc)
        finally:
            writer.close()
            with contextlib.suppress(ConnectionError):
                await writer.wait_closed()

    _remove_stale(path)
    return await asyncio.start_unix_server(client, path=str(path), limit=MAX_LINE)

"""`companiond nmea record|replay`: capture field data from live ports, and play it back."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import TextIO

from companiond.config import ConfigError, SensorConfig, load_settings
from companiond.sensors.counting import PortCounters
from companiond.sensors.hub import SensorHub
from companiond.sensors.readings import Reading
from companiond.sensors.replay import (
    NmeaLogWriter,
    ReplaySource,
    describe_drops,
    describe_formats,
)

log = logging.getLogger(__name__)


def reading_json(r: Reading) -> str:
    """One reading as a JSON line: its type, then its fields (SI units, radians)."""
    return json.dumps({"type": type(r).__name__, **dataclasses.asdict(r)})


def _summary(counters: dict[str, PortCounters], out: TextIO) -> None:
    for name, c in counters.items():
        print(f"{name}: {json.dumps(c.as_dict())}", file=out)


async def record(
    sensors: list[SensorConfig],
    out_path: Path,
    seconds: float | None,
    echo: TextIO | None = None,
) -> dict[str, PortCounters]:
    """Record every framed line of the given ports into `out_path` until time is up or Ctrl-C."""
    with NmeaLogWriter(out_path) as rec:
        async with SensorHub(sensors, on_line=rec) as hub:
            if echo is not None:
                hub.add_listener(lambda r: print(reading_json(r), file=echo, flush=True))
            log.info("recording %d port(s) into %s", len(sensors), out_path)
            try:
                await asyncio.sleep(math.inf if seconds is None else seconds)
            finally:
                # Also on Ctrl-C: every line is already flushed, say how many.
                log.info("recorded %d lines into %s", rec.written, out_path)
            return hub.counters()


async def replay(
    path: Path, speed: float | None, out: TextIO, *, repeat: bool = False
) -> tuple[dict[str, PortCounters], dict[str, int], str | None]:
    """Replay a log, printing each reading as a JSON line; the counters, the formats seen,
    and why lines were dropped (None when none was)."""
    src = ReplaySource(path, lambda r: print(reading_json(r), file=out), speed=speed, repeat=repeat)
    await src.run()
    counters = src.counters()
    return counters, src.detected, describe_drops(counters, src.skipped)


def cmd_record(args: argparse.Namespace) -> int:
    """CLI handler of `nmea record` (--config and/or --port, --out, --seconds, --print)."""
    try:
        sensors = list(load_settings(args.config).sensors) if args.config else []
        if args.port:
            sensors.append(SensorConfig(name=args.name, port=args.port, baudrate=args.baudrate))
    except (ConfigError, ValueError) as exc:
        print(exc, file=sys.stderr)
        return 2
    if not sensors:
        print("no [[sensors]] to record (give --config or --port)", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    echo = sys.stdout if args.print else None
    try:
        counters = asyncio.run(record(sensors, args.out, args.seconds, echo))
    except KeyboardInterrupt:
        return 130
    except OSError as exc:
        print(f"cannot record into {args.out}: {exc}", file=sys.stderr)
        return 1
    print(f"{args.out}: {time.monotonic() - t0:.0f} s recorded", file=sys.stderr)
    _summary(counters, sys.stderr)
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """CLI handler of `nmea replay` (log, --speed or --fast, --repeat)."""
    speed = None if args.fast else args.speed
    try:
        counters, detected, drops = asyncio.run(
            replay(args.log, speed, sys.stdout, repeat=args.repeat)
        )
    except KeyboardInterrupt:
        return 130
    except (OSError, ValueError) as exc:
        print(f"cannot replay {args.log}: {exc}", file=sys.stderr)
        return 1
    print(f"{args.log}: detected {describe_formats(detected)}", file=sys.stderr)
    if drops is not None:
        print(f"{args.log}: {drops}", file=sys.stderr)
    _summary(counters, sys.stderr)
    return 0

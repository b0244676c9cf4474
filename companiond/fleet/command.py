"""`companiond fleet run`: plan or read the split, supervise it, print and write the summary."""

from __future__ import annotations

import asyncio
import json
import math
import sys
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shapely.geometry import LineString, Point
from shapely.geometry.base import BaseGeometry

from companiond.config import ConfigError, Settings, load_settings
from companiond.coverage.geometry import CoverageError, LocalFrame
from companiond.fleet.model import Assignment, FleetError, TransitFn, WaterFn, assign, straight
from companiond.fleet.supervisor import Supervisor, SupervisorRefusedError
from companiond.fleet.survey_plan import pieces_from_file, pieces_from_plan


@dataclass(frozen=True, slots=True)
class FleetRun:
    """What `fleet run` was given."""

    boats: list[str]
    water: Path | None = None
    plan: Path | None = None
    config: Path | None = None
    survey: str | None = None
    split: str = "path"
    spacing: float | None = None
    margin: float = 0.0
    angle: float | None = None
    turn_radius: float = 0.0
    starts: Sequence[tuple[float, float]] = ()
    speed: float = 3.0
    swath: float | None = None
    summary: Path | None = None
    view: bool = True
    forcemap_out: Path | None = None
    logs: Sequence[Path] = ()
    send_forcemap: bool = False
    forcemap: Path | None = None  # a force map whose current the re-plan balances against


def _say(msg: str) -> None:
    print(f"fleet: {msg}", file=sys.stderr, flush=True)


@dataclass
class Prepared:
    """The assignment to fly and what the summary scores it against."""

    assignment: Assignment
    region: BaseGeometry | None  # local (east, north) metres of `frame`, or None
    frame: LocalFrame | None
    swath_m: float | None
    transit: TransitFn
    water: WaterFn | None = None  # whether a point (north, east) is on the transits' water


def prepare(run: FleetRun, settings: Settings) -> Prepared:
    """The split survey as an assignment (planned from the water, or read from a plan)."""
    boats = [b.strip() for b in run.boats if b.strip()]
    if not boats:
        raise FleetError("--boats needs at least one boat id")
    token = uuid.uuid4().hex[:6]
    fleet = settings.fleet
    if run.plan is not None:
        pieces = pieces_from_file(run.plan)
        if len(pieces) != len(boats):
            raise FleetError(f"{run.plan} has {len(pieces)} pieces for {len(boats)} boats")
        survey = run.survey or run.plan.stem
        a = assign(survey, pieces[0].waypoints[0], run.speed, boats, pieces,
                   max_piece_m=fleet.max_piece_m, run=token)  # fmt: skip
        return Prepared(a, None, None, None, straight)
    if run.water is None or run.spacing is None:
        raise FleetError("give WATER.geojson and --spacing, or --plan FILE")
    from companiond.coverage.geometry import read_geojson, water_from_geojson
    from companiond.coverage.plan import plan_lake
    from companiond.coverage.transit import Transits

    try:
        geom = water_from_geojson(read_geojson(run.water), str(run.water))
        plan = plan_lake(
            geom,
            spacing=run.spacing,
            margin=run.margin,
            angle=run.angle,
            turn_radius=run.turn_radius,
            starts=run.starts,
            boats=len(boats),
            split="area" if run.split == "area" else "path",
            speed=run.speed,
            swath=run.swath,
            progress=lambda m: _say(f"plan: {m}"),
        )
    except CoverageError as exc:
        raise FleetError(str(exc)) from None
    pieces = pieces_from_plan(plan)
    survey = run.survey or run.water.stem
    origin = plan.frame.origin
    a = assign(survey, (origin.lat, origin.lon), run.speed, boats, pieces,
               max_piece_m=fleet.max_piece_m, run=token)  # fmt: skip
    a.notes += plan.notes
    transits = Transits(
        plan.region, radius=run.turn_radius, clearance=min(run.turn_radius, run.spacing / 2)
    )
    transit = _water_transit(a, plan.frame, transits)
    return Prepared(
        a, plan.region, plan.frame, plan.swath_m, transit, _on_water(a, plan.frame, transits)
    )


def _water_transit(a: Assignment, frame: LocalFrame, transits: Any) -> TransitFn:
    """Transits on the water (around islands), in the assignment's (north, east) metres."""
    ned = a.frame

    def go(p: tuple[float, float], q: tuple[float, float]) -> list[tuple[float, float]]:
        pe = frame.point_to_local(*ned.to_geodetic(*p))
        qe = frame.point_to_local(*ned.to_geodetic(*q))
        try:
            xy = transits.path(pe, qe)
        except CoverageError:
            return [p, q]  # off the water (a launch ramp): straight
        out = [ned.to_ned(*ll) for ll in frame.to_lat_lon(xy)]
        return [p, *out[1:-1], q]

    return go


def _on_water(a: Assignment, frame: LocalFrame, transits: Any) -> WaterFn:
    """Whether a point (the assignment's north, east) lies where the transits go (the water
    less their clearance from the shore)."""
    ned = a.frame

    def on(p: tuple[float, float]) -> bool:
        x, y = frame.point_to_local(*ned.to_geodetic(*p))
        return bool(transits.domain.covers(Point(x, y)))

    return on


def summary(sup: Supervisor, prep: Prepared) -> dict[str, Any]:
    """Per boat: lanes, length, time, max error; the survey: lanes done and swept coverage."""
    a = sup.a
    f = a.frame
    boats = {}
    for bid, boat in a.boats.items():
        lv = sup.live[bid]
        lanes = sorted({u for p in boat.pieces if p.state == "done" for u in p.units if u >= 0})
        flown = sum(p.done_m(f) for p in boat.pieces if p.state not in ("refused",))
        t = (
            None
            if lv.first_run_mono is None or lv.last_done_mono is None
            else round(lv.last_done_mono - lv.first_run_mono, 1)
        )
        boats[bid] = {
            "status": boat.status,
            "reason": boat.reason,
            "lanes": len(lanes),
            "flown_m": round(flown, 1),
            "time_s": t,
            "max_xte_m": round(lv.max_xte_m, 2),
            "pieces": [p.id for p in boat.pieces],
        }
    out: dict[str, Any] = {
        "survey": a.survey,
        "lanes": a.units,
        "lanes_done": len(a.units_done()),
        "complete": len(a.units_done()) == a.units,
        "boats": boats,
        "replans": [r.as_dict() for r in a.replans],
        "notes": a.notes,
        # Failed boats in the water, and the work left unflown near them.
        "obstacles": [o.as_dict() for o in a.obstacles.values()],
        "left_near": a.left_near,
    }
    if prep.region is not None and prep.frame is not None and prep.swath_m is not None:
        from companiond.coverage.route import raster_coverage

        lines = []
        for track in sup.tracks().values():
            xy = [prep.frame.point_to_local(*f.to_geodetic(n, e)) for n, e in track]
            if len(xy) >= 2:
                lines.append(LineString(xy))
        cov = raster_coverage(lines, prep.region, prep.swath_m)
        out["swept_coverage"] = round(cov, 4) if math.isfinite(cov) else None
        out["swept_note"] = "from the telemetry heard (about 1 point a second)"
    return out


def text(s: dict[str, Any]) -> str:
    """The summary for people."""
    rows = [
        f"survey {s['survey']}: {s['lanes_done']}/{s['lanes']} lanes done"
        + (f", swept {100 * s['swept_coverage']:.1f} %" if s.get("swept_coverage") else "")
    ]
    for bid, b in s["boats"].items():
        t = "-" if b["time_s"] is None else f"{b['time_s']:.0f} s"
        why = f" ({b['reason']})" if b["reason"] else ""
        rows.append(
            f"  {bid}: {b['status']}{why}; {b['lanes']} lanes, {b['flown_m']:.0f} m, {t}, "
            f"max error {b['max_xte_m']:.2f} m"
        )
    rows += [f"  re-plan: {r['boat']} ({r['reason']}) -> {r['moved_m']}" for r in s["replans"]]
    rows += [f"  note: {n}" for n in s["notes"]]
    return "\n".join(rows)


class _View:
    """Redraws the live view in place on a terminal; a line block every 10 s otherwise."""

    def __init__(self) -> None:
        self.tty = sys.stdout.isatty()
        self.lines = 0
        self.last = -math.inf

    def __call__(self, block: str) -> None:
        now = time.monotonic()
        if self.tty:
            up = f"\x1b[{self.lines}F\x1b[J" if self.lines else ""
            sys.stdout.write(up + block + "\n")
            sys.stdout.flush()
            self.lines = block.count("\n") + 1
        elif now - self.last >= 10.0:
            print(block, flush=True)
            self.last = now


def run_command(run: FleetRun) -> int:
    """`companiond fleet run`; 0 when every lane is done, 1 when some could not be, 2 on an
    error before the start, 3 when another supervisor holds the survey."""
    try:
        settings = load_settings(run.config)
    except ConfigError as exc:
        print(f"fleet: {exc}", file=sys.stderr)
        return 2
    try:
        prep = prepare(run, settings)
    except FleetError as exc:
        print(f"fleet: {exc}", file=sys.stderr)
        return 2
    current = None
    if run.forcemap is not None:
        from companiond.fleet.forcemap import current_from_map

        try:
            current = current_from_map(run.forcemap, prep.assignment.frame)
        except FleetError as exc:
            print(f"fleet: {exc}", file=sys.stderr)
            return 2
    sup = Supervisor(
        prep.assignment,
        settings.mqtt,
        settings.fleet,
        transit=prep.transit,
        current=current,
        water=prep.water,
        say=_say,
        view=_View() if run.view else None,
        freeze_gc=True,
    )
    try:
        asyncio.run(sup.run())
    except SupervisorRefusedError as exc:
        print(f"fleet: {exc}", file=sys.stderr)
        return 3
    except FleetError as exc:
        print(f"fleet: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fleet: interrupted; the boats carry on with their missions", file=sys.stderr)
        return 130
    s = summary(sup, prep)
    if run.forcemap_out is not None and run.logs:
        s["forcemap"] = _train(run, settings, sup)
    print(text(s))
    path = run.summary or Path(f"{sup.a.survey}-summary.json")
    try:
        path.write_text(json.dumps(s, indent=1) + "\n", encoding="utf-8")
        print(f"wrote {path}")
    except OSError as exc:
        print(f"fleet: cannot write {path}: {exc.strerror or exc}", file=sys.stderr)
    return 0 if s["complete"] else 1


def _train(run: FleetRun, settings: Settings, sup: Supervisor) -> dict[str, Any]:
    from companiond.fleet.forcemap import send_forcemap, train_shared

    assert run.forcemap_out is not None
    try:
        report = train_shared(run.logs, run.forcemap_out, progress=_say)
    except FleetError as exc:
        _say(f"no shared force map: {exc}")
        return {"error": str(exc)}
    if run.send_forcemap:
        results = asyncio.run(
            send_forcemap(run.forcemap_out, list(sup.a.boats), settings.mqtt, settings.fleet)
        )
        report["sent"] = results
    return report

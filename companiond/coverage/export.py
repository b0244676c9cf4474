"""Plan files: QGroundControl `.plan`, GeoJSON, the daemon's mission JSON, and a PNG.

The `.plan` holds only simple items (one DO_CHANGE_SPEED, then NAV_WAYPOINTs), which
QGroundControl opens and the daemon's `mission.start` flies, and the water as its
`geoFence` (QGroundControl's version 2: each shore an inclusion polygon, each island an
exclusion), which `plans.read_plan` reads back as the mission's zones and the daemon gives
PX4 as its fence (`[failsafe] upload_fence`); the mission JSON is
`{"waypoints": [{"lat", "lon"}, …], "speed_m_s"}` (docs/interfaces.md). With several boats
`.plan` and `.json` write one file each, OUT-1 … OUT-K beside OUT; GeoJSON holds them all.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from companiond.coverage.geometry import CoverageError, parts
from companiond.coverage.plan import CoveragePlan

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_SURFACE_BOAT = 11
FORMATS = (".plan", ".geojson", ".json")


def boat_lat_lon(plan: CoveragePlan, boat: int) -> list[tuple[float, float]]:
    """The waypoints (lat, lon) of one boat (0-based)."""
    return plan.frame.to_lat_lon(plan.boats[boat].route.waypoints())


def _item(seq: int, command: int, params: list[Any]) -> dict[str, Any]:
    return {
        "AMSLAltAboveTerrain": None,
        "Altitude": 0,
        "AltitudeMode": 1,
        "autoContinue": True,
        "command": command,
        "doJumpId": seq,
        "frame": MAV_FRAME_GLOBAL_RELATIVE_ALT,
        "params": params,
        "type": "SimpleItem",
    }


def water_fence(plan: CoveragePlan) -> dict[str, Any]:
    """The plan's water as a QGroundControl `geoFence` (version 2): each polygon's shore an
    inclusion, each of its islands an exclusion, vertices [lat, lon] without the closing one;
    none for a pattern that sweeps no water (calibration)."""
    polygons: list[dict[str, Any]] = []
    if plan.survey:
        for poly in parts(plan.water):
            for inclusion, ring in ((True, poly.exterior), *((False, r) for r in poly.interiors)):
                pts = plan.frame.to_lat_lon(list(ring.coords)[:-1])
                polygons.append(
                    {
                        "inclusion": inclusion,
                        "polygon": [[lat, lon] for lat, lon in pts],
                        "version": 1,
                    }
                )
    return {"circles": [], "polygons": polygons, "version": 2}


def qgc_plan(
    waypoints: list[tuple[float, float]],
    speed_m_s: float,
    home: tuple[float, float] | None = None,
    fence: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """A QGroundControl plan (PX4, surface boat) of simple items; home: the launch point;
    fence: its `geoFence` (`water_fence`; none by default)."""
    items = [_item(1, MAV_CMD_DO_CHANGE_SPEED, [1, speed_m_s, -1, 0, 0, 0, 0])]
    for i, (lat, lon) in enumerate(waypoints):
        items.append(_item(i + 2, MAV_CMD_NAV_WAYPOINT, [0, 0, 0, None, lat, lon, 0]))
    home = home if home is not None else waypoints[0]
    return {
        "fileType": "Plan",
        "geoFence": fence or {"circles": [], "polygons": [], "version": 2},
        "groundStation": "QGroundControl",
        "mission": {
            "cruiseSpeed": speed_m_s,
            "firmwareType": MAV_AUTOPILOT_PX4,
            "globalPlanAltitudeMode": 1,
            "hoverSpeed": speed_m_s,
            "items": items,
            "plannedHomePosition": [home[0], home[1], 0],
            "vehicleType": MAV_TYPE_SURFACE_BOAT,
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }


def _home(plan: CoveragePlan, boat: int) -> tuple[float, float] | None:
    start = plan.boats[boat].start
    return None if start is None else plan.frame.to_lat_lon([start])[0]


def mission_json(waypoints: list[tuple[float, float]], speed_m_s: float) -> dict[str, Any]:
    """The daemon's mission JSON."""
    return {
        "waypoints": [{"lat": lat, "lon": lon} for lat, lon in waypoints],
        "speed_m_s": speed_m_s,
    }


def feature_collection(plan: CoveragePlan) -> dict[str, Any]:
    """A GeoJSON FeatureCollection: one LineString per boat, with its figures."""
    feats = []
    for i, b in enumerate(plan.boats):
        coords = [[lon, lat] for lat, lon in boat_lat_lon(plan, i)]
        feats.append(
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": coords},
                "properties": {"boat": i + 1, **b.stats.as_dict(), "kind": plan.kind},
            }
        )
    return {"type": "FeatureCollection", "features": feats}


def output_paths(out: Path, boats: int) -> list[Path]:
    """Where the files go: OUT itself, or OUT-1 … OUT-K for `.plan`/`.json` with K boats."""
    suffix = out.suffix.lower()
    if suffix not in FORMATS:
        raise CoverageError(
            f"{out}: the output format follows the extension: one of {', '.join(FORMATS)}"
        )
    if boats == 1 or suffix == ".geojson":
        return [out]
    return [out.with_name(f"{out.stem}-{k + 1}{out.suffix}") for k in range(boats)]


def write_plan(plan: CoveragePlan, out: Path) -> list[Path]:
    """Write the plan in OUT's format; the paths written."""
    paths = output_paths(out, len(plan.boats))
    suffix = out.suffix.lower()
    docs: list[dict[str, Any]]
    if suffix == ".geojson":
        docs = [feature_collection(plan)]
    elif suffix == ".plan":
        fence = water_fence(plan)
        docs = [
            qgc_plan(boat_lat_lon(plan, k), plan.speed_m_s, _home(plan, k), fence)
            for k in range(len(plan.boats))
        ]
    else:
        docs = [mission_json(boat_lat_lon(plan, k), plan.speed_m_s) for k in range(len(plan.boats))]
    for path, doc in zip(paths, docs, strict=True):
        try:
            path.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n", encoding="utf-8")
        except OSError as exc:
            raise CoverageError(f"{path}: cannot write: {exc.strerror or exc}") from None
    return paths


def plot_plan(plan: CoveragePlan, out: Path) -> None:
    """Draw the water, the swept region and each boat's route into a PNG."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 8), layout="constrained")
    ax = fig.subplots()
    for poly in parts(plan.water):
        x, y = poly.exterior.xy
        ax.fill(x, y, color="#cfe8ff", zorder=0)
        for ring in poly.interiors:
            xi, yi = ring.xy
            ax.fill(xi, yi, color="#d9c9a3", zorder=1)
    colors = ("tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple", "tab:brown")
    for i, b in enumerate(plan.boats):
        xy = b.route.xy
        ax.plot(xy[:, 0], xy[:, 1], lw=0.6, color=colors[i % len(colors)], label=f"boat {i + 1}")
        ax.plot(*xy[0], "o", color=colors[i % len(colors)])
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.legend(loc="best")
    s = plan.summary()
    cov = "" if s["coverage"] is None else f", coverage {100 * s['coverage']:.1f}%"
    ax.set_title(f"{plan.kind}: {s['total_m'] / 1000:.2f} km{cov}")
    try:
        fig.savefig(out, dpi=120)
    except OSError as exc:
        raise CoverageError(f"{out}: cannot write the plot: {exc.strerror or exc}") from None

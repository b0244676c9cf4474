"""The survey product's costs: gridding a day of soundings, and the boat's live update.

1. `survey grid` on one million soundings (a day of a 10 Hz sonar: 300 km of lanes 3 m
   apart over a square kilometre of the simulated bed) at a 1 m cell: the grid and its
   GeoTIFF, wall time and peak memory (tracemalloc: numpy's arrays are counted), against
   the plainest binning of the same soundings (`numpy.histogram2d` of sums and counts, no
   footprint) measured in the same run. Budget: 30 s and 1 GB on this 2-core machine.
2. The live coverage update on the boat (`LiveSurvey.on_reading`: the sounding record and
   the footprint stamped into the corridor raster) per sounding, against building the same
   record alone. Budget: 0.5 ms per sounding.

Run: .venv/bin/python bench/survey.py [--quick]   (--quick: 100 000 soundings, 20 000 updates)
"""

from __future__ import annotations

import argparse
import asyncio
import math
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

from companiond import geo
from companiond.config import SurveyConfig
from companiond.control.mission import Mission
from companiond.sensors.readings import Depth
from companiond.sim.environment import Bathymetry
from companiond.state import VehicleState
from companiond.survey import grid as gr
from companiond.survey.live import LiveSurvey
from companiond.survey.soundings import Soundings

ORIGIN = geo.Origin(34.05, -81.21)


def day_of_soundings(count: int, side_m: float = 1000.0) -> Soundings:
    """`count` soundings 0.3 m apart on north-south lanes over a square of the sim's bed."""
    step = 0.3
    per_lane = int(side_m / step)
    lanes = math.ceil(count / per_lane)
    spacing = side_m / max(lanes, 1)
    k = np.arange(count)
    lane, along = k // per_lane, (k % per_lane) * step
    n = np.where(lane % 2 == 0, along, side_m - along) - side_m / 2
    e = lane * spacing - side_m / 2
    rng = np.random.default_rng(0)
    depth = Bathymetry(seed=1).depth_many(n, e) + 0.05 * rng.standard_normal(count)
    lat, lon = ORIGIN.to_geodetic_many(n, e)
    z = np.zeros(count)
    return Soundings(
        t=1.8e9 + k * 0.1,
        lat=np.asarray(lat),
        lon=np.asarray(lon),
        depth_m=depth,
        raw_m=depth - 0.3,
        heading_deg=z,
        sog_m_s=z + 3.0,
        yaw_rate_deg_s=z,
        leg=lane.astype(np.int64),
        xte_m=z,
        flags=np.zeros(count, dtype=np.uint8),
    )


def measure(fn: Any) -> tuple[float, float]:
    """Wall seconds and peak traced MB of one call."""
    tracemalloc.start()
    t0 = time.perf_counter()
    fn()
    dt = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return dt, peak / 1e6


def bench_grid(count: int) -> None:
    """Grid `count` soundings at 1 m and write the GeoTIFF; the histogram2d baseline."""
    s = day_of_soundings(count)
    epsg, x, y = gr.accepted_xyz(s)
    d = s.depth_m

    def baseline() -> None:
        bins = (
            np.arange(math.floor(x.min()), math.ceil(x.max()) + 1.0),
            np.arange(math.floor(y.min()), math.ceil(y.max()) + 1.0),
        )
        sums, _, _ = np.histogram2d(x, y, bins, weights=d)
        counts, _, _ = np.histogram2d(x, y, bins)
        with np.errstate(invalid="ignore"):
            _ = sums / counts

    with tempfile.TemporaryDirectory() as tmp:

        def product() -> None:
            grid = gr.make_grid(s, gr.GridParams(cell_m=1.0))
            gr.write_geotiff(grid, Path(tmp) / "grid.tif")

        b_t, b_mb = measure(baseline)
        p_t, p_mb = measure(product)
    print(
        f"grid {count:,} soundings at 1 m (EPSG:{epsg}): {p_t:.2f} s, peak {p_mb:.0f} MB "
        f"(budget 30 s, 1000 MB); baseline histogram2d {b_t:.2f} s, {b_mb:.0f} MB; "
        f"ratio {p_t / b_t:.1f}x time, {p_mb / max(b_mb, 1e-9):.1f}x memory",
        flush=True,
    )


def bench_live(updates: int) -> None:
    """Per-sounding cost of the live update on a 1 km survey's corridor."""
    side = 1000.0
    spacing = 3.0
    pts: list[tuple[float, float]] = []
    for k in range(int(side / spacing)):
        a, b = (0.0, side) if k % 2 == 0 else (side, 0.0)
        pts += [(a, k * spacing), (b, k * spacing)]
    wps = [ORIGIN.to_geodetic(n, e) for n, e in pts]
    mission = Mission.from_waypoints(wps, speed_m_s=3.0, max_waypoints=1000, origin=ORIGIN)
    mission.start()
    clock = [0.0]
    pos = [0.0, 0.0]

    def snapshot() -> VehicleState:
        lat, lon = ORIGIN.to_geodetic(pos[0], pos[1])
        return VehicleState(
            t=clock[0], lat=lat, lon=lon, v_north_m_s=3.0, v_east_m_s=0.0, heading_rad=0.0,
            flight_mode="OFFBOARD", armed=True, position_t=clock[0],
        )  # fmt: skip

    class Sink:
        n = 0

        def write(self, record: Any) -> None:
            self.n += 1

    survey = LiveSurvey(SurveyConfig(), snapshot, clock=lambda: clock[0])
    survey.recorder = Sink()
    t0 = time.perf_counter()
    asyncio.run(survey.begin(mission, "bench"))
    setup = time.perf_counter() - t0
    readings = [Depth(6.0, 0.1 * i, "sonar", 0.3, sentence="DPT") for i in range(updates)]

    def live() -> None:
        for i, r in enumerate(readings):
            clock[0] = r.t
            pos[0] = (0.3 * i) % side
            survey.on_reading(r)

    def baseline() -> None:
        sink = Sink()
        for r in readings:
            sink.write({"type": "sounding", "t": r.t, "mono": r.t, "depth_m": r.depth_m,
                        "offset_m": r.offset_m, "datum": r.datum, "sentence": r.sentence,
                        "port": r.port})  # fmt: skip

    # Timed without tracemalloc, which slows every Python allocation.
    t0 = time.perf_counter()
    baseline()
    b_t = time.perf_counter() - t0
    t0 = time.perf_counter()
    live()
    l_t = time.perf_counter() - t0
    per = 1e3 * l_t / updates
    print(
        f"live update: {per:.3f} ms per sounding over {updates:,} (budget 0.5 ms); "
        f"the record alone {1e3 * b_t / updates:.4f} ms; ratio {l_t / b_t:.0f}x; "
        f"corridor set-up {setup:.2f} s once per mission "
        f"({survey.coverage.target.size if survey.coverage else 0:,} cells)",
        flush=True,
    )


def main() -> None:
    """Both benches."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="100 000 soundings, 20 000 updates")
    args = p.parse_args()
    bench_grid(100_000 if args.quick else 1_000_000)
    bench_live(20_000 if args.quick else 100_000)


if __name__ == "__main__":
    main()

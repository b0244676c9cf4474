"""The one-command demo: a planned survey flown by two simulated boats, and its report."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
from shapely.geometry import LineString, Point

from companiond import geo
from companiond.analysis.demo import (
    DEFAULT_ORIGIN,
    FULL_POND,
    MARGIN_M,
    QUICK_POND,
    demo_lookahead_m,
    pond_water,
    sim_turn_radius_m,
    through_cancels,
    unless_daemon_ends,
)
from companiond.analysis.evaluate import Track
from companiond.analysis.report import off_plan, survey_track
from companiond.control.guidance import GuidanceParams
from companiond.coverage.export import boat_lat_lon
from companiond.coverage.plan import plan_lake

DEMO_TIMEOUT_S = 300.0


def _path_without_mosquitto() -> str:
    """PATH with the interpreter's folder and the basics, and no mosquitto on it."""
    keep = [str(Path(sys.executable).parent), "/usr/bin", "/bin"]
    path = os.pathsep.join(keep)
    if shutil.which("mosquitto", path=path):
        pytest.skip("mosquitto is in /usr/bin here: cannot hide it from the PATH")
    return path


def _demo(out: Path, *extra: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PATH": _path_without_mosquitto(), "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "companiond", "demo", "--quick", "--out", str(out), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )


def _stop(proc: subprocess.Popen[str]) -> None:
    """When a test fails early: Ctrl-C the demo, then kill it, so that nothing is left."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


def _descendants(proc: subprocess.Popen[str]) -> dict[int, float]:
    try:
        return {c.pid: c.create_time() for c in psutil.Process(proc.pid).children(recursive=True)}
    except psutil.Error:
        return {}


def _alive(seen: dict[int, float]) -> list[str]:
    """The processes seen as children that still run (the same pid and start time)."""
    out = []
    for pid, created in seen.items():
        try:
            p = psutil.Process(pid)
            if p.create_time() == created and p.status() != psutil.STATUS_ZOMBIE:
                out.append(f"{pid}: {' '.join(p.cmdline())}")
        except psutil.Error:
            continue
    return out


def test_the_ponds_are_planned_around_their_island() -> None:
    for pond in (QUICK_POND, FULL_POND):
        water = pond_water(pond)
        assert len(water.interiors) == 1
        assert water.is_valid
        plan = plan_lake(
            water,
            spacing=pond.spacing_m,
            margin=MARGIN_M,
            turn_radius=sim_turn_radius_m(3.0),
            swath=pond.swath_m,
            starts=[DEFAULT_ORIGIN],
        )
        o = geo.Origin(*DEFAULT_ORIGIN)
        route = LineString([o.to_ned(lat, lon)[::-1] for lat, lon in boat_lat_lon(plan, 0)])
        island = LineString([o.to_ned(lat, lon)[::-1] for lon, lat in water.interiors[0].coords])
        assert route.distance(island) > MARGIN_M - 0.5  # it keeps its margin off the island
        assert plan.coverage > 0.95
        # The boats start at the origin: on the water, not ashore.
        assert water.contains(Point(DEFAULT_ORIGIN[1], DEFAULT_ORIGIN[0]))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_quick_pond_flown_headless_keeps_both_boats_on_the_water(
    seed: int, tmp_path: Path
) -> None:
    # bench/demo_turns.py: the demo's plan flown in-process (the sim's MISSION mode, and
    # the daemon's ControlLoop in reactive mode on the in-process hull), scored as the
    # report scores it.
    bench = str(Path(__file__).resolve().parents[1] / "bench")
    if bench not in sys.path:
        sys.path.insert(0, bench)
    import demo_turns

    plan, water, wps = demo_turns.plan_for(QUICK_POND, None)
    radius = sim_turn_radius_m(demo_turns.SPEED)
    assert plan.extra["tightest_turn_m"] >= 0.94 * radius  # sampled arcs of the radius
    o = geo.Origin(*DEFAULT_ORIGIN)
    ned = [o.to_ned(lat, lon) for lat, lon in wps]
    auto = demo_turns.fly_mission(demo_turns.sim_world(seed, 7.0, 0.5), ned, 10.0)
    comp = demo_turns.fly_companiond(
        demo_turns.sim_world(seed, 7.0, 0.5),
        ned,
        10.0,
        guidance=GuidanceParams(lookahead_m=demo_lookahead_m(demo_turns.SPEED)),  # the demo's
        seed=seed,
    )
    # Measured: companiond never left the water; the autopilot alone by up to 0.97 m (seed 2).
    assert demo_turns.ashore_m(comp, water) == 0.0
    assert demo_turns.ashore_m(auto, water) < 1.5
    # The claim of the demo, on every seed, scored as the report scores it. Measured on the
    # real loop: max 0.65-1.09 m against 3.52-3.87 m; swept 99.8-100 % against 98.6-99.4 %.
    a = demo_turns.score("autopilot", auto, plan, water, wps, tmp_path).figures()
    c = demo_turns.score("companiond", comp, plan, water, wps, tmp_path).figures()
    assert c["max_xte_m"] < 0.5 * a["max_xte_m"]
    assert c["swept_pct"] > a["swept_pct"]


def test_survey_track_leaves_out_the_approach_and_off_plan_counts_every_excursion() -> None:
    legs = [((0.0, 0.0), (50.0, 0.0)), ((50.0, 0.0), (50.0, 20.0))]
    # From a start 10 m west of the first waypoint, then up the first line 2 m off it,
    # then a loop 8 m beyond the corner, then the second line.
    pts = [(float(i), 0.0, -10.0 + i) for i in range(10)]
    pts += [(10.0 + i, 5.0 * i, 2.0) for i in range(11)]
    pts += [(30.0, 58.0, 0.0), (31.0, 50.0, 10.0), (32.0, 50.0, 19.0)]
    track = survey_track(legs, (0.0, -10.0), pts)
    assert track.t[0] == 7.0  # the approach is not scored: it ends 3 m from the first waypoint
    assert set(track.leg) == {0, 1}
    d = off_plan(legs, track)
    assert d.max() == pytest.approx(8.0)  # the loop past the corner counts in full
    assert np.median(d) == pytest.approx(2.0)
    assert len(off_plan(legs, Track(legs=dict(enumerate(legs))))) == 0


def test_a_bad_broker_port_is_refused_with_a_message() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "companiond.mqtt.broker", "70000"],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert r.returncode == 2
    assert "port must be 1-65535" in r.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--wind", "-5"], "wind_m_s = -5.0: expected a number in [0.0, 60.0]"),
        (["--current", "9"], "current_m_s = 9.0: expected a number in [0.0, 5.0]"),
        (["--wind-from", "nan"], "--wind-from = nan: expected a direction in degrees"),
        (["--forcemap", "/nonexistent/map.skops"], "/nonexistent/map.skops: cannot read the map"),
    ],
)
def test_bad_weather_is_refused_before_anything_starts(
    tmp_path: Path, args: list[str], message: str
) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "companiond", "demo", "--quick", "--out", str(tmp_path), *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert r.returncode == 2
    assert f"demo: {message}" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "autopilot").exists()


async def test_demo_gives_up_when_the_daemon_stops_first() -> None:
    import asyncio

    async def daemon_that_exits() -> int:
        return 1

    run_task = asyncio.create_task(daemon_that_exits())
    with pytest.raises(RuntimeError, match="the daemon stopped during the mission"):
        await unless_daemon_ends(run_task, asyncio.Event().wait(), "during the mission")


async def test_a_boats_hold_finishes_however_often_the_demo_is_cancelled() -> None:
    import asyncio

    finished = asyncio.Event()

    async def hold() -> str:
        await asyncio.sleep(0.2)
        finished.set()
        return "held"

    waiter = asyncio.create_task(through_cancels(asyncio.ensure_future(hold())))
    for _ in range(3):  # Ctrl-C cancels the demo, the demo each flight, and so on
        await asyncio.sleep(0.02)
        waiter.cancel()
    with pytest.raises(asyncio.CancelledError):
        await waiter
    assert finished.is_set()  # the hold ran to its end before the cancellation went on
    assert await through_cancels(asyncio.ensure_future(hold())) == "held"


def _finite_figures(summary: dict[str, dict[str, float]]) -> None:
    for boat, figures in summary.items():
        for key, value in figures.items():
            assert value is not None, f"{boat} {key}"
            assert math.isfinite(value), f"{boat} {key} = {value}"


@pytest.mark.timeout(DEMO_TIMEOUT_S + 60)
def test_quick_demo_without_mosquitto_reports_both_boats(tmp_path: Path) -> None:
    out = tmp_path / "report"
    proc = _demo(out)
    seen: dict[int, float] = {}
    try:
        while proc.poll() is None:
            seen.update(_descendants(proc))
            time.sleep(0.5)
    finally:
        _stop(proc)
    text = proc.communicate()[0]
    assert proc.returncode == 0, text[-3000:]
    assert "embedded MQTT broker on 127.0.0.1:" in text  # not mosquitto: it is off the PATH
    assert len(seen) >= 3, seen  # the broker and two sims, at least
    assert _alive(seen) == []
    index = out / "index.html"
    assert text.strip().splitlines()[-1] == str(index.resolve())
    # The daemon's line per leg goes to the log file the report links, not the terminal.
    assert " INFO " not in text
    assert "companiond.boat.flight: flight ready" in (out / "demo.log").read_text()
    page = index.read_text()
    # Nothing to fetch: every image inline, no address off this folder.
    assert len(re.findall(r'src="data:image/png;base64,', page)) == 3
    assert not re.search(r'(src|href)="(https?:)?//', page)
    for link in re.findall(r'href="([^"]+)"', page):
        assert (out / link).exists(), link
    summary = json.loads((out / "summary.json").read_text())
    _finite_figures(summary)
    auto, comp = summary["autopilot alone"], summary["companiond"]
    # The point: on the same plan and weather, companiond holds the plan closer than
    # the autopilot alone, worst case included.
    for key in ("max_xte_m", "p95_xte_m", "mean_xte_m"):
        assert comp[key] < auto[key], key
    # And it sweeps more of the pond with the same plan (a 9 m swath on 8 m lanes).
    assert comp["swept_pct"] > auto["swept_pct"]
    # Both ended holding, on their own truth logs.
    for sub in ("autopilot", "companiond"):
        last = json.loads((out / sub / "truth.jsonl").read_text().splitlines()[-1])
        assert last["mode"] == "HOLD"


@pytest.mark.timeout(240)
def test_ctrl_c_holds_both_boats_and_leaves_no_process(tmp_path: Path) -> None:
    out = tmp_path / "report"
    proc = _demo(out)
    seen: dict[int, float] = {}
    flying = dict.fromkeys(("autopilot", "companiond"), False)
    deadline = time.monotonic() + 120.0
    while not all(flying.values()) and proc.poll() is None and time.monotonic() < deadline:
        seen.update(_descendants(proc))
        for sub in flying:
            truth = out / sub / "truth.jsonl"
            if truth.exists():
                flying[sub] = any(m in truth.read_text() for m in ('"MISSION"', '"OFFBOARD"'))
        time.sleep(0.5)
    try:
        assert all(flying.values()), flying
        time.sleep(3.0)  # well under way
        seen.update(_descendants(proc))
        proc.send_signal(signal.SIGINT)
        text = proc.communicate(timeout=60)[0]
    finally:
        _stop(proc)
    assert proc.returncode == 130, text[-3000:]
    assert "every boat to HOLD" in text
    assert "Traceback" not in text
    assert _alive(seen) == []
    for sub in flying:
        last = json.loads((out / sub / "truth.jsonl").read_text().splitlines()[-1])
        assert last["mode"] == "HOLD", sub


@pytest.mark.timeout(120)
def test_a_sigkilled_demo_leaves_no_child_behind(tmp_path: Path) -> None:
    proc = _demo(tmp_path / "report")
    seen: dict[int, float] = {}
    deadline = time.monotonic() + 90.0
    try:
        # The broker and both sims up: kill the demo outright, with no chance to clean up.
        while len(seen) < 3 and proc.poll() is None and time.monotonic() < deadline:
            seen.update(_descendants(proc))
            time.sleep(0.2)
        assert len(seen) >= 3, seen
        proc.kill()
        proc.communicate(timeout=30)
    finally:
        _stop(proc)
    assert proc.returncode == -signal.SIGKILL
    # Each child was told by the kernel (PR_SET_PDEATHSIG) and is gone within moments.
    end = time.monotonic() + 10.0
    while _alive(seen) and time.monotonic() < end:
        time.sleep(0.2)
    assert _alive(seen) == []

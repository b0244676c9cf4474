"""The shore page in a real headless Chromium (Playwright), against the simulated boat,
`companiond run` and a real mosquitto with a WebSockets listener and accounts.

One rig for the module (broker, sim, daemon, page server, browser); the tests run in order
and share it: the operator's page sees the boat, starts a mission from a dropped GeoJSON,
aborts it to HOLD, sees a GPS loss in the failsafe panel; a view-only account sees no
controls and the broker refuses its commands; every request went to the page's origin or
the broker; the page's heap stays bounded under three boats at 10 Hz.

Python Playwright (pip `playwright`: its wheel carries its own driver, and the browser is
Debian's /usr/bin/chromium; nothing is downloaded). Skipped, with the reason, where
chromium, the playwright package or mosquitto is missing; `.ci/run` installs them.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiomqtt
import pytest
import pytest_asyncio

from companiond import geo
from companiond.dashboard.server import DashboardServer
from tests.daemon.broker import EMBEDDED, REPO, Broker
from tests.support.net import free_tcp_port
from tests.support.sim import SimProcess, sim_process

CHROMIUM = os.environ.get("COMPANIOND_CHROMIUM", "/usr/bin/chromium")
# The flags the issue asks for; Playwright adds --headless and --no-sandbox itself (headless,
# chromium_sandbox=False) and the fresh profile comes from launch_persistent_context.
CHROMIUM_ARGS = [
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
VEHICLE = "jetyak1"  # the shipped ACL's boat
P = f"companiond/{VEHICLE}"
ORIGIN = (34.05, -81.21)  # the sim's default start
USERS = {
    "boat-jetyak1": "boat-secret",
    "operator": "op-secret",
    "dashboard": "view-secret",
    "bench": "bench-secret",
}
# The pictures in docs/ (README, docs/dashboard.md) are these screenshots; a run writes them
# into its own folder, and into docs/ only when asked (so `make test` leaves git clean).
DOCS_SHOTS = os.environ.get("COMPANIOND_DASHBOARD_SCREENSHOTS") == "1"
SOAK = os.environ.get("COMPANIOND_DASHBOARD_SOAK") == "1"
# An hour's worth instead of 10 minutes' (boat time fast): every ring buffer full.
HOUR = os.environ.get("COMPANIOND_DASHBOARD_HOUR") == "1"


def _skip_reason() -> str | None:
    if EMBEDDED:
        return "needs mosquitto (WebSockets, accounts, ACL): the embedded broker has none"
    if not (Path(CHROMIUM).is_file() and os.access(CHROMIUM, os.X_OK)):
        return f"needs Debian's chromium at {CHROMIUM} (apt-get install chromium)"
    try:
        import playwright.async_api  # noqa: F401
    except ImportError:
        return "needs the playwright package (pip install playwright; no browser download)"
    return None


_REASON = _skip_reason()
pytestmark = [
    pytest.mark.skipif(_REASON is not None, reason=_REASON or ""),
    pytest.mark.asyncio(loop_scope="module"),
    pytest.mark.timeout(1200 if SOAK else 180),
]

# The shipped ACL (systemd/mosquitto/companiond.acl: boat-jetyak1, operator, dashboard) as
# it is, and one account of the test's own after it: the synthetic boats and the fleet.
SHIPPED_ACL = REPO / "systemd" / "mosquitto" / "companiond.acl"
BENCH_ACL = """
user bench
topic write companiond/fleet/#
topic write companiond/+/telemetry
topic write companiond/+/state
topic write companiond/+/status
topic write companiond/+/soundings
"""


def point(north: float, east: float) -> list[float]:
    """GeoJSON [lon, lat] of a point `north`, `east` metres from the sim's start."""
    lat, lon = geo.Origin(*ORIGIN).to_geodetic(north, east)
    return [lon, lat]


@dataclass
class Rig:
    """Everything the module's tests share."""

    workdir: Path
    broker: Broker
    ws_url: str
    sim: SimProcess
    daemon: asyncio.subprocess.Process
    server: DashboardServer
    context: Any  # playwright BrowserContext (persistent: a fresh --user-data-dir)
    requests: list[str] = field(default_factory=list)
    websockets: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)  # uncaught errors in the page
    operator: Any = None  # the operator's Page

    def watch(self, page: Any) -> None:
        """Record every request and WebSocket the page opens."""
        page.on("request", lambda r: self.requests.append(r.url))
        page.on("websocket", lambda ws: self.websockets.append(ws.url))
        page.on("pageerror", lambda err: self.errors.append(str(err)))

    async def login(self, user: str) -> Any:
        """A new page logged in as `user`."""
        page = await self.context.new_page()
        self.watch(page)
        await page.goto(self.server.url)
        await page.fill("#username", user)
        await page.fill("#password", USERS[user])
        await page.click("[data-testid=connect]")
        await page.wait_for_selector("#main:not([hidden])", timeout=10_000)
        return page

    async def sim_mode(self) -> str:
        """The sim's own flight mode (its control socket)."""
        return str((await self.sim.status())["mode"])

    async def wait_sim_mode(self, mode: str, within_s: float) -> None:
        """Wait until the sim reports `mode`."""
        deadline = time.monotonic() + within_s
        while (now := await self.sim_mode()) != mode:
            assert time.monotonic() < deadline, f"the sim in {now}, not {mode}, after {within_s} s"
            await asyncio.sleep(0.1)


def _broker_extra(ws_port: int) -> list[str]:
    return [
        "use_username_as_clientid true",
        f"listener {ws_port} 127.0.0.1",
        "socket_domain ipv4",  # mosquitto 2.0's websockets listener binds every address otherwise
        "protocol websockets",
        "use_username_as_clientid true",
    ]


def _daemon_config(path: Path, sim: SimProcess, port: int, logs: Path) -> Path:
    path.write_text(
        f"""
[vehicle]
connection = "{sim.mavsdk_url}"

[[sensors]]
name = "sim"
port = "{sim.pty_path}"
baudrate = 115200
max_age_s = 3.0

[mqtt]
port = {port}
vehicle_id = "{VEHICLE}"
username = "boat-jetyak1"
password = "{USERS["boat-jetyak1"]}"
telemetry_hz = 10
reconnect_min_s = 0.2
reconnect_max_s = 1.0

[control]
mode = "reactive"
rate_hz = 10

[recorder]
dir = "{logs}"
""",
        encoding="utf-8",
    )
    return path


async def _wait_telemetry(port: int, within_s: float) -> None:
    async with aiomqtt.Client(
        "127.0.0.1", port, username="dashboard", password=USERS["dashboard"]
    ) as client:
        await client.subscribe(f"{P}/telemetry")
        async with asyncio.timeout(within_s):
            async for _ in client.messages:
                return


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def rig() -> AsyncIterator[Rig]:
    """Broker (TCP + WebSockets, accounts, ACL), sim, daemon, page server and Chromium."""
    from playwright.async_api import async_playwright

    workdir = Path(tempfile.mkdtemp(prefix="companiond-dashboard-"))
    acl = workdir / "acl"
    acl.write_text(SHIPPED_ACL.read_text(encoding="utf-8") + BENCH_ACL, encoding="utf-8")
    ws_port = free_tcp_port()
    broker = Broker(
        workdir, users=USERS, allow_anonymous=False, acl=acl, extra=_broker_extra(ws_port)
    )
    await broker.start()
    daemon: asyncio.subprocess.Process | None = None
    try:
        async with sim_process(seed=5, no_gusts=True, wind=6, current=0.3) as sim:
            config = _daemon_config(workdir / "companiond.toml", sim, broker.port, workdir / "logs")
            log = (workdir / "daemon.log").open("wb")
            daemon = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "companiond", "run", "--config", str(config),
                cwd=REPO, stdout=log, stderr=log,
            )  # fmt: skip
            log.close()
            await _wait_telemetry(broker.port, 60)
            ws_url = f"ws://127.0.0.1:{ws_port}"
            with DashboardServer(port=free_tcp_port(), broker=ws_url) as server:
                async with async_playwright() as pw:
                    context = await pw.chromium.launch_persistent_context(
                        str(workdir / "chromium-profile"),  # fresh: --user-data-dir
                        executable_path=CHROMIUM,
                        headless=True,
                        chromium_sandbox=False,
                        args=CHROMIUM_ARGS,
                        viewport={"width": 1400, "height": 900},
                    )
                    try:
                        yield Rig(workdir, broker, ws_url, sim, daemon, server, context)
                    finally:
                        await context.close()
    finally:
        if daemon is not None and daemon.returncode is None:
            daemon.terminate()
            try:
                await asyncio.wait_for(daemon.wait(), 15)
            except TimeoutError:
                daemon.kill()
                await daemon.wait()
        await broker.stop()
        shutil.rmtree(workdir, ignore_errors=True)


BOAT = f"[data-testid=boat][data-vid={VEHICLE}]"


async def _until(page: Any, js: str, arg: Any = None, within_ms: int = 10_000) -> None:
    """Poll a JS expression (or function of `arg`) until true. Not wait_for_function: it
    evaluates its string with eval, which the page's own Content-Security-Policy refuses."""
    deadline = time.monotonic() + within_ms / 1000
    while not await page.evaluate(js, arg):
        assert time.monotonic() < deadline, f"not true within {within_ms} ms: {js}"
        await asyncio.sleep(0.1)


async def _screenshot(rig: Rig, page: Any, name: str) -> None:
    shot = await page.screenshot(path=str(rig.workdir / name))
    assert shot.startswith(b"\x89PNG")
    assert len(shot) > 20_000  # a page, not a blank
    if DOCS_SHOTS:
        (REPO / "docs" / name).write_bytes(shot)


async def _text(page: Any, testid: str) -> str:
    return str(await page.locator(f"{BOAT} [data-testid={testid}]").inner_text())


async def _track_points(page: Any) -> int:
    return int(await page.locator(BOAT).get_attribute("data-track-points") or 0)


async def _click(page: Any, testid: str, command: str, within_s: float = 30.0) -> str:
    """Click a command button and wait for that command's new result; its text."""
    sel = f"{BOAT} [data-testid=results] li[data-command='{command}']"
    before = await page.locator(sel).count()
    await page.click(f"{BOAT} [data-testid={testid}]")
    deadline = time.monotonic() + within_s
    while True:
        items = page.locator(sel)
        if await items.count() > before and await items.first.get_attribute("data-status") in (
            "ok",
            "fail",
        ):
            return str(await items.first.inner_text())
        assert time.monotonic() < deadline, f"no result of {command} within {within_s} s"
        await asyncio.sleep(0.1)


async def _boat_moved_m(page: Any) -> float:
    return float(
        await page.evaluate(
            """vid => { const tr = window.dashboard.boats.get(vid).track;
                 if (tr.n < 2) return 0; const a = tr.idx(0);
                 return Math.hypot(tr.last(1) - tr.cols[1][a], tr.last(2) - tr.cols[2][a]); }""",
            VEHICLE,
        )
    )


async def _start_from_dropped_route(rig: Rig, page: Any) -> None:
    route = rig.workdir / "route.geojson"
    square = [(0, 0), (35, 0), (35, 35), (0, 35), (0, 5)]
    lane = [point(*p) for p in square]
    water = [point(n, e) for n, e in [(-30, -30), (-30, 70), (70, 70), (70, -30), (-30, -30)]]
    island = [point(n, e) for n, e in [(15, 15), (15, 20), (20, 20), (20, 15), (15, 15)]]
    route.write_text(
        json.dumps(
            {
                "type": "FeatureCollection",
                "features": [
                    {"type": "Feature", "properties": {"boat": 1},
                     "geometry": {"type": "LineString", "coordinates": lane}},
                    {"type": "Feature", "properties": {},
                     "geometry": {"type": "Polygon", "coordinates": [water, island]}},
                ],
            }
        ),
        encoding="utf-8",
    )  # fmt: skip
    await page.set_input_files("[data-testid=file]", str(route))
    await _until(
        page, "document.querySelector('[data-testid=loaded]').textContent.includes('1 route')"
    )
    await page.fill(f"{BOAT} .speed", "2.5")
    text = await _click(page, "start", "mission.start")
    assert text.startswith("mission.start → ok"), text


async def test_chromium_runs_with_the_flags_and_a_fresh_profile(rig: Rig) -> None:
    import psutil

    mains = [
        p.cmdline()
        for p in psutil.Process().children(recursive=True)
        if p.name().startswith("chromium") and not any(a.startswith("--type=") for a in p.cmdline())
    ]
    assert mains, "no chromium browser process under this test"
    argv = mains[0]
    assert argv[0].startswith("/usr/lib/chromium/") or argv[0] == CHROMIUM, argv[0]
    for flag in ["--headless", "--no-sandbox", *CHROMIUM_ARGS]:
        assert any(a == flag or a.startswith(flag + "=") for a in argv), (flag, argv)
    assert f"--user-data-dir={rig.workdir / 'chromium-profile'}" in argv


async def test_the_operator_sees_the_boat_and_its_track_grows(rig: Rig) -> None:
    page = rig.operator = await rig.login("operator")
    await page.wait_for_selector(BOAT, timeout=15_000)
    await _until(
        page, f"Number(document.querySelector('{BOAT}').dataset.trackPoints) > 0", within_ms=15_000
    )
    first = await _track_points(page)
    await asyncio.sleep(2.5)  # a moored boat adds a point a second
    assert await _track_points(page) > first
    # The ping's PUBACK and result showed the controls: this account may command.
    await page.wait_for_selector(f"{BOAT} [data-testid=controls]:not([hidden])", timeout=10_000)
    assert await page.locator(f"{BOAT} [data-testid=abort]").is_visible()
    assert await _text(page, "flight-mode") not in ("", "–")
    assert "sim" in await _text(page, "sensors")
    # The control mode, live: off and back (the picker starts at the mode asked for).
    assert await page.locator(f"{BOAT} [data-testid=control-mode]").input_value() == "reactive"
    await page.select_option(f"{BOAT} [data-testid=control-mode]", "off")
    assert (await _click(page, "set-mode", "control.mode")).startswith("control.mode → ok")
    await _until(page, f"() => document.querySelector('{BOAT} [data-testid=control]')"
                 ".textContent.startsWith('off')")  # fmt: skip
    await page.select_option(f"{BOAT} [data-testid=control-mode]", "reactive")
    assert (await _click(page, "set-mode", "control.mode")).startswith("control.mode → ok")
    await _until(
        page, f"() => document.querySelector('{BOAT} [data-testid=wind]').textContent.includes('±')"
    )  # the estimate's 1-sigma from telemetry


async def test_a_mission_started_from_the_page_flies_the_boat(rig: Rig) -> None:
    page = rig.operator
    await _start_from_dropped_route(rig, page)
    await rig.wait_sim_mode("OFFBOARD", 15)
    before = await _track_points(page)
    await _until(
        page,
        f"document.querySelector('{BOAT} [data-testid=flight-mode]').textContent === 'OFFBOARD'",
        within_ms=10_000,
    )
    deadline = time.monotonic() + 20
    while await _boat_moved_m(page) < 15:
        assert time.monotonic() < deadline, "the boat on the page did not move 15 m in 20 s"
        await asyncio.sleep(0.5)
    assert await _track_points(page) > before + 20
    assert "running" in await _text(page, "mission")
    # The holidays: the dropped water less what the swath swept (drawn and counted).
    assert not rig.errors, rig.errors
    await _until(page, "() => (window.dashboard.coverage?.swept_fraction || 0) > 0.01")
    cov = await page.evaluate("() => window.dashboard.coverage")
    assert 0.01 < cov["swept_fraction"] < 0.9, cov
    assert 9000 < cov["water_m2"] < 11000, cov  # the 100 m square less the 25 m² island
    assert "holidays" in await page.locator("[data-testid=coverage]").inner_text()
    assert (await _text(page, "leg")).split()[0] in ("1", "2", "3")


async def test_abort_from_the_page_gives_hold(rig: Rig) -> None:
    page = rig.operator
    assert (await _click(page, "pause", "mission.pause")).startswith("mission.pause → ok")
    await _until(page, f"() => document.querySelector('{BOAT} [data-testid=mission]')"
                 ".textContent.startsWith('paused')")  # fmt: skip
    assert (await _click(page, "resume", "mission.resume")).startswith("mission.resume → ok")
    await rig.wait_sim_mode("OFFBOARD", 10)
    text = await _click(page, "abort", "mission.abort")  # one click, no confirmation
    assert text.startswith("mission.abort → ok"), text
    await rig.wait_sim_mode("HOLD", 10)
    await _until(
        page,
        f"document.querySelector('{BOAT} [data-testid=flight-mode]').textContent === 'HOLD'",
        within_ms=10_000,
    )


async def test_a_gps_loss_shows_in_the_failsafe_panel(rig: Rig) -> None:
    page = rig.operator
    # This time from a QGroundControl .plan (sent as {"plan": ...}: the daemon reads it).
    from companiond.coverage.export import qgc_plan

    square = [(0, 0), (35, 0), (35, 35), (0, 35), (0, 5)]
    plan = rig.workdir / "square.plan"
    lat_lon = [(lat, lon) for lon, lat in (point(*p) for p in square)]
    plan.write_text(json.dumps(qgc_plan(lat_lon, 2.5)), encoding="utf-8")
    await page.set_input_files("[data-testid=file]", str(plan))
    await _until(page, "() => document.querySelector('[data-testid=loaded]').textContent"
                 ".includes('square.plan: 5 waypoints')")  # fmt: skip
    await page.select_option(f"{BOAT} [data-testid=route]", label="square.plan")
    await page.fill(f"{BOAT} .speed", "")
    text = await _click(page, "start", "mission.start")
    assert text.startswith("mission.start → ok"), text
    await rig.wait_sim_mode("OFFBOARD", 15)
    await asyncio.sleep(2.0)
    await rig.sim.freeze_gps(True)
    try:
        await _until(
            page,
            f"document.querySelector('{BOAT} [data-testid=failsafe-conditions]')"
            ".textContent.includes('position')",
            within_ms=10_000,
        )
        conditions = await _text(page, "failsafe-conditions")
        assert "position_stale" in conditions, conditions
        assert await _text(page, "failsafe-action") != "none"
        await _screenshot(rig, page, "dashboard.png")
    finally:
        await rig.sim.freeze_gps(False)
    assert (await _click(page, "abort", "mission.abort")).startswith("mission.abort → ok")
    await rig.wait_sim_mode("HOLD", 10)


async def test_a_view_only_account_has_no_controls_and_the_broker_refuses_it(rig: Rig) -> None:
    page = await rig.login("dashboard")
    await page.wait_for_selector(f"{BOAT}[data-allowed=false]", timeout=15_000)
    assert await page.locator(f"{BOAT} [data-testid=controls]").is_hidden()
    assert await page.locator("button[data-cmd], [data-testid=start]").evaluate_all(
        "els => els.every(e => e.offsetParent === null)"
    )
    # The page's own probe (a ping) was refused by the broker's ACL, not by the page.
    refused = await page.locator(f"{BOAT} [data-testid=results] li[data-status=fail]").inner_text()
    assert "refused by the broker" in refused, refused
    assert "authori" in refused.lower(), refused
    # The track still appears for a viewer.
    await _until(page, f"() => Number(document.querySelector('{BOAT}').dataset.trackPoints) > 0")
    await page.close()


async def test_a_wrong_password_is_said_on_the_login_form(rig: Rig) -> None:
    page = await rig.context.new_page()
    rig.watch(page)
    await page.goto(rig.server.url)
    await page.fill("#username", "operator")
    await page.fill("#password", "wrong")
    await page.click("[data-testid=connect]")
    await _until(
        page,
        "document.querySelector('[data-testid=login-error]').textContent.length > 0",
        within_ms=10_000,
    )
    said = await page.locator("[data-testid=login-error]").inner_text()
    conn = await page.locator("[data-testid=connection]").inner_text()
    assert await page.locator("#main").is_hidden(), (said, conn)
    assert "not authori" in said.lower() or "bad user" in said.lower(), said
    await page.close()


# --- bounded memory: three synthetic boats at 10 Hz -------------------------------------


def _synthetic(vid: str, k: int, i: int) -> dict[str, Any]:
    # A lawnmower over 200 m at 2 m/s, 0.1 s of boat time a message.
    t = 1.8e9 + i * 0.1
    s = (i * 0.2) % 4000
    lane, along = divmod(s, 200)
    east = along if int(lane) % 2 == 0 else 200 - along
    lat, lon = geo.Origin(*ORIGIN).to_geodetic(-300 - 60 * k - lane * 8 % 60, east)
    return {
        "t": t, "lat": lat, "lon": lon, "heading_deg": 90.0, "sog_m_s": 2.0, "cog_deg": 90.0,
        "armed": True, "flight_mode": "OFFBOARD", "connected": True, "control_mode": "reactive",
        "wind": {"speed_m_s": 6.0, "from_deg": 45.0, "sigma_m_s": 0.4},
        "current": {"speed_m_s": 0.4, "to_deg": 90.0, "sigma_m_s": 0.05},
        "setpoint": {"lat": lat, "lon": lon}, "leg": int(lane), "mission_state": "running",
        "xte_m": math.sin(i / 30.0), "battery_pct": 80.0, "failsafe": None,
        "sensors": {"sim": {"lines": i, "parsed": i, "no_data": 0, "unknown_sentence": 0,
                            "bad_checksum": 0, "malformed": 0}},
    }  # fmt: skip


async def _publish_boats(port: int, start: int, stop: int, realtime: bool) -> None:
    vids = [f"synth{k + 1}" for k in range(3)]
    async with aiomqtt.Client(
        "127.0.0.1", port, username="bench", password=USERS["bench"]
    ) as client:
        for vid in vids:
            await client.publish(f"companiond/{vid}/status", b"online", qos=1, retain=False)
        t0 = time.monotonic()
        for i in range(start, stop):
            for k, vid in enumerate(vids):
                body = json.dumps(_synthetic(vid, k, i)).encode()
                await client.publish(f"companiond/{vid}/telemetry", body, qos=0)
            if realtime:
                await asyncio.sleep(max(0.0, t0 + (i - start + 1) * 0.1 - time.monotonic()))
            elif i % 50 == 0:
                await asyncio.sleep(0.05)  # paced: a page that keeps up, not a socket flood


async def _heap(page: Any) -> dict[str, float]:
    cdp = await page.context.new_cdp_session(page)
    try:
        await cdp.send("HeapProfiler.collectGarbage")
        usage = await cdp.send("Runtime.getHeapUsage")
        dom = await cdp.send("Memory.getDOMCounters")
    finally:
        await cdp.detach()
    return {"heap_used": float(usage["usedSize"]), "nodes": float(dom["nodes"])}


async def _drained(page: Any, count: int) -> None:
    await _until(
        page,
        "n => ['synth1','synth2','synth3'].every(v => { const b = window.dashboard.boats.get(v);"
        " return b && b.telem && Math.round((b.telem.t - 1.8e9) * 10) >= n - 1; })",
        arg=count,
        within_ms=900_000 if SOAK else 120_000,
    )


async def test_memory_stays_bounded_under_three_boats_at_10_hz(rig: Rig) -> None:
    # 1 minute of telemetry (600 messages a boat), then 10 minutes' worth: the heap after
    # a forced GC must stay within 1.5x. CI plays the boat time fast (0.1 s a message);
    # COMPANIOND_DASHBOARD_SOAK=1 plays it at 10 Hz in real time (10 minutes).
    page = await rig.login("dashboard")
    await _publish_boats(rig.broker.port, 0, 600, SOAK)
    await _drained(page, 600)
    await asyncio.sleep(1.5)  # a redraw of every panel and plot
    one = await _heap(page)
    stats0 = await page.evaluate("() => ({...window.dashboard.stats})")
    last = 36_000 if HOUR else 6000
    await _publish_boats(rig.broker.port, 600, last, SOAK)
    await _drained(page, last)
    await asyncio.sleep(1.5)
    ten = await _heap(page)
    stats = await page.evaluate("() => ({...window.dashboard.stats})")
    ratio = ten["heap_used"] / one["heap_used"]
    frames = stats["frames"] - stats0["frames"]
    mean_ms = (stats["drawMsTotal"] - stats0["drawMsTotal"]) / max(frames, 1)
    print(
        f"dashboard heap: 1 min {one['heap_used'] / 1e6:.2f} MB, {last // 600} min "
        f"{ten['heap_used'] / 1e6:.2f} MB ({ratio:.2f}x); DOM nodes {one['nodes']:.0f} -> "
        f"{ten['nodes']:.0f}; map redraws {frames} (mean {mean_ms:.1f} ms, max "
        f"{stats['drawMsMax']:.1f} ms); {stats['messages']} messages"
    )
    assert ratio <= 1.5, (one, ten)
    assert ten["nodes"] <= one["nodes"] * 1.2 + 50
    # Every boat is on the page, the real one too; three tracks of 1 h capacity each.
    assert await page.locator("[data-testid=boat]").count() == 4
    await _screenshot(rig, page, "dashboard-fleet.png")
    await page.close()


async def test_the_fleet_assignment_draws_each_boats_part(rig: Rig) -> None:
    page = await rig.login("dashboard")
    # The fleet supervisor's retained payload (companiond/fleet/model.py, Assignment.as_dict).
    lane = [[lat, lon] for lon, lat in (point(-40, 0), point(-40, 60), point(-48, 60))]
    piece = {
        "id": "pond-r1-synth2-1",
        "waypoints": lane,
        "units": [0, -1],
        "state": "running",
        "leg": 1,
        "leg_fraction": 0.5,
        "note": None,
    }
    body = {
        "survey": "pond", "run": "r1", "version": 3, "origin": list(ORIGIN), "speed_m_s": 2.5,
        "units": 12, "units_done": 4, "finished": False,
        "boats": {"synth2": {"status": "flying", "reason": None, "waiting_for": None,
                             "pieces": [piece]}},
        "left_m": {"synth2": 34.0}, "replans": [], "notes": [],
    }  # fmt: skip
    async with aiomqtt.Client(
        "127.0.0.1", rig.broker.port, username="bench", password=USERS["bench"]
    ) as client:
        await client.publish(
            "companiond/fleet/pond/assignment", json.dumps(body).encode(), qos=1, retain=True
        )
    await _until(page, "() => (window.dashboard.boats.get('synth2')?.route || []).length === 3")
    synth2 = "[data-testid=boat][data-vid=synth2] [data-testid=fleet]"
    await _until(page, f"() => document.querySelector('{synth2}').textContent.includes('34 m')")
    text = await page.locator(synth2).inner_text()
    assert text == "pond: flying, piece 1 of 1 (running), 34 m left; units 4/12", text
    await page.close()


async def test_a_boats_sonar_coverage_and_its_holidays_are_shown(rig: Rig) -> None:
    page = await rig.login("dashboard")
    # The boat's retained live coverage (companiond/survey/live.py, _make_summary).
    lon, lat = point(-30, 20)
    body = {
        "t": time.time(), "mission": "m1", "soundings": 1200, "accepted": 1150,
        "depth_m": 3.42, "min_depth_m": 1.1, "max_depth_m": 6.05, "beam_deg": 25.0,
        "covered": 0.877, "lane_spacing_m": 2.0, "holidays_behind": 2, "holidays_m2": 31.4,
        "holidays": [{"lat": lat, "lon": lon, "area_m2": 28.0},
                     {"lat": None, "lon": lon, "area_m2": 3.4}],
        "refly": True, "refly_waypoints": None,
    }  # fmt: skip
    async with aiomqtt.Client(
        "127.0.0.1", rig.broker.port, username="bench", password=USERS["bench"]
    ) as client:
        await client.publish(
            "companiond/synth3/soundings", json.dumps(body).encode(), qos=1, retain=True
        )
        # A payload that is not an object is ignored, the last good one kept.
        await client.publish("companiond/synth3/soundings", b"[1, 2]", qos=1)
    sonar = "[data-testid=boat][data-vid=synth3] [data-testid=sonar]"
    await _until(page, f"() => document.querySelector('{sonar}')?.textContent.includes('87.7')")
    text = await page.locator(sonar).inner_text()
    assert text == (
        "1200 soundings (1150 kept); depth 3.42 m (1.10–6.05); swept 87.7 % of the corridor; "
        "2 holidays behind, 31 m²; re-fly at the end"
    ), text
    await page.close()


def _png(rgb: tuple[int, int, int], size: int = 256) -> bytes:
    """A solid-colour PNG (stdlib only)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    row = b"\x00" + bytes(rgb) * size
    ihdr = struct.pack(">IIBBBBB", size, size, 8, 2, 0, 0, 0)
    idat = zlib.compress(row * size, 9)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def _write_pmtiles(path: Path, rgb: tuple[int, int, int]) -> None:
    """A raster PMTiles of solid tiles, zoom 14-17, about 2 km around the sim's start."""
    from pmtiles.tile import Compression, TileType, zxy_to_tileid
    from pmtiles.writer import Writer

    lat0, lon0 = ORIGIN
    box = (lon0 - 0.012, lat0 - 0.01, lon0 + 0.012, lat0 + 0.01)

    def xy(z: int, lon: float, lat: float) -> tuple[int, int]:
        n = 2**z
        x = int((lon + 180) / 360 * n)
        r = math.radians(lat)
        y = int((1 - math.log(math.tan(r) + 1 / math.cos(r)) / math.pi) / 2 * n)
        return x, y

    data = _png(rgb)
    ids = []
    for z in range(14, 18):
        x0, y0 = xy(z, box[0], box[3])
        x1, y1 = xy(z, box[2], box[1])
        ids += [zxy_to_tileid(z, x, y) for x in range(x0, x1 + 1) for y in range(y0, y1 + 1)]
    new_writer: Any = Writer  # pmtiles' writer has no annotations
    with path.open("wb") as f:
        w = new_writer(f)
        for tid in sorted(ids):
            w.write_tile(tid, data)
        e7 = 10_000_000
        w.finalize(
            {
                "tile_type": TileType.PNG,
                "tile_compression": Compression.NONE,
                "min_lon_e7": int(box[0] * e7),
                "min_lat_e7": int(box[1] * e7),
                "max_lon_e7": int(box[2] * e7),
                "max_lat_e7": int(box[3] * e7),
                "center_zoom": 16,
                "center_lon_e7": int(lon0 * e7),
                "center_lat_e7": int(lat0 * e7),
            },
            {"name": "test raster"},
        )


async def test_an_offline_pmtiles_raster_is_drawn_under_the_map(rig: Rig) -> None:
    pytest.importorskip("pmtiles", reason="needs the pmtiles package to write a test raster")
    raster = rig.workdir / "lake.pmtiles"
    _write_pmtiles(raster, (255, 0, 255))
    page = await rig.login("dashboard")
    await page.wait_for_selector(BOAT, timeout=15_000)
    await page.set_input_files("[data-testid=file]", str(raster))
    await _until(page, "() => document.querySelector('[data-testid=loaded]').textContent"
                 ".includes('raster z14-17')")  # fmt: skip
    # Tiles read from the dropped file (no request: the test below sees none) and drawn.
    magenta = """() => { const c = document.getElementById('map');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let k = 0;
        for (let i = 0; i < d.length; i += 4)
            if (d[i] > 200 && d[i + 1] < 60 && d[i + 2] > 200) k++;
        return k / (c.width * c.height); }"""
    await _until(page, f"() => ({magenta})() > 0.3", within_ms=15_000)
    await page.close()


async def test_a_force_map_is_drawn_as_a_layer(rig: Rig, forcemap_file: Path) -> None:
    # A server of its own (`companiond dashboard --forcemap FILE`): the page fetches the
    # map's grid from its origin and draws one arrow a cell.
    requests: list[str] = []
    with DashboardServer(port=free_tcp_port(), broker=rig.ws_url, forcemap=forcemap_file) as srv:
        page = await rig.context.new_page()
        page.on("request", lambda r: requests.append(r.url))
        page.on("pageerror", lambda err: rig.errors.append(str(err)))
        await page.goto(srv.url)
        await _until(page, "() => (window.dashboard.forcemap?.points || []).length > 100")
        assert await page.locator("#fmtools").get_attribute("hidden") is None
        assert await page.locator("[data-testid=forcemap-field]").input_value() == "current"
        # The map's origin is the page's frame: it came before any boat.
        origin = await page.evaluate(
            "() => [window.dashboard.frame.lat, window.dashboard.frame.lon]"
        )
        assert origin == pytest.approx([34.05, -81.21])
        await page.fill("#username", "dashboard")
        await page.fill("#password", USERS["dashboard"])
        await page.click("[data-testid=connect]")
        await page.wait_for_selector(BOAT, timeout=15_000)
        await asyncio.sleep(0.5)
        await _screenshot(rig, page, "dashboard-forcemap.png")
        await page.close()
    assert requests
    assert all(u.startswith(srv.url) or u.startswith(f"blob:{srv.url[:-1]}") for u in requests)
    assert any(u.endswith("/forcemap.json") for u in requests)


async def test_every_request_went_to_the_page_or_the_broker(rig: Rig) -> None:
    # Last: it checks what every test above made the browser fetch (and that the page
    # threw nothing meanwhile).
    assert not rig.errors, rig.errors
    assert rig.requests, "no request recorded"
    origin = rig.server.url
    # blob: URLs of the page's own origin are memory, not network (mqtt.js's timer worker).
    strays = [u for u in rig.requests if not u.startswith((origin, f"blob:{origin.rstrip('/')}/"))]
    assert not strays, strays
    assert rig.websockets
    assert all(u.rstrip("/") == rig.ws_url for u in rig.websockets), rig.websockets

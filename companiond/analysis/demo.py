"""`companiond demo`: one survey flown twice, the autopilot alone against companiond.

It plans a boustrophedon survey of a built-in pond with an island (the coverage module),
starts an MQTT broker (mosquitto when on the PATH, else the embedded amqtt one) and two
simulated boats on the same seed, wind, gusts and current. Boat A flies the survey as a PX4
mission (MISSION mode, the autopilot alone); boat B is flown by the daemon, to which the
survey is sent with `mission.start` over MQTT, as an operator would; with `--forcemap` a
third boat is flown by a second daemon in predictive mode on that map. While they fly one
display is redrawn in place; at the end both tracks are scored on the sims' ground truth
and `companiond.analysis.report` writes `index.html`. Ctrl-C puts every boat in HOLD and stops
every process it started.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import signal
import sys
import time
from collections.abc import Coroutine, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from companiond import geo
from companiond.aio import stop_task
from companiond.config import ControlMode, SensorConfig, Settings, load_settings
from companiond.mqtt.broker import BrokerInfo, local_broker
from companiond.sim.process import SimProcess, sim_process

log = logging.getLogger(__name__)

DEFAULT_ORIGIN = (34.0500, -81.2100)  # the sim's default start, Lake Murray, SC
READY_TIMEOUT_S = 60.0
HOLD_TIMEOUT_S = 10.0
MARGIN_M = 3.0
T = TypeVar("T")


@dataclass(frozen=True, slots=True)
class Pond:
    """A built-in pond: its shore and island (NED metres from the origin) and survey settings.

    The swath is wider than the lane spacing (11 m on 8 m lanes: the overlap sonar surveys
    fly), so that a boat a metre or two off its lane leaves no gap. The turn radius is the
    simulated boat's own (`sim_turn_radius_m`): the plan turns nowhere tighter than it flies.
    """

    name: str
    shore: tuple[tuple[float, float], ...]
    island: tuple[tuple[float, float], ...]
    spacing_m: float
    swath_m: float


QUICK_POND = Pond(
    "quick pond (40 m × 34 m oval, one island)",
    # An oval shore (a 24-gon) and a round island (a 12-gon of 4 m), the start 5 m inside
    # the shore: its loops, rounded to the boat's turning radius, keep close to both, where
    # a square shore's or island's corners would hold them off and leave the corners unswept.
    shore=tuple(
        (12.0 + 20.0 * math.cos(math.radians(a)), 10.0 + 17.0 * math.sin(math.radians(a)))
        for a in range(0, 360, 15)
    ),
    island=tuple(
        (12.0 + 4.0 * math.cos(math.radians(a)), 10.0 + 4.0 * math.sin(math.radians(a)))
        for a in range(0, 360, 30)
    ),
    spacing_m=8.0,
    # A metre of overlap between lanes, as a survey would plan it. With 11 m (the full
    # pond's) both boats sweep this small oval whole and no difference in tracking shows.
    swath_m=9.0,
)
FULL_POND = Pond(
    "pond (74 m × 44 m, one island)",
    shore=((-4.0, -4.0), (64.0, -4.0), (67.0, 20.0), (64.0, 40.0), (-4.0, 40.0), (-7.0, 20.0)),
    island=((26.0, 14.0), (38.0, 14.0), (38.0, 22.0), (26.0, 22.0)),
    spacing_m=8.0,
    swath_m=11.0,
)


def sim_turn_radius_m(speed_m_s: float) -> float:
    """The simulated boat's turning radius at a speed: speed over its yaw-rate limit (PX4's
    RO_YAW_RATE_LIM), as `control/tuning.py` derives the daemon's: 6 m at 3 m/s."""
    from companiond.sim.autopilot import AutopilotParams

    return speed_m_s / AutopilotParams().yaw_rate_max


@dataclass(frozen=True, slots=True)
class DemoOptions:
    """What the demo flies, and in which weather."""

    out: Path
    quick: bool = False
    mode: ControlMode = "reactive"
    speed_m_s: float = 3.0
    wind: float = 7.0
    wind_from: float = 45.0
    current: float = 0.5
    current_to: float = 90.0
    seed: int = 1
    timeout_s: float | None = None  # default: three times the plan's duration, plus a minute
    forcemap: Path | None = None  # a third boat flies predictive mode on this map

    def __post_init__(self) -> None:
        from companiond.sim.runner import SimOptions

        SimOptions(wind_m_s=self.wind, current_m_s=self.current)  # the sim's own limits
        for name, deg in (("--wind-from", self.wind_from), ("--current-to", self.current_to)):
            if not math.isfinite(deg):
                raise ValueError(f"{name} = {deg!r}: expected a direction in degrees")
        if self.forcemap is not None:
            from companiond.maps.forcemap import load_forcemap

            # Refused here, before anything starts (the daemon would fly reactive instead).
            load_forcemap(self.forcemap)  # ForceMapError is a ValueError naming the file

    @property
    def pond(self) -> Pond:
        """The pond this run surveys."""
        return QUICK_POND if self.quick else FULL_POND


def demo_lookahead_m(speed_m_s: float) -> float:
    """The daemon's guidance lookahead in the demo: the boat's turning radius, not the 10 m
    default. The carrot follows the plan's arcs (`guidance.along_route`), and a pure-pursuit
    lookahead much longer than the arc's radius cuts inside it: at 10 m companiond's max
    error on the quick pond was 2.1-2.7 m, at R 0.7-1.1 m (seeds 1-3,
    bench/demo_turns.py --quick --lookahead 10). The default now shrinks on curves to 1.1 R
    (`steering.CURVE_LOOKAHEAD_RADII`): 0.7-1.3 m there, so R is still a little better on
    the quick pond (the default pond: 2.0-2.4 m at 10 m, 2.5-2.8 m at R)."""
    return sim_turn_radius_m(speed_m_s)


def pond_water(pond: Pond, origin: tuple[float, float] = DEFAULT_ORIGIN) -> Any:
    """The pond as a shapely Polygon in lon/lat, with its island as a hole."""
    from shapely.geometry import Polygon

    o = geo.Origin(*origin)

    def ring(pts: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
        return [(lon, lat) for lat, lon in (o.to_geodetic(n, e) for n, e in pts)]

    return Polygon(ring(pond.shore), [ring(pond.island)])


@dataclass
class Boat:
    """One simulated boat of the demo: who flies it, its sim, and how far it got."""

    name: str
    sub: str = "autopilot"  # its folder in the report
    mode: ControlMode = "reactive"  # the daemon's control mode (companiond's boats)
    sim: SimProcess | None = None
    state: str = "starting"
    started_t: float | None = None  # unix time the survey began
    ended_t: float | None = None

    @property
    def truth_path(self) -> Path | None:
        """The sim's ground-truth log."""
        return None if self.sim is None else self.sim.truth_path


def demo_settings(
    opts: DemoOptions, sim: SimProcess, broker: BrokerInfo, boat: Boat | None = None
) -> Settings:
    """A daemon's configuration for a companiond boat: the sim's link and instruments, the
    broker, its control mode (and force map), its own vehicle id and logs."""
    boat = boat or Boat("companiond", "companiond", opts.mode)
    control: dict[str, Any] = {
        "mode": boat.mode,
        "cruise_speed_m_s": opts.speed_m_s,
        "lookahead_m": demo_lookahead_m(opts.speed_m_s),
    }
    if boat.mode == "predictive" and opts.forcemap is not None:
        control["forcemap"] = str(opts.forcemap)
    vehicle_id = "demo" if boat.sub == "companiond" else f"demo-{boat.sub}"
    return load_settings(
        None,
        vehicle={"connection": sim.mavsdk_url},
        sensors=[SensorConfig(name="weathershield", port=sim.pty_path, baudrate=4800).model_dump()],
        mqtt={
            "enabled": True,
            "port": broker.port,
            "protocol": broker.protocol,
            "vehicle_id": vehicle_id,
            "telemetry_hz": 2.0,
        },
        control=control,
        recorder={"dir": str(opts.out / boat.sub / "logs")},
    )


async def unless_daemon_ends(
    run_task: asyncio.Task[int], work: Coroutine[Any, Any, T], when: str
) -> T:
    """Run `work`, but give up with a clear error if the daemon stops first."""
    task = asyncio.ensure_future(work)
    try:
        await asyncio.wait({task, run_task}, return_when=asyncio.FIRST_COMPLETED)
        if not task.done():
            raise RuntimeError(f"the daemon stopped {when} (see its log above)")
        return task.result()
    finally:
        if not task.done():
            await stop_task(task)


async def through_cancels(task: asyncio.Future[T]) -> T:
    """Wait for `task` to end even when cancelled meanwhile (again and again: Ctrl-C cancels
    the demo, which cancels each flight), then raise the cancellation. A boat's HOLD and its
    daemon's stop must finish before its sim is stopped."""
    cancelled = False
    while not task.done():
        try:
            await asyncio.shield(task)
        except asyncio.CancelledError:
            if task.done():
                break
            cancelled = True
    if cancelled:
        raise asyncio.CancelledError
    return task.result()


async def _operate_over_mqtt(
    broker: BrokerInfo, prefix: str, mission: dict[str, Any], boat: Boat
) -> str:
    """Start the mission as a shore operator would; return its end state."""
    import aiomqtt

    protocol = (
        aiomqtt.ProtocolVersion.V5 if broker.protocol == "5" else aiomqtt.ProtocolVersion.V311
    )
    async with aiomqtt.Client(
        "127.0.0.1", broker.port, identifier=f"companiond-operator-{boat.sub}", protocol=protocol
    ) as c:
        await c.subscribe(f"{prefix}/#", qos=1)
        command = {"id": "demo-1", "command": "mission.start", "mission": mission}
        # One operator per boat: its own client id (a broker drops a duplicate's session).
        await c.publish(f"{prefix}/cmd", json.dumps(command), qos=1)
        log.info("operator: mission.start sent on %s/cmd", prefix)
        started = False
        async for msg in c.messages:
            topic = str(msg.topic)
            body = msg.payload if isinstance(msg.payload, bytes) else b""
            if topic.endswith("/cmd/result"):
                result = json.loads(body)
                if result.get("id") == "demo-1":
                    if not result.get("ok"):
                        boat.state = f"refused: {result.get('error')}"
                        return "refused"
                    started = True
                    boat.state = "flying"
                    boat.started_t = time.time()
            elif topic.endswith("/state") and started:
                state = json.loads(body).get("mission", {}).get("state")
                if state in ("done", "aborted"):
                    return str(state)
    return "unknown"


async def fly_companiond(
    opts: DemoOptions,
    sim: SimProcess,
    broker: BrokerInfo,
    mission: dict[str, Any],
    boat: Boat,
    *,
    interrupt: Interrupt,
) -> str:
    """A companiond boat: the daemon flies the survey it is sent over MQTT; HOLD and offline
    at the end."""
    from companiond.boat.daemon import Daemon

    settings = demo_settings(opts, sim, broker, boat)
    mission = {**mission, "control": boat.mode}
    daemon = Daemon(settings)
    run_task = asyncio.create_task(daemon.run(), name="daemon")
    await asyncio.sleep(0)  # the daemon takes the signals as it starts: take them back
    interrupt.install()
    try:

        async def ready() -> None:
            async with asyncio.timeout(READY_TIMEOUT_S):
                await daemon.wait_ready()
                if daemon.link is not None:
                    await daemon.link.wait_connected()

        await unless_daemon_ends(run_task, ready(), "before it was ready")
        boat.state = "ready"
        operate = _operate_over_mqtt(broker, settings.mqtt.prefix, mission, boat)
        end = await unless_daemon_ends(run_task, operate, "during the mission")
    finally:
        daemon.stop()  # HOLD, `offline`, recorder flushed
        try:
            await through_cancels(run_task)
        finally:
            interrupt.install()  # the daemon gave the signals back to their defaults
    boat.ended_t = time.time()
    boat.state = end
    return end


async def fly_autopilot(
    sim: SimProcess, waypoints: Sequence[tuple[float, float]], speed_m_s: float, boat: Boat
) -> str:
    """Boat A: the survey uploaded as a PX4 mission, flown in MISSION mode; HOLD at the end."""
    from companiond.config import VehicleConfig
    from companiond.vehicle.session import Vehicle

    async with Vehicle(VehicleConfig(connection=sim.mavsdk_url)) as v:
        try:
            await v.wait_healthy(READY_TIMEOUT_S)
            boat.state = "ready"
            await v.arm()
            await v.start_mission_mode(waypoints, speed_m_s)
            boat.started_t = time.time()
            boat.state = "flying"
            while v.flight_mode == "MISSION":  # noqa: ASYNC110 (the telemetry has no event)
                await asyncio.sleep(0.5)
            end = "done" if await v.mission_finished() else f"left MISSION for {v.flight_mode}"
        finally:
            with contextlib.suppress(Exception):
                await through_cancels(
                    asyncio.ensure_future(asyncio.wait_for(v.hold(), HOLD_TIMEOUT_S))
                )
    boat.ended_t = time.time()
    boat.state = end
    return end


@dataclass
class Interrupt:
    """SIGINT/SIGTERM cancel the demo's task, whose finally blocks HOLD every boat and stop.

    The daemon installs its own handlers when it starts and removes them when it stops:
    `install()` again after each, so that Ctrl-C stops the whole demo, not the daemon alone.
    """

    task: asyncio.Task[Any]
    fired: bool = False

    def _interrupt(self, name: str) -> None:
        if not self.fired:
            self.fired = True
            self.task.cancel()  # first: the message below may fail (a closed terminal or pipe)
            with contextlib.suppress(OSError):
                print(f"\ndemo: {name}: every boat to HOLD, stopping everything", flush=True)

    def install(self) -> None:
        """(Re)take SIGINT and SIGTERM."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self._interrupt, sig.name)

    def remove(self) -> None:
        """Give the signals back."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.remove_signal_handler(sig)


async def run_demo(opts: DemoOptions) -> int:
    """Plan, fly every boat, score and report; 0 when every survey completed."""
    task = asyncio.current_task()
    assert task is not None
    interrupt = Interrupt(task)
    interrupt.install()
    try:
        return await _run(opts, interrupt)
    except asyncio.CancelledError:
        if not interrupt.fired:
            raise
        print("demo: interrupted; every process it started has stopped", flush=True)
        return 130
    finally:
        interrupt.remove()


async def _run(opts: DemoOptions, interrupt: Interrupt) -> int:
    from companiond.analysis.demo_display import Display
    from companiond.analysis.report import Flight, write_report
    from companiond.coverage.export import boat_lat_lon, mission_json, write_plan
    from companiond.coverage.plan import plan_lake

    opts.out.mkdir(parents=True, exist_ok=True)
    for sub in ("autopilot", "companiond", *(("predictive",) if opts.forcemap else ())):
        (opts.out / sub).mkdir(exist_ok=True)
    pond = opts.pond
    water = pond_water(pond)
    plan = plan_lake(
        water,
        spacing=pond.spacing_m,
        margin=MARGIN_M,
        speed=opts.speed_m_s,
        turn_radius=sim_turn_radius_m(opts.speed_m_s),
        swath=pond.swath_m,
        starts=[DEFAULT_ORIGIN],
        progress=lambda msg: log.info("plan: %s", msg),
    )
    for note in plan.notes:
        print(f"demo: plan: {note}", flush=True)
    waypoints = boat_lat_lon(plan, 0)
    plan_files = [
        *write_plan(plan, opts.out / "survey.plan"),
        *write_plan(plan, opts.out / "survey.geojson"),
    ]
    (opts.out / "water.geojson").write_text(
        json.dumps(
            {
                "type": "Feature",
                "properties": {"name": pond.name},
                "geometry": water.__geo_interface__,
            }
        ),
        encoding="utf-8",
    )
    mission = {**mission_json(waypoints, opts.speed_m_s), "control": opts.mode}  # per boat
    (opts.out / "mission.json").write_text(json.dumps(mission, indent=1), encoding="utf-8")
    plan_s = plan.total_m / opts.speed_m_s
    timeout_s = opts.timeout_s if opts.timeout_s is not None else 3 * plan_s + 60.0
    print(
        f"demo: {pond.name}: {len(waypoints)} waypoints, {plan.total_m:.0f} m, about "
        f"{plan_s / 60:.1f} min at {opts.speed_m_s:g} m/s; wind {opts.wind:g} m/s from "
        f"{opts.wind_from:g}°, current {opts.current:g} m/s to {opts.current_to:g}°, "
        f"seed {opts.seed}",
        flush=True,
    )
    weather: dict[str, Any] = {
        "wind": opts.wind,
        "wind_from": opts.wind_from,
        "current": opts.current,
        "current_to": opts.current_to,
        "seed": opts.seed,
        "origin": DEFAULT_ORIGIN,
    }
    auto = Boat("autopilot alone", "autopilot")
    ours = [Boat("companiond", "companiond", opts.mode)]
    if opts.forcemap is not None:
        ours.append(Boat("companiond+map", "predictive", "predictive"))
    boats = [auto, *ours]
    async with contextlib.AsyncExitStack() as stack:
        broker = await stack.enter_async_context(local_broker(opts.out))
        for b in boats:
            truth = opts.out / b.sub / "truth.jsonl"
            b.sim = await stack.enter_async_context(sim_process(**weather, truth=truth))
        print(
            f"demo: {broker.kind} MQTT broker on 127.0.0.1:{broker.port}; watch the stream with "
            f"`mosquitto_sub -p {broker.port} -t 'companiond/demo/#' -v`",
            flush=True,
        )
        display = Display(waypoints, DEFAULT_ORIGIN, boats, opts.speed_m_s, sys.stdout)
        shown = asyncio.create_task(display.run(), name="display")
        assert auto.sim is not None
        flights = [asyncio.create_task(fly_autopilot(auto.sim, waypoints, opts.speed_m_s, auto))]
        for b in ours:
            assert b.sim is not None
            flights.append(
                asyncio.create_task(
                    fly_companiond(opts, b.sim, broker, mission, b, interrupt=interrupt)
                )
            )
        try:
            async with asyncio.timeout(timeout_s):
                ends = await asyncio.gather(*flights)
        except TimeoutError:
            ends = ["timed out" if not f.done() or f.cancelled() else f.result() for f in flights]
        finally:
            for f in flights:  # HOLD first: each flight's finally commands it
                if not f.done() and not f.cancelling():
                    f.cancel()
            await asyncio.gather(*flights, return_exceptions=True)
            await stop_task(shown)
            display.final()
    print(
        "demo: " + "; ".join(f"{b.name} {e}" for b, e in zip(boats, ends, strict=True)),
        flush=True,
    )
    scored = {"plan": plan, "water": water, "origin": DEFAULT_ORIGIN, "waypoints": waypoints}
    results = [
        Flight.from_truth(
            b.name,
            opts.out / b.sub / "truth.jsonl",
            b.started_t,
            logs=None if b is auto else opts.out / b.sub / "logs",
            **scored,
        )
        for b in boats
    ]
    index = write_report(
        opts, plan, water, results, plan_files, origin=DEFAULT_ORIGIN, waypoints=waypoints
    )
    for r in results:
        print(r.line(), flush=True)
    print(index, flush=True)
    return 0 if all(e == "done" for e in ends) else 1


def default_out_dir() -> Path:
    """`out/demo-<UTC time>` under the working directory."""
    return Path("out") / time.strftime("demo-%Y%m%d-%H%M%S", time.gmtime())

"""The supervisor: `companiond run --config FILE`.

One `asyncio.TaskGroup` runs the flight (vehicle, instruments, force estimate, recorder and
control loop, all inside `Flight`) and the MQTT link. They meet only here, through
`FlightAdapter`, which turns commands into Flight calls and Flight snapshots into telemetry
and state. The daemon computes nothing itself.

systemd (see `systemd/companiond.service`):
- `READY=1` once the autopilot link is up and the instrument readers are started (a port
  that is missing or silent does not delay it); MQTT may come later. Until then the
  daemon retries the autopilot with backoff and says why in `STATUS=`.
- `WATCHDOG=1` from the control loop's tick, so a stalled loop stops the pings and systemd
  restarts the service (the vehicle's own watchdog has put the boat in HOLD long before).
- `STOPPING=1` on SIGTERM/SIGINT, then: abort the mission and leave offboard for HOLD (a
  start still arming is pre-empted: answered, held, disarmed), stop the flight (the
  recorder is flushed last), publish `offline`, exit 0; all within `STOP_BUDGET_S`.

A missing or silent instrument never stops the daemon: the sensors report it, control
falls back to `off`, and the boat still flies.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import signal
import time
from typing import TYPE_CHECKING, Any

from companiond import __version__
from companiond.boat.notify import Notifier
from companiond.config import CONTROL_MODES, ControlMode, Settings
from companiond.messages import (
    Command,
    CommandError,
    ControlModeCommand,
    ErrorCode,
    ForceMapSet,
    Hold,
    MissionAbort,
    MissionPause,
    MissionResume,
    MissionStart,
    Ping,
    Result,
    resolve_mission,
)
from companiond.published import (
    ControlInfo,
    CurrentOut,
    LatLon,
    MissionInfo,
    SensorCountsOut,
    State,
    Telemetry,
    WindOut,
)

if TYPE_CHECKING:
    from companiond.boat.flight import Flight, FlightSnapshot
    from companiond.control.forces import ForceEstimate
    from companiond.mqtt.client import MqttLink

log = logging.getLogger(__name__)

STOP_BUDGET_S = 4.5  # SIGTERM to exit; systemd's TimeoutStopSec is larger
HOLD_BUDGET_S = 2.0
RETRY_MIN_S = 1.0
RETRY_MAX_S = 15.0


def _load_map_payload(command: ForceMapSet) -> dict[str, Any]:
    """The force map a `forcemap.set` carries, checked (digest, skops types, format)."""
    import base64
    import binascii
    import hashlib
    import tempfile
    from pathlib import Path

    from companiond.maps.forcemap import ForceMapError, load_forcemap

    try:
        data = base64.b64decode(command.map_b64, validate=True)
    except (binascii.Error, ValueError):
        raise CommandError(ErrorCode.INVALID_FORCEMAP, "map_b64 is not base64") from None
    if hashlib.sha256(data).hexdigest() != command.sha256:
        raise CommandError(
            ErrorCode.INVALID_FORCEMAP, "the map's SHA-256 is not sha256: cut or changed on the way"
        )
    with tempfile.TemporaryDirectory(prefix="companiond-forcemap-") as tmp:
        path = Path(tmp) / "shared.forcemap.skops"
        path.write_bytes(data)
        try:
            fmap = load_forcemap(path)  # refuses untrusted types and other formats
        except ForceMapError as exc:
            raise CommandError(ErrorCode.INVALID_FORCEMAP, str(exc)) from None
    return {"map": fmap, "bytes": len(data), "sha256": command.sha256}


def _mode(value: str | None, default: ControlMode = "off") -> ControlMode:
    return value if value in CONTROL_MODES else default


class FlightAdapter:
    """The MQTT side's view of the flight: a command handler and a telemetry/state provider."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.flight: Flight | None = None  # while the vehicle is up
        self.status_text = "starting"
        self._mission_commands: dict[str, str] = {}  # mission id → the command id that started it
        self._snap: FlightSnapshot | None = None
        self._last_state: State | None = None
        self.stopping = False  # once set, the state keeps the flight's last picture
        self._snap_mono = 0.0

    def _snapshot(self, flight: Flight, max_age_s: float = 0.0) -> FlightSnapshot:
        # Neither telemetry nor the state carries the loop statistics (percentiles over a
        # 10-minute window, ~1 ms): leave them out. The state reuses telemetry's snapshot.
        now = time.monotonic()
        if self._snap is None or max_age_s <= 0.0 or now - self._snap_mono > max_age_s:
            self._snap, self._snap_mono = flight.snapshot(loop_stats=False), now
        return self._snap

    def invalidate(self) -> None:
        """Forget the cached snapshot (after a command or a flight event)."""
        self._snap = None

    def soundings(self) -> dict[str, Any] | None:
        """The survey's live summary for the retained `soundings` topic (None: no flight)."""
        return None if self.flight is None else self.flight.survey.summary()

    # -- commands -----------------------------------------------------------------------

    def _require_flight(self, what: str) -> Flight:
        if self.flight is None:
            raise CommandError(
                ErrorCode.VEHICLE_UNAVAILABLE,
                f"cannot {what}: the autopilot is not connected yet ({self.status_text})",
            )
        return self.flight

    async def handle(self, command: Command) -> Result:
        """Carry out one command through Flight; refusals raise CommandError."""
        from companiond.control.mission import MissionError
        from companiond.vehicle import VehicleError

        try:
            return await self._handle(command)
        except MissionError as exc:
            raise CommandError(exc.code, exc.message) from None
        except VehicleError as exc:
            raise CommandError(ErrorCode.VEHICLE_UNAVAILABLE, str(exc)) from None
        finally:
            self.invalidate()

    async def _handle(self, command: Command) -> Result:
        if self.flight is not None:
            self.flight.note_operator()
        if isinstance(command, Ping):
            return Result.success(
                command.id, command.command, pong=True, t=time.time(), version=__version__
            )
        if isinstance(command, MissionStart):
            request = resolve_mission(command.mission, self.settings.control)
            flight = self._require_flight("start a mission")
            mission = flight.build_mission(request.waypoints, speed_m_s=request.speed_m_s)
            if request.leg_speeds is not None:
                mission.set_leg_speeds(request.leg_speeds)
            mission_id = await flight.start_mission(
                mission,
                request.control_mode,
                force=command.force,
                zones=request.zones,
                refly=command.refly,
            )
            self._mission_commands[mission_id] = command.id
            return Result.success(
                command.id,
                command.command,
                mission_id=mission_id,
                waypoints=len(request.waypoints),
                legs=len(mission.legs),
                speed_m_s=request.speed_m_s,
                control=request.control_mode,
                **({"notes": request.notes} if request.notes else {}),
                **({"leg_speeds_m_s": request.leg_speeds} if request.leg_speeds else {}),
                **(
                    {"rally_points": [list(p) for p in request.rally_points]}
                    if request.rally_points
                    else {}
                ),
            )
        if isinstance(command, MissionPause):
            await self._require_flight("pause").pause()
        elif isinstance(command, MissionResume):
            await self._require_flight("resume").resume()
        elif isinstance(command, MissionAbort):
            await self._require_flight("abort").abort()
        elif isinstance(command, Hold):
            done = await self._require_flight("hold").hold(force=command.force)
            return Result.success(command.id, command.command, **done)
        elif isinstance(command, ForceMapSet):
            flight = self._require_flight("set the force map")
            info = await asyncio.to_thread(_load_map_payload, command)
            flight.predictive.set_map(info.pop("map"))
            log.info("force map set by %s: %s", command.id, info)
            return Result.success(command.id, command.command, **info)
        elif isinstance(command, ControlModeCommand):
            self._require_flight("change the control mode").set_control_mode(command.mode)
            return Result.success(command.id, command.command, mode=command.mode)
        return Result.success(command.id, command.command)

    # -- telemetry and state ------------------------------------------------------------

    def telemetry(self) -> Telemetry | None:
        """The latest telemetry; None while there is no vehicle position."""
        if self.flight is None:
            return None
        snap = self._snapshot(self.flight)
        v = snap.vehicle
        if v is None:
            return None
        st = snap.status
        # `t` is when the vehicle sampled its position, on the wall clock.
        t = time.time() - (time.monotonic() - v.position_t) if v.position_t else snap.t
        sp = st.setpoint
        action = st.failsafe.action.slug
        return Telemetry(
            t=t,
            lat=v.lat,
            lon=v.lon,
            heading_deg=snap.heading_deg(),
            sog_m_s=v.sog_m_s,
            cog_deg=snap.cog_deg(),
            armed=v.armed,
            flight_mode=v.flight_mode,
            connected=bool(snap.connected),
            control_mode=_mode(st.mode_active or st.mode_requested),
            control_mode_requested=_mode(st.mode_requested),
            wind=_wind(snap.force),
            current=_current(snap.force),
            setpoint=None if sp is None else LatLon(lat=sp.lat, lon=sp.lon),
            leg=st.leg,
            xte_m=st.xte_m,
            mission_state=st.mission_state,
            battery_pct=None if v.battery_remaining is None else 100.0 * v.battery_remaining,
            failsafe=None if action == "continue" else action,
            failsafe_reason=st.failsafe.reason,
            drift_since_hold_m=st.drift_since_hold_m,
            sensors={n: SensorCountsOut.of(c) for n, c in snap.sensors.items()} or None,
            effect_model=snap.effect_model,
        )

    def state(self) -> State:
        """Mission, control and health, built only from slowly changing values."""
        health: dict[str, Any] = {"status": self.status_text, "version": __version__}
        if self.flight is None and self.stopping and self._last_state is not None:
            last = self._last_state
            return last.model_copy(update={"health": {**last.health, **health}})
        if self.flight is None:
            health["vehicle_connected"] = False
            return State(
                control=ControlInfo(requested=self.settings.control.mode, active="off"),
                health=health,
            )
        snap = self._snapshot(self.flight, max_age_s=0.5)
        st = snap.status
        mission = snap.mission or {}
        health.update(
            vehicle_connected=snap.connected,
            flight_mode=snap.vehicle.flight_mode if snap.vehicle is not None else None,
            armed=snap.vehicle.armed if snap.vehicle is not None else None,
            watchdog_tripped=snap.watchdog_tripped,
            sensors=dict(snap.sensor_status),
            # Sentence types each port receives but companiond does not read (rarely changes).
            sensor_unknown_types={n: list(c.unknown_types) for n, c in snap.sensors.items()},
            recorder_error=snap.recorder.error if snap.recorder is not None else None,
            effect_model=snap.effect_model.get("name"),
            effect_adaptive=_state_adaptive(snap.effect_model),
            wheel_scale=_state_wheel_scale(snap.effect_model),
            autopilot_messages=list(snap.autopilot_messages),
            autopilot_tuning=None if snap.tuning is None else snap.tuning.state_dict(),
        )
        legs = mission.get("n_legs")
        waypoints = mission.get("waypoints")
        self._last_state = State(
            mission=MissionInfo(
                state=st.mission_state or "idle",
                id=st.mission_id,
                command_id=self._mission_commands.get(st.mission_id or ""),
                waypoints=len(waypoints) if isinstance(waypoints, list) else None,
                legs=legs if isinstance(legs, int) else None,
                leg=st.leg,
                speed_m_s=mission.get("speed_m_s"),
                interrupted=st.interrupted,
                resumable=snap.resumable,
            ),
            failsafe=_state_failsafe(snap.failsafe_dict()),
            control=ControlInfo(
                requested=_mode(st.mode_requested),
                active=_mode(st.mode_active),
                fallback_reason=st.fallback_reason,
            ),
            health=health,
        )
        return self._last_state


def _state_adaptive(info: dict[str, Any]) -> dict[str, Any] | None:
    # Published on change: what the adaptation learnt, rounded so it changes slowly
    # (telemetry's `effect_model` has every figure).
    a = info.get("adaptive")
    if not isinstance(a, dict):
        return None
    return {
        "in_use": bool(a.get("in_use")),
        "parameters": {k: round(float(v), 2) for k, v in (a.get("parameters") or {}).items()},
    }


def _state_wheel_scale(info: dict[str, Any]) -> dict[str, Any] | None:
    # Per water-speed port: whether the learnt factor flies, and the factor to 0.01.
    ws = info.get("wheel_scale")
    if not isinstance(ws, dict) or not ws:
        return None
    return {
        port: {"in_use": bool(w.get("in_use")), "factor": round(float(w.get("factor", 1.0)), 2)}
        for port, w in ws.items()
        if isinstance(w, dict)
    }


def _sigma(force: ForceEstimate | None, which: str) -> float | None:
    # The filter's 1-sigma per axis, for the dashboard's uncertainty circles.
    if force is None:
        return None
    sigma = force.wind_sigma_m_s if which == "wind" else force.current_sigma_m_s
    return None if sigma is None or not math.isfinite(sigma) else float(sigma)


def _present(valid: bool, speed: float | None, deg: float | None) -> tuple[float, float] | None:
    # Absent, never zero: only a valid, whole vector goes out.
    return (speed, deg) if valid and speed is not None and deg is not None else None


def _wind(f: ForceEstimate | None) -> WindOut | None:
    w = None if f is None else _present(f.wind_valid, f.wind_speed_m_s, f.wind_from_deg)
    return (
        None if w is None else WindOut(speed_m_s=w[0], from_deg=w[1], sigma_m_s=_sigma(f, "wind"))
    )


def _current(f: ForceEstimate | None) -> CurrentOut | None:
    c = None if f is None else _present(f.current_valid, f.current_speed_m_s, f.current_to_deg)
    if c is None:
        return None
    return CurrentOut(speed_m_s=c[0], to_deg=c[1], sigma_m_s=_sigma(f, "current"))


def _state_failsafe(fs: dict[str, Any]) -> dict[str, Any]:
    # The state is published on change: the live error of the keep and the drift move every
    # tick, so the state carries them rounded to the metre (telemetry has them exactly).
    out = dict(fs)
    keeping = out.get("keeping")
    if isinstance(keeping, dict):
        keeping = {k: v for k, v in keeping.items() if k not in ("error_m", "remaining_s")}
        out["keeping"] = keeping
    drift = out.get("drift_since_hold_m")
    out["drift_since_hold_m"] = None if drift is None else round(float(drift))
    out["conditions"] = [
        {k: v for k, v in c.items() if k != "for_s"} for c in out.get("conditions", [])
    ]
    return out


class Daemon:
    """Runs Flight and the MQTT link under one TaskGroup until SIGTERM/SIGINT or `stop()`."""

    def __init__(self, settings: Settings, *, notifier: Notifier | None = None) -> None:
        self.settings = settings
        self.notifier = notifier or Notifier()
        self.adapter = FlightAdapter(settings)
        self.link: MqttLink | None = None
        self.exit_code = 0
        self._stop = asyncio.Event()
        self._ready = asyncio.Event()
        self._last_watchdog = 0.0
        self._watchdog_every = (self.notifier.watchdog_s or 0.0) / 4.0

    def stop(self) -> None:
        """Begin an orderly stop (what SIGTERM does)."""
        self._stop.set()

    async def wait_ready(self) -> None:
        """Return once the vehicle is up and the instrument readers are started."""
        await self._ready.wait()

    def _status(self, text: str) -> None:
        self.adapter.status_text = text
        self.notifier.status(text)
        if self.link is not None:
            self.link.state_changed()

    async def run(self) -> int:
        """Run until stopped; return the exit code (0 after an orderly stop)."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self._on_signal, sig)
        try:
            async with asyncio.TaskGroup() as tg:
                mqtt_task = None
                if self.settings.mqtt.enabled:
                    from companiond.mqtt.client import MqttLink

                    self.link = MqttLink(self.settings.mqtt, self.adapter, self.adapter)
                    if self.settings.survey.enabled:
                        from companiond.mqtt.periodic import Periodic

                        self.link.periodic.append(
                            Periodic(
                                "soundings",
                                self.adapter.soundings,
                                self.settings.survey.publish_interval_s,
                            )
                        )
                    mqtt_task = tg.create_task(self.link.run(), name="mqtt")
                flight_task = tg.create_task(self._fly_guarded(), name="flight")
                idle = tg.create_task(self._idle_watchdog(), name="idle watchdog")
                await self._stop.wait()
                idle.cancel()
                await self._shutdown(flight_task, mqtt_task)
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
            self.notifier.close()
        log.info("companiond stopped (exit %d)", self.exit_code)
        return self.exit_code

    def _on_signal(self, sig: signal.Signals) -> None:
        if not self._stop.is_set():
            log.info("%s: stopping (HOLD, offline, flush)", sig.name)
        self._stop.set()

    async def _shutdown(
        self, flight_task: asyncio.Task[None], mqtt_task: asyncio.Task[None] | None
    ) -> None:
        self.notifier.stopping("stopping: HOLD, offline, flush")
        deadline = asyncio.get_running_loop().time() + STOP_BUDGET_S
        flight = self.adapter.flight
        if flight is not None:
            flight.loop.set_stopping()
        if flight is not None and (
            flight.starting
            or flight.snapshot(loop_stats=False).status.mission_state in ("running", "paused")
        ):
            # Abort first so the state says so and no setpoint follows the HOLD; a start
            # still arming is pre-empted (answered, held, disarmed) while the vehicle is up.
            # Without a mission nothing is commanded: leaving Flight holds only if in
            # OFFBOARD, so an operator driving in MANUAL keeps the boat.
            try:
                async with asyncio.timeout(HOLD_BUDGET_S):
                    await flight.abort()
            except Exception as exc:
                log.warning("abort on stop failed (%s); leaving Flight holds", exc)
        self.adapter.stopping = True
        self.adapter.status_text = "stopped"
        if self.link is not None:
            self.link.state_changed()
            await asyncio.sleep(0)
        # Leaving Flight stops the loop, holds, then flushes and closes the recorder.
        flight_task.cancel()
        remaining = max(0.5, deadline - asyncio.get_running_loop().time() - 0.7)
        with contextlib.suppress(asyncio.CancelledError, TimeoutError, Exception):
            await asyncio.wait_for(asyncio.shield(flight_task), remaining)
        if mqtt_task is not None and self.link is not None:
            await self.link.stop()
            remaining = max(0.3, deadline - asyncio.get_running_loop().time())
            try:
                await asyncio.wait_for(asyncio.shield(mqtt_task), remaining)
            except TimeoutError:
                log.warning("MQTT did not stop in time; leaving it to the Last Will")
                mqtt_task.cancel()

    def _on_tick(self) -> None:
        # WATCHDOG=1 comes from the loop itself: no tick, no ping, systemd restarts us.
        if self._watchdog_every > 0.0:
            now = time.monotonic()
            if now - self._last_watchdog >= self._watchdog_every:
                self._last_watchdog = now
                self.notifier.watchdog()

    async def _idle_watchdog(self) -> None:
        # While there is no control loop (the autopilot is being retried after a loss), the
        # event loop itself is what systemd watches; the loop's tick takes over once it runs.
        if self._watchdog_every <= 0.0:
            return
        while True:
            await asyncio.sleep(self._watchdog_every)
            if self.adapter.flight is None:
                self.notifier.watchdog()

    def _on_event(self, kind: str, text: str) -> None:
        log.debug("flight event %s: %s", kind, text)
        self.adapter.invalidate()
        if self.link is not None:
            self.link.state_changed()

    async def _fly_guarded(self) -> None:
        try:
            await self._fly()
        except Exception:
            # Not a link problem: a bug or a broken part. Stop in order (HOLD, offline) and
            # exit non-zero so that systemd restarts the service.
            log.exception("flight failed; stopping")
            self.exit_code = 1
            self._status("failed: see the log")
            self._stop.set()

    async def _fly(self) -> None:
        from companiond.boat.flight import Flight
        from companiond.vehicle import VehicleError

        delay = RETRY_MIN_S
        while True:
            self._status(f"connecting to the autopilot on {self.settings.vehicle.connection}")
            try:
                async with Flight(self.settings) as flight:
                    flight.on_tick(self._on_tick)
                    flight.on_event(self._on_event)
                    if self.link is not None:
                        # Telemetry leaves as soon as a fresh fix exists (the link rate-limits).
                        flight.vehicle.on_fix(
                            self.link.sample_ready, wanted=self.link.sample_wanted
                        )
                    self.adapter.flight = flight
                    delay = RETRY_MIN_S
                    text = (
                        f"flying: autopilot up, {len(self.settings.sensors)} instrument "
                        f"port(s), control {flight.loop.mode}"
                    )
                    self.notifier.ready(text)
                    self._status(text)
                    self._ready.set()
                    log.info("companiond %s ready", __version__)
                    try:
                        await asyncio.Event().wait()  # until the shutdown cancels us
                    finally:
                        self.adapter.flight = None
            except* VehicleError as group:
                exc = group.exceptions[0]
                self._status(f"autopilot unavailable: {exc}; retrying in {delay:.0f} s")
                log.warning("autopilot unavailable (%s); retrying in %.0f s", exc, delay)
            await asyncio.sleep(delay)
            delay = min(delay * 2.0, RETRY_MAX_S)


def run(settings: Settings) -> int:
    """Run the daemon in a fresh event loop; the exit code for the process."""
    return asyncio.run(Daemon(settings).run())

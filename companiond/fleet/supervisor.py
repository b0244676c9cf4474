"""The shore supervisor: dispatches the pieces, follows the boats, re-plans, keeps them apart.

One MQTT 5 connection (any MQTT 5 broker: nothing here is mosquitto's own), and the boats'
telemetry on an MQTT 3.1.1 connection of its own (`companiond.fleet.telemetry`; with an
account, only when `fleet.telemetry_username` gives it one). It commands each
boat on `<root>/<boat>/cmd/by/<account>` (plain `cmd` without an account), asks for the
results on its own response topic `<root>/<boat>/cmd/result/<account>`, and every command
carries an MQTT 5 message expiry, so one queued past it (a boat behind a cut LTE link) never
runs. It owns `<root>/fleet/<survey>/...`: `supervisor` (the retained claim, cleared by its
last will), `assignment` (retained), `events` (re-plans, refusals, waits) and `summary`.

Failures, each moving the boat's remaining lanes to the others (`model.replan`): its status
`offline` (the daemon's last will), its mission aborted, held by its failsafe longer than
`fleet.held_limit_s`, no progress for `fleet.stuck_s`, a refused `mission.start`, a boat no
status of which is on the broker (unknown id), a boat already flying another mission.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import logging
import math
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import aiomqtt
import numpy as np
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from companiond import geo
from companiond.aio import stop_task
from companiond.config import FleetConfig, MqttConfig
from companiond.fleet import separation
from companiond.fleet.model import (
    OPEN,
    PLAN_AHEAD_S,
    Assignment,
    BoatPlan,
    CurrentFn,
    FleetError,
    Obstacle,
    Piece,
    TransitFn,
    WaterFn,
    around,
    hulls,
    leg_fraction,
    replan,
    reroute,
    straight,
    tidy,
)
from companiond.fleet.telemetry import TelemetryLink, TelemetryRefusedError

log = logging.getLogger(__name__)

# Failsafe actions that hold a boat (`fallback` and `continue` fly on).
HELD = frozenset({"station_keep", "hold", "rtl", "hands_off"})
RESYNC_S = 5.0  # a boat we let go that still shows paused is sent its resume again
READY_AGE_S = 5.0  # telemetry this recent: the boat's daemon has its autopilot
SESSION_TAKEN_OVER = 142  # MQTT 5 DISCONNECT reason: another connection took our client id
# How often every boat's work is looked at against the failed boats' water as it grows, s.
REROUTE_S = 2.0
# On a stop, the session's tasks are cancelled again this often until they end.
STOP_RECANCEL_S = 1.0
# A failed boat still online whose obstacle is moved to where it is now once it has gone this
# far from where the obstacle has it, m.
FOLLOW_M = 1.0
FRESH_S = 2.0  # a failed boat's telemetry this recent says how fast it went when it failed


class SupervisorRefusedError(FleetError):
    """Another supervisor holds the survey, or took this connection over."""


@dataclass
class BoatLive:
    """What the supervisor has heard from one boat."""

    status: str | None = None  # online / offline, None: nothing retained
    state: dict[str, Any] | None = None
    pos: tuple[float, float] | None = None  # local (north, east)
    sog: float = 0.0
    cog: float | None = None  # its course over ground, rad (telemetry's cog_deg)
    tel_mono: float | None = None  # when the last telemetry arrived (monotonic)
    # The latest telemetry payload not read into the model yet (see `_take_telemetry`).
    tel_raw: bytes | None = None
    tel_leg: int | None = None
    failsafe: str | None = None
    failsafe_reason: str | None = None
    held_since: float | None = None
    progress_m: float = 0.0
    progress_mono: float | None = None
    progress_piece: str | None = None  # the piece progress_m is of
    sent_mono: float | None = None  # when the open mission.start went out
    commands: int = 0
    track: list[tuple[float, float]] = field(default_factory=list)  # local, 1 point a second
    track_mono: float = 0.0
    max_xte_m: float = 0.0
    first_run_mono: float | None = None
    last_done_mono: float | None = None
    go_mono: float | None = None  # when we last told it to go on after a wait
    # Parking (a boat with nothing left, sent out of the others' way): its mission's id,
    # the way there (local) and where it ends; when we last chose; an abort sent for it.
    park_id: str | None = None
    park_route: list[tuple[float, float]] = field(default_factory=list)
    park_mono: float = -math.inf
    park_aborted: bool = False
    park_clear_m: float = math.inf  # how clear of the routes its spot was when chosen
    parks: int = 0
    start_held_for: str | None = None  # its next start waits until this boat has passed
    # The boat's own broker's bridge to shore (its notification topic: 1 up, 0 down, the
    # 0 being the bridge's last will on the shore broker), None: no bridge heard of.
    bridge_up: bool | None = None
    bridge_mono: float | None = None


@dataclass(frozen=True, slots=True)
class Topics:
    """The fleet's topics."""

    root: str
    survey: str
    account: str | None

    def boat(self, bid: str, leaf: str) -> str:
        """One of a boat's topics."""
        return f"{self.root}/{bid}/{leaf}"

    def cmd(self, bid: str) -> str:
        """Where the supervisor commands a boat (its own sender lane with an account)."""
        return self.boat(bid, f"cmd/by/{self.account}" if self.account else "cmd")

    def reply(self, bid: str) -> str:
        """The supervisor's response topic for a boat's results."""
        return self.boat(bid, f"cmd/result/{self.account or 'fleet-' + self.survey}")

    def fleet(self, leaf: str) -> str:
        """One of the survey's own topics."""
        return f"{self.root}/fleet/{self.survey}/{leaf}"


class Supervisor:
    """Carries one assignment to its end over MQTT (see the module doc)."""

    # Check each tick's movers, made once, against the model now (`_movers_now`): the
    # fleet's tests turn it on.
    check_movers = False
    # The tick as it was before it was made cheaper (every boat's mover made for each use,
    # each prediction by itself, no transit kept): the reference the tests compare with.
    reference_tick = False

    def __init__(
        self,
        assignment: Assignment,
        mqtt: MqttConfig,
        fleet: FleetConfig,
        *,
        transit: TransitFn = straight,
        current: CurrentFn | None = None,
        water: WaterFn | None = None,
        say: Callable[[str], None] | None = None,
        view: Callable[[str], None] | None = None,
        freeze_gc: bool = False,
    ) -> None:
        for bid in assignment.boats:
            if bid == "fleet" or any(c in bid for c in "/#+ "):
                raise FleetError(f"boat id {bid!r} cannot be a topic level of its own")
        self.a = assignment
        self.mqtt = mqtt
        self.cfg = fleet
        self.transit = transit
        self.current = current  # the predicted current the re-plan balances against
        self.water = water  # whether a local point is on the water (transits round hulls)
        self.topics = Topics(mqtt.topic_root, assignment.survey, mqtt.username)
        self.live: dict[str, BoatLive] = {b: BoatLive() for b in assignment.boats}
        self.token = uuid.uuid4().hex[:12]
        self.since = time.time()
        self.events: list[dict[str, Any]] = []
        self._say = say or (lambda m: log.info("%s", m))
        self._view = view
        self._client: aiomqtt.Client | None = None
        self._dirty = True
        self._published_mono = -math.inf
        self._done = asyncio.Event()
        self._refused: SupervisorRefusedError | None = None
        self._retained_assignment: dict[str, Any] | None = None
        self._claim: dict[str, Any] | None = None
        self._claimed = False
        self._frame = (assignment.origin, assignment.frame)
        # This tick's movers, by boat, made once (the held starts, then the rule): a boat
        # the tick changed since is made again (`_stale`), and every boat after anything
        # else may have changed the model (a message, an operator: `_generation`).
        self._tick_movers: dict[str, separation.Mover | None] | None = None
        self._tick_movers_gen = 0
        self._generation = 0
        self._stale: set[str] = set()
        self._tick_boats: dict[str, BoatPlan] | None = None  # the boats they were made of
        self._hops_of: TransitFn | None = None  # the transit `_hops` are of
        # This tick's held starts made at once (`_held_starts`): by boat, from where, along
        # what, and the boat it waits for; good while `_held_token` is still so.
        self._held_pre: dict[
            str, tuple[tuple[float, float], list[tuple[float, float]], str | None]
        ] = {}
        self._held_version = 0
        self._held_token: tuple[int, int] | None = None
        # This tick's transits from where a pending boat is to its piece's start.
        self._hops: dict[
            tuple[tuple[float, float], tuple[float, float]], list[tuple[float, float]]
        ] = {}
        # The held starts' tracks of this tick, by boat, made at once with the flying
        # boats' (from where and along what each was made: used only while still so).
        self._start_tracks: dict[str, tuple[tuple[float, float], list[tuple[float, float]],
                                            np.ndarray]] = {}  # fmt: skip
        self._brake_unknown: set[str] = set()  # boats said once to publish no braking figures
        self._tel_prefix = f"{self.topics.root}/"
        # The telemetry link's thread keeps payloads (`_take_telemetry`); the tick takes them.
        self._tel_lock = threading.Lock()
        self._link: TelemetryLink | None = None
        # The process is the supervisor's (`fleet run`): after the start, gc.freeze().
        self._freeze_gc = freeze_gc
        # When each obstacle's boat last sent telemetry before it failed (its return: newer).
        self._obstacle_tel: dict[str, float | None] = {}
        self._rerouted_mono = -math.inf  # when every boat's work was last looked at so

    @property
    def frame(self) -> geo.Origin:
        """The survey's local frame."""
        if self._frame[0] != self.a.origin:  # a retained assignment was adopted
            self._frame = (self.a.origin, self.a.frame)
        return self._frame[1]

    # -- the connection -----------------------------------------------------------------

    def _make_client(self) -> aiomqtt.Client:
        m = self.mqtt
        tls = None
        if m.tls is not None:
            tls = aiomqtt.TLSParameters(
                ca_certs=str(m.tls.ca_certs) if m.tls.ca_certs else None,
                certfile=str(m.tls.certfile) if m.tls.certfile else None,
                keyfile=str(m.tls.keyfile) if m.tls.keyfile else None,
            )
        if m.protocol != "5":
            raise FleetError(
                'the fleet supervisor needs MQTT 5 ([mqtt] protocol = "5"): response '
                "topics and message expiry"
            )
        return aiomqtt.Client(
            m.host,
            m.port,
            username=m.username,
            password=m.password.get_secret_value() if m.password is not None else None,
            # With an account the broker may force the client id to it (docs/fleet.md).
            identifier=m.username or f"companiond-fleet-{self.a.survey}-{self.token}",
            protocol=aiomqtt.ProtocolVersion.V5,
            will=aiomqtt.Will(self.topics.fleet("supervisor"), b"", qos=1, retain=True),
            keepalive=m.keepalive_s,
            timeout=10.0,
            tls_params=tls,
            tls_insecure=m.tls.insecure if m.tls is not None else None,
            queue_type=_inbox(self._take),
        )

    async def _run(self) -> Assignment:
        delay = self.mqtt.reconnect_min_s
        first = True
        while not self._done.is_set():
            try:
                async with self._make_client() as client:
                    self._client = client
                    delay = self.mqtt.reconnect_min_s
                    await self._session(client, first=first)
                    first = False
            except aiomqtt.MqttCodeError as exc:
                if exc.rc == SESSION_TAKEN_OVER:
                    raise SupervisorRefusedError(
                        f"another connection with account {self.mqtt.username!r} took this "
                        "session over (a second supervisor on this account?): stopping, the "
                        "boats carry on with their missions"
                    ) from None
                if first:
                    raise FleetError(f"cannot connect to the broker: {exc}") from None
                log.warning("broker connection lost (%s); again in %.1f s", exc, delay)
            except aiomqtt.MqttError as exc:
                if first:
                    raise FleetError(
                        f"cannot connect to the broker {self.mqtt.host}:{self.mqtt.port}: {exc}"
                    ) from None
                log.warning("broker connection lost (%s); again in %.1f s", exc, delay)
            finally:
                self._client = None
            if self._refused is not None:
                raise self._refused
            if not self._done.is_set():
                await asyncio.sleep(delay)
                delay = min(delay * 2, self.mqtt.reconnect_max_s)
        return self.a

    async def run(self) -> Assignment:
        """Supervise until every lane is done (or nothing is left that can be done)."""
        try:
            return await self._run()
        finally:
            link, self._link = self._link, None
            if link is not None:
                with contextlib.suppress(asyncio.CancelledError):
                    await link.stop()

    def _own_telemetry(self) -> bool:
        """Whether the telemetry comes on a connection of its own (see `FleetConfig`)."""
        cfg = self.cfg
        return cfg.telemetry_connection and (
            self.mqtt.username is None or cfg.telemetry_username is not None
        )

    async def _open_telemetry(self) -> None:
        """The telemetry connection, before the survey is claimed (a refusal claims nothing)."""
        if self._link is not None:
            return
        if not self._own_telemetry():
            if self.cfg.telemetry_connection:
                log.info(
                    "telemetry on the supervisor's MQTT 5 connection: [mqtt] has an account "
                    "and [fleet] no telemetry_username (docs/fleet.md, the ACL)"
                )
            return
        cfg = self.cfg
        if cfg.telemetry_username is not None and cfg.telemetry_username == self.mqtt.username:
            raise FleetError(
                f"[fleet] telemetry_username {cfg.telemetry_username!r} is the supervisor's own "
                "account: the telemetry connection needs an account of its own (a broker that "
                "makes the client id the account's would let each connection take the other's "
                "session over; docs/fleet.md, the ACL)"
            )
        link = TelemetryLink(
            self.mqtt,
            client_id=cfg.telemetry_username
            or f"companiond-fleet-{self.a.survey}-{self.token}-telemetry",
            username=cfg.telemetry_username,
            password=(
                cfg.telemetry_password.get_secret_value()
                if cfg.telemetry_password is not None
                else None
            ),
            take=self._take_link,
        )
        link.follow(self._telemetry_topics(list(self.a.boats)))
        try:
            await link.start()
        except (OSError, TelemetryRefusedError) as exc:
            raise FleetError(str(exc)) from None
        self._link = link

    async def _session(self, client: aiomqtt.Client, *, first: bool) -> None:
        # Reading first: what the subscriptions bring is handled as it comes.
        reader = asyncio.create_task(self._reader(client))
        work = asyncio.create_task(self._start_and_loop(client, first=first))
        claimed = False
        try:
            try:
                await asyncio.wait({reader, work}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                claimed = self._claimed
                await self._stop_session_tasks(work, reader)
            for task in (work, reader):
                if not task.cancelled() and task.exception() is not None:
                    raise task.exception()  # type: ignore[misc]
        finally:
            # Also when cancelled (Ctrl-C: asyncio.run cancels the run).
            if claimed and self._refused is None:
                # Stopping (done, Ctrl-C): the claim is ours to clear; a clean DISCONNECT
                # sends no last will. A killed supervisor's is cleared by its will.
                with contextlib.suppress(aiomqtt.MqttError, asyncio.CancelledError):
                    async with asyncio.timeout(2):
                        await client.publish(
                            self.topics.fleet("supervisor"), b"", qos=1, retain=True
                        )

    async def _stop_session_tasks(self, *tasks: asyncio.Task[None]) -> None:
        """Stop the session's tasks still running, each to its end, and retrieve what each
        ended with (raised by the session after); a cancellation of ours comes after."""
        cancelled = False
        for task in tasks:
            if task.done():
                continue
            # Cancelled again if it runs on (a cancellation lost in aiomqtt's publish): an
            # awaited task that ran on hung a Ctrl-C in CI.
            try:
                await stop_task(task, recancel_s=STOP_RECANCEL_S)
            except asyncio.CancelledError:
                cancelled = True
            except Exception:  # the session raises it, from the task
                pass
        for task in tasks:
            if not task.cancelled():
                # Retrieved, so that a task the session does not raise for (the reader,
                # when the work failed first) is not logged as never retrieved.
                task.exception()
        if cancelled:
            raise asyncio.CancelledError

    def _telemetry_topics(self, boats: list[str]) -> list[str]:
        return [self.topics.boat(bid, "telemetry") for bid in boats]

    async def _follow(self, client: aiomqtt.Client, boats: list[str]) -> None:
        """Subscribe to the boats' topics, 50 boats a SUBSCRIBE (one round trip each)."""
        t = self.topics
        own = self._own_telemetry()
        if own and self._link is not None:
            self._link.follow(self._telemetry_topics(boats))
        for i in range(0, len(boats), 50):
            subs: list[tuple[str, int]] = []
            for bid in boats[i : i + 50]:
                subs += [(t.boat(bid, "status"), 1), (t.boat(bid, "state"), 1),
                         (t.reply(bid), 1), (t.boat(bid, "bridge"), 1)]  # fmt: skip
                if not own:
                    subs.append((t.boat(bid, "telemetry"), 0))
            await client.subscribe(subs)

    async def _start_and_loop(self, client: aiomqtt.Client, *, first: bool) -> None:
        t = self.topics
        await client.subscribe(
            [(t.fleet("supervisor"), 1), (t.fleet("assignment"), 1), (t.fleet("clear"), 1)]
        )
        await self._follow(client, list(self.a.boats))
        if first:
            await self._start(client)
        else:
            await self._open_telemetry()
            await self._claim_survey(client)
        self._claimed = True
        await self._loop(client)

    async def _reader(self, client: aiomqtt.Client) -> None:
        async for msg in client.messages:
            try:
                self._on_message(msg)
            except Exception:
                log.exception("message on %s not handled", msg.topic.value)

    # -- the start: claim the survey, adopt what is retained, look at the boats ----------

    async def _start(self, client: aiomqtt.Client) -> None:
        await asyncio.sleep(min(self.cfg.discover_s, 1.0))  # the retained messages arrive
        claim = self._claim
        if claim and claim.get("id") != self.token:
            raise SupervisorRefusedError(
                f"survey {self.a.survey!r} is supervised already (supervisor {claim.get('id')} "
                f"of {claim.get('account') or 'no account'} on {claim.get('host')}, pid "
                f"{claim.get('pid')}, since {_utc(claim.get('since'))}): stop it first; a "
                "supervisor that died is cleared by its last will"
            )
        await self._open_telemetry()
        await self._claim_survey(client)
        old = self._retained_assignment
        if old is not None and old.get("survey") == self.a.survey and not old.get("finished"):
            try:
                prev = Assignment.from_dict(old)
            except FleetError as exc:
                self._say(f"the retained assignment is unreadable ({exc}); starting anew")
            else:
                if set(prev.boats) != set(self.a.boats):
                    self._say(
                        f"the retained assignment of {self.a.survey!r} has boats "
                        f"{', '.join(prev.boats)}: carrying on with it, not with the ones given"
                    )
                self.a = prev
                self.live = {b: self.live.get(b, BoatLive()) for b in prev.boats}
                self._say(
                    f"carrying on with the retained assignment of {prev.survey!r} (version "
                    f"{prev.version}, {len(prev.units_done())} of {prev.units} lanes done)"
                )
                await self._follow(client, list(prev.boats))
                await asyncio.sleep(min(self.cfg.discover_s, 1.0))
        deadline = time.monotonic() + self.cfg.discover_s
        # Polling: the retained messages of several topics have no one event to wait on.
        # A boat is ready once its telemetry flows (the daemon has its autopilot).
        while time.monotonic() < deadline and any(  # noqa: ASYNC110
            lv.status is None or lv.state is None or (lv.status == "online" and not self._ready(b))
            for b, lv in self.live.items()
        ):
            await asyncio.sleep(0.1)
        for bid, boat in self.a.boats.items():
            self._check_boat(bid, boat)
        self._dirty = True
        if self._freeze_gc:
            # What start-up made (modules, the plan, the boats' state) lives to the end: out
            # of the collector's reach, a full collection takes ~1 ms instead of 40-140 ms
            # (bench/fleet.py, 200 boats), which held the GIL and the telemetry thread.
            gc.freeze()

    def _ready(self, bid: str) -> bool:
        """Whether a boat can take a mission now: online, its telemetry fresh."""
        lv = self.live[bid]
        fresh = lv.tel_mono is not None and time.monotonic() - lv.tel_mono < READY_AGE_S
        return lv.status == "online" and fresh

    def _check_boat(self, bid: str, boat: BoatPlan) -> None:
        """At the start: refuse a boat that is unknown, offline or on another mission."""
        if not boat.active or boat.current is None:
            return
        lv = self.live[bid]
        ours = {p.id for p in boat.pieces}
        mission = (lv.state or {}).get("mission") or {}
        if lv.status is None:
            self._fail(
                bid,
                f"unknown boat id: nothing on {self.topics.boat(bid, 'status')} (is its daemon "
                "running, and is the id its [mqtt] vehicle_id?)",
                status="unknown",
            )
        elif lv.status != "online":
            self._fail(bid, f"offline ({self.topics.boat(bid, 'status')} says {lv.status})")
        elif (
            mission.get("state") in ("running", "paused") and mission.get("command_id") not in ours
        ):
            self._fail(
                bid,
                f"already on a mission ({mission.get('id')}, started by command "
                f"{mission.get('command_id')!r}): abort it, or leave the boat out",
                status="refused",
            )

    async def _claim_survey(self, client: aiomqtt.Client) -> None:
        body = {
            "id": self.token,
            "since": self.since,
            "account": self.mqtt.username,
            "host": socket.gethostname(),
            "pid": os.getpid(),
        }
        await client.publish(
            self.topics.fleet("supervisor"), json.dumps(body).encode(), qos=1, retain=True
        )

    # -- messages -------------------------------------------------------------------------

    def _on_message(self, msg: aiomqtt.Message) -> None:
        topic = msg.topic.value
        payload = msg.payload if isinstance(msg.payload, bytes) else b""
        t = self.topics
        if not topic.endswith("/telemetry"):
            # Anything but telemetry (kept, read at the tick) may change the model: what the
            # tick made of it (`_tick_movers`) is made again.
            self._generation += 1
        if topic == t.fleet("supervisor"):
            self._on_claim(payload)
            return
        if topic == t.fleet("clear"):
            if msg.retain:
                # Retained, it would clear a hull for every supervisor of the survey to come
                # (a restarted one too), long after the operator saw it gone.
                self._say(f"a retained message on {topic} is not acted on (publish it unretained)")
                return
            self._on_clear(payload)
            return
        if topic == t.fleet("assignment"):
            with contextlib.suppress(ValueError):
                doc = json.loads(payload) if payload else None
                if isinstance(doc, dict) and self._retained_assignment is None:
                    self._retained_assignment = doc
            return
        parts = topic.split("/")
        prefix = t.root.split("/")
        if parts[: len(prefix)] != prefix or len(parts) < len(prefix) + 2:
            return
        bid, leaf = parts[len(prefix)], "/".join(parts[len(prefix) + 1 :])
        if bid not in self.live:
            return
        if leaf == "telemetry":
            self._take_telemetry(bid, payload)
            return
        # An event may re-plan from the boats' positions: the latest telemetry first.
        self.fold_telemetry()
        if leaf == "status":
            self._on_status(bid, payload.decode(errors="replace"))
        elif leaf == "state":
            self._on_state(bid, payload)
        elif leaf == "bridge":
            self._on_bridge(bid, payload)
        elif topic == t.reply(bid):
            self._on_result(bid, payload)

    def _on_claim(self, payload: bytes) -> None:
        try:
            claim = json.loads(payload) if payload else None
        except ValueError:
            claim = None
        self._claim = claim if isinstance(claim, dict) else None
        if self._claim is None or self._claim.get("id") == self.token:
            return
        other = (float(self._claim.get("since") or 0), str(self._claim.get("id")))
        if other < (self.since, self.token) and self._refused is None:
            # Two started together: the older one keeps the survey.
            self._refused = SupervisorRefusedError(
                f"supervisor {self._claim.get('id')} claimed survey {self.a.survey!r} first: "
                "stopping without commanding"
            )
            self._done.set()
        elif self._client is not None:
            client = self._client
            asyncio.get_running_loop().create_task(self._claim_survey(client))

    def _on_status(self, bid: str, text: str) -> None:
        lv = self.live[bid]
        before, lv.status = lv.status, text
        boat = self.a.boats[bid]
        if text == "offline" and before != "offline" and boat.active and boat.current:
            self._fail(bid, "offline (its last will: the daemon or its link is gone)")

    def _on_bridge(self, bid: str, payload: bytes) -> None:
        """Its LTE bridge went up or down: shown at once (its last will cannot cross a cut
        link: the boat's daemon is still connected to its own broker)."""
        text = payload.decode(errors="replace").strip()
        if text not in ("0", "1"):
            return
        up = text == "1"
        lv = self.live[bid]
        if lv.bridge_up is up:
            return
        was, lv.bridge_up, lv.bridge_mono = lv.bridge_up, up, time.monotonic()
        self._dirty = True
        if not up:
            self._event(
                "bridge",
                bid,
                f"{bid}: its bridge to the shore broker is down (the link, not the boat: it "
                "flies on; what it publishes and our commands wait, expiring ones are dropped)",
            )
        elif was is False:
            self._event("bridge", bid, f"{bid}: its bridge to the shore broker is up again")

    def _on_state(self, bid: str, payload: bytes) -> None:
        try:
            state = json.loads(payload)
        except ValueError:
            return
        if not isinstance(state, dict):
            return
        lv = self.live[bid]
        lv.state = state
        boat = self.a.boats[bid]
        mission = state.get("mission") or {}
        found = self.a.piece(str(mission.get("command_id")))
        if found is None or found[0].id != bid:
            return
        _, piece = found
        leg = mission.get("leg")
        st = mission.get("state")
        if isinstance(leg, int) and leg != piece.leg:
            piece.leg, piece.leg_fraction = leg, 0.0
            self._dirty = True
        if piece.state in ("pending", "sent") and st in ("running", "paused", "done"):
            piece.state = "running"
            lv.first_run_mono = lv.first_run_mono or time.monotonic()
            self._dirty = True
        if piece.state == "running" and st == "done":
            piece.state, piece.leg, piece.leg_fraction = "done", len(piece.units), 0.0
            lv.last_done_mono = time.monotonic()
            self._event("piece_done", bid, f"{bid} finished {piece.id}")
            boat.waiting_for = None
            self._dirty = True
        elif piece.state == "running" and st == "aborted" and boat.active:
            self._fail(bid, f"its mission was aborted ({mission.get('interrupted') or 'abort'})")
        fs = state.get("failsafe") or {}
        lv.failsafe = fs.get("action")
        lv.failsafe_reason = fs.get("reason")

    def _take(self, msg: aiomqtt.Message) -> bool:
        """Keep a boat's telemetry as its latest instead of queueing it (False: queue it)."""
        # aiomqtt's incoming queue (`_inbox`) calls this for every message, 1 000 a second
        # from 200 boats at 5 Hz: no parsing here, and no asyncio task per message.
        topic = msg.topic.value
        if not topic.endswith("/telemetry") or not topic.startswith(self._tel_prefix):
            return False
        bid = topic[len(self._tel_prefix) : -len("/telemetry")]
        if bid not in self.live or not isinstance(msg.payload, bytes):
            return False  # not a boat of ours: `_on_message` decides, as for any topic
        self._take_telemetry(bid, msg.payload)
        return True

    def _take_link(self, topic: str, payload: bytes) -> None:
        """A telemetry message from the link (on its thread: kept, nothing else)."""
        if topic.startswith(self._tel_prefix) and topic.endswith("/telemetry"):
            self._take_telemetry(topic[len(self._tel_prefix) : -len("/telemetry")], payload)

    def _take_telemetry(self, bid: str, payload: bytes) -> None:
        """Keep a boat's latest telemetry; the model reads it at the tick or an event."""
        lv = self.live.get(bid)
        if lv is not None:
            with self._tel_lock:
                lv.tel_raw, lv.tel_mono = payload, time.monotonic()

    def fold_telemetry(self) -> None:
        """Read each boat's latest telemetry into the model."""
        # The ones it replaced were older positions of the same boat: nothing reads the
        # model between two ticks but the events, which call this first.
        with self._tel_lock:
            fresh = [(bid, lv.tel_raw) for bid, lv in self.live.items() if lv.tel_raw is not None]
            for bid, _ in fresh:
                self.live[bid].tel_raw = None
        if fresh:
            self._generation += 1
        for bid, payload in fresh:
            if payload is not None:
                self._on_telemetry(bid, payload)

    def _on_telemetry(self, bid: str, payload: bytes) -> None:
        try:
            tel = json.loads(payload)
        except ValueError:
            return
        if not isinstance(tel, dict):
            return
        lv = self.live[bid]
        now = lv.tel_mono if lv.tel_mono is not None else time.monotonic()
        ob = self.a.obstacles.get(bid)
        if (
            ob is not None
            and ob.offline
            and lv.status == "online"
            and lv.tel_mono != self._obstacle_tel.get(bid)
        ):
            self.clear_obstacle(bid, "its telemetry is back")
        lat, lon = tel.get("lat"), tel.get("lon")
        if isinstance(lat, int | float) and isinstance(lon, int | float):
            lv.pos = self.frame.to_ned(float(lat), float(lon))
            if now - lv.track_mono >= 1.0:
                lv.track.append(lv.pos)
                lv.track_mono = now
        sog = tel.get("sog_m_s")
        lv.sog = float(sog) if isinstance(sog, int | float) else 0.0
        cog = tel.get("cog_deg")
        lv.cog = math.radians(cog) if isinstance(cog, int | float) and math.isfinite(cog) else None
        if ob is not None and not ob.offline and bid in self.a.obstacles:
            self._follow_obstacle(bid)
        leg = tel.get("leg")
        lv.tel_leg = leg if isinstance(leg, int) else None
        xte = tel.get("xte_m")
        if isinstance(xte, int | float) and math.isfinite(xte):
            lv.max_xte_m = max(lv.max_xte_m, abs(float(xte)))
        lv.failsafe = tel.get("failsafe")
        lv.failsafe_reason = tel.get("failsafe_reason")

    def _on_result(self, bid: str, payload: bytes) -> None:
        try:
            res = json.loads(payload)
        except ValueError:
            return
        if not isinstance(res, dict):
            return
        found = self.a.piece(str(res.get("id")))
        if found is None:
            return  # a pause, resume or hold: nothing to book
        _, piece = found
        if piece.state != "sent":
            return
        if res.get("ok"):
            piece.state = "running"
            self._say(f"{bid}: {piece.id} started ({res.get('legs')} legs)")
        else:
            err = res.get("error") or {}
            why = f"{err.get('code')}: {err.get('message')}"
            # The piece stays open until the re-plan moves it (and marks it so).
            self._fail(bid, f"refused its piece ({why})", status="refused")
        self._dirty = True

    # -- failures and re-plans ----------------------------------------------------------

    def _fail(self, bid: str, reason: str, *, status: str = "failed") -> None:
        boat = self.a.boats[bid]
        if not boat.active:
            return
        lv = self.live[bid]
        if status == "failed" and lv.pos is not None:
            # Its hull is still in the water: kept clear of until it is seen again.
            self._add_obstacle(bid, reason, offline=lv.status == "offline")
        boat.status = status  # type: ignore[assignment]
        # Out of the survey it waits for nobody: a "go on" would resume the mission of a
        # boat told to hold (the quick pond's dead b2 was sent one).
        boat.waiting_for = None
        positions = {b: lv.pos for b, lv in self.live.items() if lv.pos is not None}
        # A boat waiting for this one keeps its waiting_for: the next separation tick finds
        # nobody flying in its way and resumes it (clearing it here skipped that resume).
        notes = len(self.a.notes)
        r = replan(
            self.a,
            bid,
            reason,
            time.time(),
            positions=positions,
            transit=self.transit,
            max_piece_m=self.cfg.max_piece_m,
            current=self.current,
            min_separation_m=self.cfg.min_separation_m,
            hull_clearance_m=self.cfg.hull_clearance_m,
            water=self.water,
        )
        if status == "failed" and bid in self.a.obstacles:
            self._skip_on(bid, positions)
        if status == "failed" and self.live[bid].status == "online" and self._client is not None:
            # Alive but failed (held, stuck, aborted): never left in OFFBOARD uncommanded.
            client = self._client
            body = {"id": f"fail-{uuid.uuid4().hex[:8]}", "command": "hold"}
            asyncio.get_running_loop().create_task(_quiet(self._command(client, bid, body)))
        for note in self.a.notes[notes:]:
            self._event("note", bid, note)
        if r is None:
            self._event("failed", bid, f"{bid}: {reason}; nothing of its work was left")
        else:
            where = ", ".join(f"{k} {v:.0f} m" for k, v in r.moved_m.items()) or "nobody"
            self._event(
                "replan",
                bid,
                f"re-plan: {bid} {reason}; its lanes {r.units} go to {where}",
                replan=r.as_dict(),
            )
        self._dirty = True

    def _skip_on(self, failed: str | None, positions: dict[str, tuple[float, float]]) -> None:
        """Every other boat whose own work runs into a failed one (`failed`, or any as the
        water they may be in grows) skips that part: its rest is cut clear at the reach
        the re-plan cuts at (`reroute`), its running mission aborted, the rest sent anew."""
        self._rerouted_mono = time.monotonic()
        for oid, other in self.a.boats.items():
            if oid == failed or not other.active or other.current is None:
                continue
            running = other.current.state in ("sent", "running")
            if not reroute(
                self.a, oid, positions=positions, transit=self.transit,
                min_separation_m=self.cfg.min_separation_m, now=time.time(),
                hull_clearance_m=self.cfg.hull_clearance_m, water=self.water,
            ):  # fmt: skip
                continue
            what = failed or ", ".join(self.a.obstacles)
            self._event("skip", oid, f"{oid} skips the part of its lanes near {what}")
            self._dirty = True
            if running and self._client is not None:
                client = self._client
                body = {"id": f"skip-{uuid.uuid4().hex[:8]}", "command": "mission.abort"}
                asyncio.get_running_loop().create_task(_quiet(self._command(client, oid, body)))

    def _add_obstacle(self, bid: str, reason: str, *, offline: bool) -> None:
        """A failed boat becomes an obstacle: where it was seen, on to where it would stop,
        growing by its drift while it is not seen (docs/fleet.md, "A failed boat")."""
        lv = self.live[bid]
        assert lv.pos is not None
        # Where it was seen is where its telemetry last came from.
        age = 0.0 if lv.tel_mono is None else max(time.monotonic() - lv.tel_mono, 0.0)
        now = time.time()
        # Its speed as its telemetry said it; offline while on a mission (PX4 flies the last
        # setpoint, the survey's speed, for COM_OF_LOSS_T: a boat killed as it sped up from
        # a pause at 2.3 m/s glided 25 m, 18 m predicted from its sog), or with that
        # telemetry old (a link lost, its last will late), the survey's speed at least.
        driven = self._mission(bid).get("state") in ("running", "paused")
        fast = offline and (driven or age > FRESH_S)
        at, rest, via = self._hull_line(bid, max(lv.sog, self.a.speed_m_s) if fast else lv.sog)
        f = self.frame
        drift = self.cfg.hull_drift_m_s
        if self.current is not None:
            # The force map knows the water's current, not the wind's push on the hull: the
            # configured drift stays the least.
            cn, ce = self.current(at)
            drift = max(drift, math.hypot(cn, ce))
        self.a.obstacles[bid] = Obstacle(
            bid, f.to_geodetic(*at), f.to_geodetic(*rest), reason, now, offline,
            seen_t=now - age, drift_m_s=drift,
            via=None if via is None else f.to_geodetic(*via),
        )  # fmt: skip
        self._obstacle_tel[bid] = lv.tel_mono
        self._event(
            "obstacle",
            bid,
            f"{bid} is an obstacle in the water from where it was last seen to "
            f"{math.dist(at, rest):.0f} m on; kept {self.cfg.hull_clearance_m:g} m clear of, "
            f"more by {drift:g} m/s while it is not seen",
            obstacle=self.a.obstacles[bid].as_dict(),
        )

    def _hull_line(
        self, bid: str, speed: float
    ) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float] | None]:
        """Where a failed boat is (last seen), where it comes to rest from `speed`, and
        where along the route it had ahead if that is elsewhere (None).

        Its autopilot left without setpoints flies on for COM_OF_LOSS_T and HOLDs, and a
        hull without thrust glides: `hull_coast_s` of its speed, or its braking stop
        (`stop_m`: its figures, BRAKE_S without) if longer; straight on along its course
        over ground when it has one, and along the route it had ahead: its course, read as
        it sped up from a pause at 0.8 m/s, was 12° off where it glided (4.6 m to the side
        of the line, 18.6 m on), which the route had.
        """
        lv = self.live[bid]
        assert lv.pos is not None
        me = separation.Mover(bid, lv.pos, [], speed, 0.0, moving=True, brake=self._brake(bid))
        length = max(separation.stop_m(me), self.cfg.hull_coast_s * speed)
        routed = separation.along(lv.pos, self._route_ahead(bid)[1:], length)
        if lv.cog is None or lv.sog < 0.3:
            return lv.pos, routed, None
        n, e = lv.pos
        rest = (n + length * math.cos(lv.cog), e + length * math.sin(lv.cog))
        return lv.pos, rest, (routed if math.dist(routed, rest) >= FOLLOW_M else None)

    def _follow_obstacle(self, bid: str) -> None:
        """A failed boat still online is where its telemetry says, stopping from its speed
        now (it was told to hold): its obstacle goes with it, never older than that."""
        ob, lv = self.a.obstacles[bid], self.live[bid]
        if lv.pos is None:
            return
        f = self.frame
        at, rest, via = self._hull_line(bid, lv.sog)
        now = time.time()
        age = 0.0 if lv.tel_mono is None else max(time.monotonic() - lv.tel_mono, 0.0)
        ob.seen_t = now - age
        if (
            math.dist(at, f.to_ned(*ob.at)) < FOLLOW_M
            and math.dist(rest, f.to_ned(*ob.to)) < FOLLOW_M
            and (via is None) == (ob.via is None)
            and (via is None or ob.via is None or math.dist(via, f.to_ned(*ob.via)) < FOLLOW_M)
        ):
            return
        ob.at, ob.to = f.to_geodetic(*at), f.to_geodetic(*rest)
        ob.via = None if via is None else f.to_geodetic(*via)
        self._dirty = True

    def _on_clear(self, payload: bytes) -> None:
        """An operator's word on `fleet/<survey>/clear`: the boat id whose hull is gone."""
        bid = payload.decode(errors="replace").strip()
        if not self.clear_obstacle(bid):
            self._say(f"clear {bid!r}: no failed boat of that name is an obstacle")

    def clear_obstacle(self, bid: str, why: str = "cleared by the operator") -> bool:
        """Forget a failed boat's obstacle (it was seen again, or an operator cleared it)."""
        if self.a.obstacles.pop(bid, None) is None:
            return False
        self._generation += 1
        self._obstacle_tel.pop(bid, None)
        self._event("obstacle_cleared", bid, f"{bid} is no longer an obstacle: {why}")
        self._dirty = True
        return True

    def _event(self, kind: str, bid: str, text: str, **extra: Any) -> None:
        ev = {"t": round(time.time(), 3), "kind": kind, "boat": bid, "text": text, **extra}
        self.events.append(ev)
        self._say(text)
        if self._client is not None:
            client = self._client
            body = json.dumps(ev).encode()
            asyncio.get_running_loop().create_task(
                _quiet(client.publish(self.topics.fleet("events"), body, qos=1))
            )

    # -- the loop: dispatch, progress, limits, separation, the view ----------------------

    async def _loop(self, client: aiomqtt.Client) -> None:
        period = 1.0 / self.cfg.tick_hz
        while not self._done.is_set():
            if await self._tick(client):
                self._done.set()
                break
            await asyncio.sleep(period)
        self.fold_telemetry()
        await self._publish_assignment(client)

    async def _tick(self, client: aiomqtt.Client) -> bool:
        """One tick: dispatch, progress, limits, separation, the view; True when finished."""
        now = time.monotonic()
        self._new_tick()
        self.fold_telemetry()
        self._progress(now)
        self._limits(now)
        if self.a.obstacles and now - self._rerouted_mono >= REROUTE_S:
            # The water a hull may be in grows while it is not seen, and a held one
            # moves: work that comes to its reach is cut clear again.
            self._skip_on(None, {b: v.pos for b, v in self.live.items() if v.pos is not None})
        # The parts of a tick with hundreds of boats take tens of ms each: the messages
        # that arrive meanwhile are read between them.
        await self._dispatch(client, now)
        await asyncio.sleep(0)
        await self._park(client, now)
        await asyncio.sleep(0)
        await self._separate(client)
        await asyncio.sleep(0)
        if not self.a.work_left() or self._blocked_out():
            self.a.finished = True
            self._dirty = True
        if self._dirty and (now - self._published_mono > 0.5 or self.a.finished):
            await self._publish_assignment(client)
        if self._view is not None:
            self._view(self.render())
        return self.a.finished

    def _new_tick(self) -> None:
        """Forget what the tick before made of the model (its movers, tracks, transits)."""
        self._tick_movers = None
        self._stale.clear()
        self._start_tracks.clear()
        self._hops.clear()
        self._held_pre.clear()

    def _blocked_out(self) -> bool:
        """Whether every boat with work left keeps station short of a failed boat in the
        water: nothing is left that can be done. Their rest is then said left near it."""
        open_boats = [b for b in self.a.boats.values() if b.active and b.current is not None]

        def blocked(b: BoatPlan) -> str | None:
            # Waiting for a failed boat, or for a boat that waits (so on) for one: a boat
            # waiting for a boat kept short of a failed one waited for ever in the flight.
            seen: set[str] = set()
            x: str | None = b.id
            while x is not None and x not in seen:
                seen.add(x)
                w = self.a.boats[x].waiting_for if x in self.a.boats else None
                if w in self.a.obstacles:
                    return w
                x = w
            return None

        near = {b.id: blocked(b) for b in open_boats}
        if not open_boats or None in near.values():
            return False
        f = self.frame
        for b in open_boats:
            units = sorted({u for p in b.pieces if p.state in OPEN for u in p.units if u >= 0})
            self.a.left_near.append({"what": "lane", "units": units, "near": near[b.id],
                                     "length_m": round(b.left_m(f), 1), "boat": b.id})  # fmt: skip
            why = (
                f"{b.id} keeps station short of {near[b.id]} (failed in the water): its "
                f"lanes {units} are left"
            )
            self.a.notes.append(why)
            self._event("left_near", b.id, why)
        return True

    async def _publish_assignment(self, client: aiomqtt.Client) -> None:
        body = json.dumps(self.a.as_dict(), allow_nan=False).encode()
        await client.publish(self.topics.fleet("assignment"), body, qos=1, retain=True)
        self._dirty = False
        self._published_mono = time.monotonic()

    def _progress(self, now: float) -> None:
        for bid, boat in self.a.boats.items():
            lv = self.live[bid]
            piece = boat.current
            if piece is None or piece.state != "running" or lv.pos is None:
                continue
            if lv.tel_leg is not None and lv.tel_leg > piece.leg:
                piece.leg = lv.tel_leg
            piece.leg_fraction = leg_fraction(piece, piece.leg, lv.pos, self.frame)
            done = piece.done_m(self.frame)
            if lv.progress_piece != piece.id:
                lv.progress_piece, lv.progress_m, lv.progress_mono = piece.id, done, now
            elif done > lv.progress_m + 1.0:
                lv.progress_m, lv.progress_mono = done, now

    def _limits(self, now: float) -> None:
        for bid, boat in self.a.boats.items():
            lv = self.live[bid]
            piece = boat.current
            if not boat.active or piece is None or piece.state != "running":
                lv.held_since = None
                continue
            if boat.waiting_for is not None:
                lv.progress_mono = now  # waiting on our word is not being stuck
                lv.held_since = None
                continue
            if lv.failsafe in HELD:
                lv.held_since = lv.held_since or now
                if now - lv.held_since > self.cfg.held_limit_s:
                    self._fail(
                        bid,
                        f"held by its failsafe ({lv.failsafe}: {lv.failsafe_reason}) for more "
                        f"than fleet.held_limit_s = {self.cfg.held_limit_s:g} s",
                    )
                    continue
            else:
                lv.held_since = None
            if lv.progress_mono is not None and now - lv.progress_mono > self.cfg.stuck_s:
                self._fail(bid, f"stuck: no progress for fleet.stuck_s = {self.cfg.stuck_s:g} s")

    async def _dispatch(self, client: aiomqtt.Client, now: float) -> None:
        flying: separation.Tracks | None = None
        for k, (bid, boat) in enumerate(list(self.a.boats.items())):
            if k % 25 == 24:
                await asyncio.sleep(0)  # hundreds of held starts: the reader gets a turn
            if not boat.active:
                continue
            piece = boat.current
            lv = self.live[bid]
            if piece is None:
                continue
            if piece.state == "pending":
                if not self._ready(bid):
                    continue  # its daemon has no autopilot yet, or its link is down
                m = self._mission(bid)
                # The piece looked up only for a mission flying (hundreds of pending boats a
                # tick, idle: a scan of every piece each, for nothing).
                if m.get("state") in ("running", "paused"):
                    was = self.a.piece(str(m.get("command_id")))
                    if was is not None and was[1].state == "moved":
                        continue  # still flying what was cut (its abort is on its way)
                if lv.park_id is not None:
                    if self._parking(bid) is not None or self._park_paused(bid):
                        # Work for a boat on its way to park: the daemon takes no start
                        # while a mission runs (busy), so the park is aborted first.
                        if not lv.park_aborted:
                            lv.park_aborted = True
                            body = {"id": f"unpark-{uuid.uuid4().hex[:8]}",
                                    "command": "mission.abort"}  # fmt: skip
                            await self._command(client, bid, body)
                        continue
                    lv.park_id, lv.park_route, lv.park_aborted = None, [], False
                    self._stale.add(bid)
                if flying is None:
                    flying = self._flying_tracks()
                held = self._start_held_for(bid, piece, flying)
                if held != lv.start_held_for:
                    lv.start_held_for = held
                    self._stale.add(bid)
                    self._held_version += 1  # a start it held, or not, may be held otherwise
                    if held is not None:
                        self._event("wait", bid, f"{bid} holds its start until {held} has passed")
                    self._dirty = True
                if held is not None:
                    continue
                self._with_approach(piece, lv)
                piece.state = "sent"
                self._stale.add(bid)
                self._dirty = True
                if lv.pos is not None and self.cfg.min_separation_m > 0:
                    # Starting now: the boats after it this tick yield to it too.
                    me = separation.Mover(bid, lv.pos, piece.local(self.frame),
                                          self.a.speed_m_s, 0.0, moving=True)  # fmt: skip
                    flying.add(bid, lv.pos, separation.track(me, True))
                    self._held_version += 1  # the starts after it yield to it too
            elif not (
                piece.state == "sent"
                and lv.sent_mono is not None
                and now - lv.sent_mono > self.cfg.answer_s
            ):
                continue
            lv.sent_mono = now
            await self._send_start(client, bid, piece)

    def _with_approach(self, piece: Piece, lv: BoatLive) -> None:
        """Lead the piece with the way from where the boat is (a connector leg)."""
        if lv.pos is None:
            return
        start = self.frame.to_ned(*piece.waypoints[0])
        if math.dist(lv.pos, start) < 3.0:
            return
        hop = self._transit_clear()(lv.pos, start)
        body = [self.frame.to_ned(*w) for w in piece.waypoints]
        pts, units = tidy([*hop[:-1], *body], [-1] * (len(hop) - 1) + piece.units)
        piece.waypoints = [
            (round(a, 8), round(b, 8)) for a, b in (self.frame.to_geodetic(*p) for p in pts)
        ]
        piece.units = units

    def _obstacles(self) -> list[list[tuple[float, float]]]:
        """The failed boats in the water, each as a line (local)."""
        return [o.segment(self.frame) for o in self.a.obstacles.values()]

    def _hulls(self, ahead_s: float = 0.0) -> dict[str, tuple[list[tuple[float, float]], float]]:
        """Each failed boat in the water: its line and the reach to keep from it, `ahead_s`
        from now (its clearance and its drift since it was last seen)."""
        return hulls(self.a, self.cfg.hull_clearance_m, time.time() + ahead_s)

    def _transit_clear(self) -> TransitFn:
        """The transit, round any failed boat in the water by its reach."""
        keep = self._hulls(PLAN_AHEAD_S)
        if not keep:
            return self.transit
        return around(
            self.transit,
            [v[0] for v in keep.values()],
            [v[1] for v in keep.values()],
            water=self.water,
        )

    async def _send_start(self, client: aiomqtt.Client, bid: str, piece: Piece) -> None:
        body = {
            "id": piece.id,
            "command": "mission.start",
            "mission": {
                "waypoints": [{"lat": round(a, 8), "lon": round(b, 8)} for a, b in piece.waypoints],
                "speed_m_s": self.a.speed_m_s,
            },
        }
        self._say(f"{bid}: sending {piece.id} ({len(piece.units)} legs)")
        await self._command(client, bid, body)

    async def _command(self, client: aiomqtt.Client, bid: str, body: dict[str, Any]) -> None:
        props = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
        props.ResponseTopic = self.topics.reply(bid)
        props.CorrelationData = str(body["id"]).encode()
        props.MessageExpiryInterval = self.cfg.command_expiry_s
        self.live[bid].commands += 1
        await client.publish(
            self.topics.cmd(bid), json.dumps(body).encode(), qos=1, properties=props
        )

    # -- parking: a boat with nothing left waits out of the others' way -----------------

    def _mission(self, bid: str) -> dict[str, Any]:
        return (self.live[bid].state or {}).get("mission") or {}

    def _parking(self, bid: str) -> list[tuple[float, float]] | None:
        """The way a boat still has to its parking spot while it flies there, else None."""
        lv = self.live[bid]
        m = self._mission(bid)
        if lv.park_id is None or m.get("command_id") != lv.park_id or m.get("state") != "running":
            return None
        leg = m.get("leg")
        k = leg if isinstance(leg, int) else 0
        return lv.park_route[min(k + 1, len(lv.park_route) - 1) :]

    def _park_paused(self, bid: str) -> bool:
        m = self._mission(bid)
        return m.get("command_id") == self.live[bid].park_id and m.get("state") == "paused"

    def _route_ahead(self, bid: str) -> list[tuple[float, float]]:
        """What a boat has left to fly, from where it is (local)."""
        boat, lv = self.a.boats[bid], self.live[bid]
        out: list[tuple[float, float]] = [lv.pos] if lv.pos is not None else []
        piece = boat.current
        for p in boat.pieces:
            if p.state not in OPEN:
                continue
            pts = p.local(self.frame)
            if p is piece and p.state == "running":
                pts = pts[min(p.leg + 1, len(pts) - 1) :]
            out += pts
        return out

    async def _park(self, client: aiomqtt.Client, now: float) -> None:
        sep = self.cfg.min_separation_m
        if sep <= 0:
            return
        clearance = sep + separation.PARK_MARGIN_M
        for bid, boat in self.a.boats.items():
            lv = self.live[bid]
            if (
                not boat.active
                or boat.current is not None
                or lv.pos is None
                or not self._ready(bid)
                or now - lv.park_mono < RESYNC_S
                or not any(p.state == "done" for p in boat.pieces)
            ):
                continue
            routes = [
                self._route_ahead(o)
                for o, ob in self.a.boats.items()
                if o != bid and ob.active and ob.current is not None
            ]
            # A failed boat in the water, and another boat's parking spot, are somewhere to
            # keep clear of as well.
            routes += self._obstacles()
            routes += [[olv.park_route[-1]] for o, olv in self.live.items()
                       if o != bid and olv.park_route]  # fmt: skip
            routes = [r for r in routes if r]
            if not routes:
                continue
            here = lv.park_route[-1] if lv.park_id is not None else lv.pos
            clear = float(separation.route_distance(np.asarray([here]), routes)[0])
            # A spot is kept while it is as clear as when it was chosen (with nothing fully
            # clear, the farthest): choosing again each time re-parked a boat every 5 s, an
            # abort and a new start each, and on one turn-out it passed a waiting boat at
            # 11.5 m (three-boat flight, 15 m).
            chosen = lv.park_clear_m if lv.park_id is not None else None
            if separation.park_kept(clear, chosen, clearance):
                continue
            if self._parking(bid) is not None or self._park_paused(bid):
                if not lv.park_aborted:  # its spot is in a new route's way: choose again
                    lv.park_aborted = True
                    body: dict[str, Any] = {
                        "id": f"unpark-{uuid.uuid4().hex[:8]}",
                        "command": "mission.abort",
                    }
                    await self._command(client, bid, body)
                continue
            lv.park_mono = now
            candidates = [w for b in self.a.boats.values() for p in b.pieces
                          for w in p.local(self.frame)]  # fmt: skip
            candidates += [q for olv in self.live.values() for q in olv.track]
            # Its way there goes round the boats keeping station (on our word, or held at
            # their start) as round a failed one: the boat waiting for it lets it pass, and
            # a straight way across the pond passed one at 11.8 m (three-boat flight, 15 m).
            keeping = [
                [olv.pos]
                for o, olv in self.live.items()
                if o != bid
                and olv.pos is not None
                and self.a.boats[o].active
                and (self.a.boats[o].waiting_for is not None or olv.start_held_for is not None)
            ]
            transit = around(self.transit, self._obstacles() + keeping, sep)
            found = separation.park_spot(
                lv.pos, routes, candidates, clearance, transit, min_separation_m=sep
            )
            if found is None:
                continue
            spot, way = found
            pts, _ = tidy(way, [-1] * (len(way) - 1))
            if len(pts) < 2 or math.dist(lv.pos, spot) < 3.0:
                continue
            lv.parks += 1
            lv.park_id = f"park-{self.a.survey}-{self.a.run or self.token}-{bid}-{lv.parks}"
            lv.park_route, lv.park_aborted = pts, False
            self._stale.add(bid)  # its mover is made again for the rule (`_movers_now`)
            lv.park_clear_m = float(separation.route_distance(np.asarray([spot]), routes)[0])
            self._event(
                "park",
                bid,
                f"{bid} has nothing left: parks {math.dist(lv.pos, spot):.0f} m away, clear of "
                "the routes still to be flown",
                spot=list(self.frame.to_geodetic(*spot)),
            )
            body = {
                "id": lv.park_id,
                "command": "mission.start",
                "mission": {
                    "waypoints": [
                        {"lat": round(a, 8), "lon": round(b, 8)}
                        for a, b in (self.frame.to_geodetic(*q) for q in pts)
                    ],
                    "speed_m_s": self.a.speed_m_s,
                },
            }
            await self._command(client, bid, body)

    def _brake(self, bid: str) -> tuple[float, float] | None:
        """The boat's braking (decel, margin) from its state's tuning; None (said once) without."""
        health = (self.live[bid].state or {}).get("health")
        tuning = health.get("autopilot_tuning") if isinstance(health, dict) else None
        tuning = tuning if isinstance(tuning, dict) else {}
        decel, margin = tuning.get("decel_m_s2"), tuning.get("brake_margin_m")
        if (
            isinstance(decel, int | float)
            and isinstance(margin, int | float)
            and not isinstance(decel, bool)
            and not isinstance(margin, bool)
            and math.isfinite(decel)
            and decel > 0
            and math.isfinite(margin)
            and margin >= 0
        ):
            self._brake_unknown.discard(bid)
            return float(decel), float(margin)
        if bid not in self._brake_unknown:
            self._brake_unknown.add(bid)
            log.info(
                "%s publishes no braking figures (autopilot_tuning decel_m_s2, "
                "brake_margin_m): its stop is predicted as %g s of its speed",
                bid,
                separation.BRAKE_S,
            )
        return None

    def _sog(self, bid: str) -> float | None:
        """The boat's own speed over ground (its telemetry), None when not recent."""
        lv = self.live[bid]
        if lv.tel_mono is None or time.monotonic() - lv.tel_mono > READY_AGE_S:
            return None
        return lv.sog if math.isfinite(lv.sog) and lv.sog >= 0 else None

    def _movers(self) -> list[separation.Mover]:
        """Every boat whose position is known, as the separation rule sees it: flying its
        route at the survey's speed, braking from its own speed now (its telemetry)."""
        return [m for m in (self._mover(bid, boat) for bid, boat in self.a.boats.items()) if m]

    def _movers_now(self) -> list[separation.Mover]:
        """`_movers()`, made once a tick: again only for the boats the tick changed since
        (`_stale`), whose speed over ground is no longer as it was (it ages), or all of
        them after anything else may have changed the model (`_generation`)."""
        if self.reference_tick:
            return self._movers()
        got = self._tick_movers
        if (
            got is None
            or self._tick_movers_gen != self._generation
            or self._tick_boats is not self.a.boats
            or list(got) != list(self.a.boats)
        ):
            got = {bid: self._mover(bid, boat) for bid, boat in self.a.boats.items()}
        else:
            for bid, boat in self.a.boats.items():
                m = got[bid]
                if bid in self._stale or (
                    m is not None and m.sog_m_s != (self._sog(bid) if boat.active else None)
                ):
                    got[bid] = self._mover(bid, boat)
        self._tick_movers, self._tick_movers_gen = got, self._generation
        self._tick_boats = self.a.boats
        self._stale.clear()
        out = [m for m in got.values() if m is not None]
        if self.check_movers:
            assert out == self._movers(), "the tick's movers are not what the model says now"
        return out

    def _mover(self, bid: str, boat: BoatPlan) -> separation.Mover | None:
        """One boat as the separation rule sees it now, None when its position is not known."""
        lv = self.live[bid]
        if lv.pos is None:
            return None
        # Its own speed, which it brakes and coasts from; a failed boat is an obstacle
        # instead (`_add_obstacle`: its stop along its route).
        sog = self._sog(bid) if boat.active else None
        piece = boat.current
        path: list[tuple[float, float]] = []
        flying = piece is not None and piece.state == "running" and boat.active
        # A boat whose next piece is on its way will move soon: the others wait for it
        # (it is never paused itself: a pause would pre-empt the start).
        starting = piece is not None and piece.state == "sent" and boat.active
        if (flying or starting) and piece is not None:
            pts = piece.local(self.frame)
            path = pts[min(piece.leg + 1, len(pts) - 1) :]
            for later in boat.pieces:
                if later is not piece and later.state in OPEN:
                    path += later.local(self.frame)
        parking = self._parking(bid) if piece is None and boat.active else None
        if parking is not None:
            path, flying = parking, True  # on its way to park: others are its route
        elif piece is None and boat.active and self._park_paused(bid):
            flying = True  # paused on its way to park: waits as a flying boat does
            path = lv.park_route[-1:]
        if not path and sog is not None and sog > separation.COAST_M_S:
            # Stopped for its own reasons but still under way: it coasts on along where
            # it was going (its last second's track).
            path = self._coast_path(bid)
        waiting = boat.waiting_for is not None
        if (
            piece is not None
            and piece.state == "pending"
            and boat.active
            and lv.start_held_for is not None
        ):
            # Held before its start, it waits where it is, on its first waypoint: kept
            # clear of as a boat keeping station on our word is (flown past at 4.5 m
            # in the three-boat flight, 15 m separation, when it was not).
            return separation.Mover(
                bid,
                lv.pos,
                self._start_path(bid, piece),
                self.a.speed_m_s,
                boat.left_m(self.frame),
                moving=False,
                yielding=True,
                waits_for=lv.start_held_for,
                brake=self._brake(bid),
                sog_m_s=sog,
            )
        moving = starting or (flying and not waiting and lv.failsafe not in HELD)
        yielding = waiting and flying
        return separation.Mover(
            bid,
            lv.pos,
            path,
            self.a.speed_m_s,
            boat.left_m(self.frame),
            moving=moving,
            yielding=yielding,
            waits_for=boat.waiting_for,
            brake=self._brake(bid),
            sog_m_s=sog,
            # Parked, held or not started, still in the survey: a boat told to keep
            # station does not come to rest within the separation of it.
            parked=boat.active and not (moving or yielding),
        )

    def _coast_path(self, bid: str) -> list[tuple[float, float]]:
        """A point well ahead of a boat along its way over the last second or two (the
        direction it coasts in), or nothing when that is not known."""
        lv = self.live[bid]
        if lv.pos is None:
            return []
        for back in reversed(lv.track[-3:]):
            dn, de = lv.pos[0] - back[0], lv.pos[1] - back[1]
            d = math.hypot(dn, de)
            if d >= 0.5:
                k = 100.0 / d
                return [(lv.pos[0] + dn * k, lv.pos[1] + de * k)]
        return []

    def _flying_tracks(self) -> separation.Tracks:
        """Every boat flying (or starting) now, every boat keeping station on our word (it is
        still there, and goes on later) and every boat coasting to a stop of its own: where
        it is and its predicted track. With them, at once, the held starts' tracks of the
        boats whose piece is pending (`_start_track`)."""
        if self.reference_tick:
            out = separation.Tracks()
            for m in self._movers():
                if m.moving or m.yielding or separation.coasting(m):
                    out.add(m.id, m.pos, separation.track(m, m.moving))
            return out
        movers = [m for m in self._movers_now() if m.moving or m.yielding or separation.coasting(m)]
        starts: list[tuple[str, tuple[float, float], list[tuple[float, float]]]] = []
        if self.cfg.min_separation_m > 0:
            for bid, boat in self.a.boats.items():
                lv, piece = self.live[bid], boat.current
                if (
                    boat.active
                    and piece is not None
                    and piece.state == "pending"
                    and lv.pos is not None
                    and lv.park_id is None
                    and self._ready(bid)
                ):
                    starts.append((bid, lv.pos, self._start_path(bid, piece)))
        ms = [*movers, *(separation.Mover(b, p, w, self.a.speed_m_s, 0.0, moving=True)
                         for b, p, w in starts)]  # fmt: skip
        predicted = separation.tracks(ms, [m.moving for m in movers] + [True] * len(starts))
        out = separation.Tracks()
        for k, m in enumerate(movers):
            out.add(m.id, m.pos, predicted[k])
        for k, (b, p, w) in enumerate(starts, start=len(movers)):
            self._start_tracks[b] = (p, w, predicted[k])
        self._held_pre = {}  # of these flying boats only
        if starts:
            self._held_starts(out, starts, predicted[len(movers) :])
        return out

    def _held_starts(
        self,
        flying: separation.Tracks,
        starts: list[tuple[str, tuple[float, float], list[tuple[float, float]]]],
        mines: np.ndarray,
    ) -> None:
        """What `_start_held_for` gives each pending boat against `flying` as it is now, all
        at once (`_held_pre`): used while nothing it depends on has changed."""
        at = {b: r for r, (b, _p, _w) in enumerate(starts)}
        exclude = np.zeros((len(starts), len(flying)), dtype=bool)
        for col, fid in enumerate(flying.ids):
            # A boat waiting for this one does not hold it (`_start_held_for`).
            for w in (self.a.boats[fid].waiting_for, self.live[fid].start_held_for):
                if w in at:
                    exclude[at[w], col] = True
        held = flying.first_within_each(
            [p for _b, p, _w in starts],
            mines,
            self._start_reach(),
            self.cfg.min_separation_m + separation.RESUME_MARGIN_M,
            skip=[b for b, _p, _w in starts],
            exclude=exclude,
        )
        self._held_pre = {b: (p, w, h) for (b, p, w), h in zip(starts, held, strict=True)}
        self._held_token = (self._generation, self._held_version)

    def _start_reach(self) -> float:
        """How near a boat flying must be to hold a start: within reach over the horizon."""
        return (
            2 * self.a.speed_m_s * separation.HORIZON_S
            + self.cfg.min_separation_m
            + separation.RESUME_MARGIN_M
        )

    def _start_track(
        self, bid: str, pos: tuple[float, float], path: list[tuple[float, float]]
    ) -> np.ndarray:
        """A start's moving prediction from `pos` along `path`: the one made with the flying
        boats' if it was made from there along that, else made now."""
        got = self._start_tracks.get(bid)
        if got is not None and got[0] == pos and got[1] == path:
            return got[2]
        return separation.track(
            separation.Mover(bid, pos, path, self.a.speed_m_s, 0.0, moving=True), True
        )

    def _start_path(self, bid: str, piece: Piece) -> list[tuple[float, float]]:
        lv = self.live[bid]
        path = piece.local(self.frame)
        if lv.pos is not None and math.dist(lv.pos, path[0]) >= 3.0 and self.reference_tick:
            return [*self.transit(lv.pos, path[0])[1:], *path[1:]]
        if lv.pos is not None and math.dist(lv.pos, path[0]) >= 3.0:
            # The same way this tick (the transit is a function of its two ends): asked for
            # its mover and its held start, each tick, for every pending boat.
            key = (lv.pos, path[0])
            if self._hops_of is not self.transit:
                self._hops, self._hops_of = {}, self.transit
            hop = self._hops.get(key)
            if hop is None:
                hop = self._hops[key] = self.transit(lv.pos, path[0])
            path = [*hop[1:], *path[1:]]
        return path

    def _start_held_for(self, bid: str, piece: Piece, flying: separation.Tracks) -> str | None:
        """The boat a piece's start would wait for if sent now, else None.

        A boat about to start yields to every boat flying (`flying`: their predicted tracks
        this tick): held before its start it waits where it is, on its first waypoint;
        paused just after it, it comes to rest off its path, and on a tight loop flies on
        inside it (measured on the quick pond: the legs after a pause run ahead of the boat
        and an arc is lost). Held, it starts once its track stays the resume margin clear.
        """
        lv = self.live[bid]
        if self.cfg.min_separation_m <= 0 or lv.pos is None:
            return None
        # Made with the flying boats' at the tick's first held start, all at once, while
        # nothing it depends on has changed (no boat started, no held start changed, no
        # message read) and the boat is where and goes where it was then.
        pre = self._held_pre.get(bid)
        if (
            pre is not None
            and not self.reference_tick
            and self._held_token == (self._generation, self._held_version)
            and pre[0] == lv.pos
            and pre[1] == self._start_path(bid, piece)
        ):
            return pre[2]
        # Only a boat flying within reach over the horizon can hold it: with hundreds of
        # boats, a handful of tracks are compared.
        near = flying.near(lv.pos, self._start_reach(), skip=bid)
        if near.size == 0:
            return None
        mine = self._start_track(bid, lv.pos, self._start_path(bid, piece))
        # Held or not yet, a start goes out only once its track stays the resume margin
        # clear: at the pause margin a start on the quick pond went out at 15.0 m and was
        # paused a tick later at 14.8 m, and the boat, keeping station just after its
        # start, wandered to 4.5-5 m of the other (both in OFFBOARD).
        limit = self.cfg.min_separation_m + separation.RESUME_MARGIN_M
        # Only a track whose box comes that near can: hundreds of held starts, a few exact
        # comparisons each (the order kept, so the same boat is found).
        near = flying.may_come_within(near, mine, limit)
        # A boat waiting for this one (paused, or held at its own start) does not hold it:
        # it waits until this one has gone.
        near = np.asarray(
            [
                k
                for k in near
                if bid
                not in (
                    self.a.boats[flying.ids[k]].waiting_for,
                    self.live[flying.ids[k]].start_held_for,
                )
            ],
            dtype=np.intp,
        )
        return flying.first_within(near, mine, limit)

    async def _separate(self, client: aiomqtt.Client) -> None:
        if self.cfg.min_separation_m <= 0:
            return
        keep = self._hulls()
        decision = separation.decide(
            self._movers_now(),
            self.cfg.min_separation_m,
            batched=not self.reference_tick,
            obstacles={k: v[0] for k, v in keep.items()},
            obstacle_reach_m={k: v[1] for k, v in keep.items()},
        )
        now = time.monotonic()
        for bid, boat in self.a.boats.items():
            other = decision.wait.get(bid)
            if boat.current is not None and boat.current.state != "running":
                other = None  # only a running mission is paused
            lv = self.live[bid]
            mission = (lv.state or {}).get("mission") or {}
            piece = boat.current
            if (
                other is None
                and boat.waiting_for is None
                and boat.active
                and piece is not None
                and mission.get("command_id") == piece.id
                and mission.get("state") == "paused"
                and not mission.get("interrupted")
                and lv.go_mono is not None
                and now - lv.go_mono > RESYNC_S
            ):
                # Our pause overtook our resume (the daemon's safety lane reads a pause
                # ahead of everything): say resume again.
                lv.go_mono = now
                await self._command(
                    client, bid, {"id": f"go-{uuid.uuid4().hex[:8]}", "command": "mission.resume"}
                )
            if other is not None and boat.waiting_for is None:
                boat.waiting_for = other
                self._event("wait", bid, f"{bid} keeps station until {other} has passed")
                await self._command(
                    client, bid, {"id": f"wait-{uuid.uuid4().hex[:8]}", "command": "mission.pause"}
                )
                self._dirty = True
            elif other is not None and other != boat.waiting_for:
                boat.waiting_for = other  # still keeping station, now for another boat
                self._dirty = True
            elif other is None and boat.waiting_for is not None:
                was = boat.waiting_for
                boat.waiting_for = None
                lv.go_mono = now
                why = "has passed" if self.a.boats[was].active else "is out of the survey"
                self._event("go", bid, f"{bid} goes on ({was} {why})")
                await self._command(
                    client, bid, {"id": f"go-{uuid.uuid4().hex[:8]}", "command": "mission.resume"}
                )
                self._dirty = True

    # -- the view -------------------------------------------------------------------------

    def render(self) -> str:
        """The live view: a line per boat and the survey's total."""
        f = self.frame
        now = time.monotonic()
        lines = [f"survey {self.a.survey} (assignment v{self.a.version})"]
        total = done = 0.0
        for bid, boat in self.a.boats.items():
            lv = self.live[bid]
            length = sum(p.length_m(f) for p in boat.pieces if p.state != "refused")
            flown = sum(p.done_m(f) for p in boat.pieces if p.state != "refused")
            total += length
            done += flown
            pct = 100.0 * flown / length if length else 100.0
            piece = boat.current
            leg = f"leg {piece.leg + 1}/{len(piece.units)}" if piece else "no work"
            left_s = boat.left_m(f) / self.a.speed_m_s
            age = "never" if lv.tel_mono is None else f"{now - lv.tel_mono:.1f} s"
            if lv.bridge_up is False and lv.bridge_mono is not None:
                age = f"bridge down {now - lv.bridge_mono:.0f} s"
            fs = lv.failsafe or "-"
            extra = f" waits for {boat.waiting_for}" if boat.waiting_for else ""
            if lv.start_held_for and boat.current is not None and boat.current.state == "pending":
                extra = f" starts after {lv.start_held_for}"
            why = f" ({boat.reason})" if boat.reason and not boat.active else ""
            lines.append(
                f"  {bid:<10} {boat.status:<8} {leg:<12} {pct:5.1f} %  "
                f"{left_s / 60:5.1f} min left  failsafe {fs:<12} link {age}{extra}{why}"
            )
        pct = 100.0 * done / total if total else 100.0
        lines.append(
            f"  total: {len(self.a.units_done())}/{self.a.units} lanes, {pct:.1f} % flown, "
            f"{len(self.a.replans)} re-plan(s)"
        )
        return "\n".join(lines)

    def tracks(self) -> dict[str, list[tuple[float, float]]]:
        """Each boat's track as heard in its telemetry (local, about 1 point a second)."""
        return {b: list(lv.track) for b, lv in self.live.items()}


def _inbox(take: Callable[[aiomqtt.Message], bool]) -> type[asyncio.Queue[aiomqtt.Message]]:
    """aiomqtt's incoming queue (its `queue_type`) that queues only what `take` does not keep."""
    # The telemetry is kept as each boat's latest; status, state and results are queued
    # and read in order, one by one, as before.

    class Inbox(asyncio.Queue[aiomqtt.Message]):
        def put_nowait(self, item: aiomqtt.Message) -> None:
            if not take(item):
                super().put_nowait(item)

    return Inbox


async def _quiet(aw: Any) -> None:
    with contextlib.suppress(aiomqtt.MqttError):
        await aw


def _utc(t: object) -> str:
    if not isinstance(t, int | float):
        return "?"
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(t))

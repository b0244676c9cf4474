"""What the loop commands: the mission being flown, the station kept, where the boat stopped."""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass, field

from companiond import geo
from companiond.control.guidance import SlipIntegrator
from companiond.control.mission import Mission, MissionState
from companiond.control.ports import Events
from companiond.control.stationkeep import StationKeeper
from companiond.control.xte import Track

log = logging.getLogger("companiond.control.loop")


@dataclass(slots=True)
class Flying:
    """The mission being flown and its per-mission state."""

    mission: Mission
    mission_id: str
    track: Track
    slip: SlipIntegrator
    expected_mode: str = "OFFBOARD"  # MISSION when PX4 flies it (shadow)
    interrupted: str | None = None
    # Set once the mission is over (done or aborted); never cleared.
    ended: asyncio.Event = field(default_factory=asyncio.Event)
    # Set while the loop has paused the mission by itself; cleared on resume.
    interrupted_evt: asyncio.Event = field(default_factory=asyncio.Event)

    def interrupt(self, reason: str, events: Events) -> None:
        """Pause the mission because it cannot go on; the policy says what the boat does."""
        if self.mission.state is MissionState.RUNNING:
            self.mission.pause()
        self.slip.reset()
        if self.interrupted is None:
            self.interrupted = reason
            log.error("mission %s paused: %s", self.mission_id, reason)
            events.emit("interrupted", reason)
        self.interrupted_evt.set()


@dataclass(slots=True)
class Keep:
    """Station-keeping in progress, in a NED frame whose origin is where it began."""

    origin: geo.Origin
    reason: str
    until: float | None  # monotonic; None: until told otherwise
    keeper: StationKeeper

    @property
    def point(self) -> tuple[float, float]:
        """The point kept (lat, lon): where the boat came to rest."""
        return self.origin.to_geodetic(*self.keeper.point)


@dataclass(slots=True)
class Held:
    """Where the boat was when the daemon stopped it (for the drift since holding)."""

    lat: float
    lon: float
    alarmed: bool = False


@dataclass(slots=True)
class Commanding:
    """The loop's commanding state, shared by the lifecycle, the executor and the tick."""

    flying: Flying | None = None
    last_flown: Flying | None = None
    keep: Keep | None = None
    held: Held | None = None
    drift_m: float | None = None
    engaging: int = 0  # starts or resumes entering OFFBOARD now

    @property
    def running(self) -> bool:
        """True while the loop flies a mission or keeps station (it sends, or watches PX4)."""
        f = self.flying
        return (f is not None and f.mission.state is MissionState.RUNNING) or self.keep is not None

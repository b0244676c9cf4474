"""The failsafe policy: one table of conditions → actions, with priorities and hysteresis.

Every control tick the loop gathers what it knows into `Inputs` (position age and health,
the link, PX4's mode, the fence, the operator, battery, depth, instruments, a stop in
progress) and asks `FailsafePolicy.evaluate` what the boat does next. The answer is a
`Decision`: the most severe action among the active conditions, and every active
condition with its reason. The loop, the flight and the vehicle carry that out; none of
them decides on its own. The table, with every default, is in docs/failsafe.md.

Actions, least to most severe (the most severe active one wins):
- ``continue``: report only;
- ``fallback``: fly a simpler control mode (instruments stale);
- ``station_keep``: stop the mission and keep the boat where it is against the drift,
  for a configured time, then HOLD;
- ``rtl``: PX4's return to launch (HOLD if PX4 refuses it);
- ``hold``: stop commanding and put PX4 in HOLD, retried until it takes;
- ``hands_off``: a pilot (or PX4's own failsafe) has the boat: command nothing at all.

Hysteresis: a condition becomes active once its test has held for its trigger delay, and
stays active until its cause has been gone for ``clear_s``: a flickering input neither
chatters the boat between actions nor lets a real fault slip through a good sample. Each
rule says how it clears. A rule that only raises while the daemon commands (a stale fix, a
pilot) stops commanding by its own action; once active it is judged on its input alone
(`Rule.persists`), so it does not report "clear" while the cause remains. Rules that
``latch`` (a pilot took the boat, the fix went stale or unhealthy) stay listed, latched and
acting no more, once their input is good again, until the operator resumes or starts a
mission (`FailsafePolicy.reset`): the state shows why the mission waits.
The policy is pure: state lives in the object, time comes in with the inputs.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from companiond.config import FailsafeAction, FailsafeConfig

# PX4 modes a pilot (or PX4 itself) owns: `companiond.modes` answers whose a mode is.
from companiond.modes import NOBODYS_MODES, PILOT_MODES, Owner, whose_mode


class Action(enum.IntEnum):
    """What the boat does; a larger value is more severe and wins."""

    CONTINUE = 0
    FALLBACK = 1
    STATION_KEEP = 2
    RTL = 3
    HOLD = 4
    HANDS_OFF = 5

    @property
    def slug(self) -> str:
        """The name used in the state, telemetry and docs."""
        return self.name.lower()

    @classmethod
    def of(cls, action: FailsafeAction) -> Action:
        """The Action for a configured action name."""
        return cls[action.upper()]


GNSS_FIX_3D = 3  # MAVLink GPS_FIX_TYPE_3D_FIX


@dataclass(frozen=True, slots=True)
class Inputs:
    """What the loop knows at one tick, for the policy."""

    now: float  # monotonic seconds
    commanding: bool  # the loop is flying a mission or keeping station (sending setpoints)
    engaging: bool = False  # a start or resume is entering OFFBOARD right now
    expected_mode: str = "OFFBOARD"  # the PX4 mode the daemon's commanding needs
    connected: bool = True  # telemetry arriving (the downlink)
    flight_mode: str | None = None
    position_age_s: float | None = None  # None: no position at all
    position_ok: bool | None = None  # PX4's global-position health; None unknown
    gnss_fix_type: int | None = None  # GPS_RAW_INT's fix type; None unknown
    gnss_satellites: int | None = None
    gnss_eph_m: float | None = None  # horizontal accuracy, m; None unknown
    boat_inside_fence: bool | None = None  # None: no fence or no position
    # How far inside the fence's edge the boat is (negative: outside); None: no fence or fix.
    fence_edge_m: float | None = None
    operator_silent_s: float | None = None  # since the last command; None: not watched
    battery: float | None = None  # 0..1
    battery_age_s: float | None = None  # since the last battery report; None: never one
    depth_m: float | None = None
    instruments_reason: str | None = None  # why the requested control mode cannot fly
    stopping: bool = False
    stop_pending: bool = False  # a HOLD or RTL we commanded is on its way (bounded)


@dataclass(frozen=True, slots=True)
class Condition:
    """One active condition: what it is, what it asks for, why, and since when."""

    name: str
    action: Action
    reason: str
    since: float
    latched: bool = False  # its input is good again; listed until the operator resumes

    def as_dict(self, now: float | None = None) -> dict[str, Any]:
        """JSON-ready (with its age when `now` is given)."""
        d: dict[str, Any] = {"name": self.name, "action": self.action.slug, "reason": self.reason}
        if self.latched:
            d["latched"] = True
        if now is not None:
            d["for_s"] = round(max(0.0, now - self.since), 2)
        return d


@dataclass(frozen=True, slots=True)
class Decision:
    """The policy's answer for one tick."""

    action: Action
    conditions: tuple[Condition, ...]  # active ones, most severe first, then latched ones

    @property
    def latched(self) -> tuple[Condition, ...]:
        """The latched conditions: causes gone, shown until the operator resumes."""
        return tuple(c for c in self.conditions if c.latched)

    @property
    def primary(self) -> Condition | None:
        """The condition that decided the action (None when nothing is wrong)."""
        return self.conditions[0] if self.conditions else None

    @property
    def reason(self) -> str | None:
        """`name: reason` of the deciding condition."""
        p = self.primary
        return None if p is None else f"{p.name}: {p.reason}"

    def as_dict(self, now: float | None = None) -> dict[str, Any]:
        """JSON-ready, for the state topic and the recorder."""
        return {
            "action": self.action.slug,
            "reason": self.reason,
            "conditions": [c.as_dict(now) for c in self.conditions],
        }


CONTINUE = Decision(Action.CONTINUE, ())

Test = Callable[[Inputs, FailsafeConfig], str | None]


@dataclass(frozen=True, slots=True)
class Rule:
    """One row of the table: a test that returns a reason when the condition holds."""

    name: str
    action: Callable[[FailsafeConfig], Action]
    test: Test
    trigger_s: Callable[[FailsafeConfig], float] = lambda _c: 0.0
    # Some rules lift at once when their cause is gone (they describe a fact, not a noisy
    # measurement); the others after `clear_s` of good input.
    clear_immediately: bool = False
    # Once active, whether the cause is still there (None: `test` says); for rules whose
    # `test` only raises while the daemon commands, and whose action ends the commanding.
    persists: Test | None = None
    # Once clear, stay listed (latched, no action) until the operator resumes.
    latch: bool = False

    @property
    def clears(self) -> str:
        """How the rule clears, in the docs' words."""
        how = "at once" if self.clear_immediately else "`clear_s`"
        return f"{how}, then latched until resumed" if self.latch else how


def _stopping(i: Inputs, _c: FailsafeConfig) -> str | None:
    return "the daemon is stopping" if i.stopping else None


def _gnss_fault(i: Inputs, c: FailsafeConfig) -> str | None:
    """What is wrong with the GNSS (PX4 dead-reckoning is not a fix), or None."""
    if i.gnss_fix_type is not None and i.gnss_fix_type < GNSS_FIX_3D:
        sats = "" if i.gnss_satellites is None else f", {i.gnss_satellites} satellites"
        return f"GNSS has no 3D fix (fix type {i.gnss_fix_type}{sats}): PX4 is dead-reckoning"
    if i.gnss_eph_m is not None and i.gnss_eph_m > c.max_eph_m:
        return f"GNSS horizontal accuracy {i.gnss_eph_m:.1f} m (limit {c.max_eph_m:g} m)"
    return None


def _position_fault(i: Inputs, c: FailsafeConfig) -> str | None:
    """Why PX4 has no usable position (its GNSS or its own health), or None."""
    gnss = _gnss_fault(i, c)
    if gnss is not None:
        return gnss
    return "PX4 reports its global position unhealthy" if i.position_ok is False else None


# Modes the daemon (or nobody) puts the boat in: not PX4's failsafe's doing.
_NOT_A_FAILSAFE = NOBODYS_MODES | {"OFFBOARD"}
# PX4's geofence acts before the edge (GF_PREDICT: where the boat would stop), with HOLD,
# RTL or LOITER (GF_ACTION): leaving OFFBOARD for one of them this close to the edge of the
# fence (the daemon uploads the same fence) is PX4's geofence, not a pilot (SITL: 3.6-4.1 s
# after a setpoint past the edge, docs/failsafe.md).
FENCE_ACTION_MODES = frozenset({"HOLD", "RTL", "LOITER"})
PX4_FENCE_NEAR_M = 10.0


def _at_px4_fence(i: Inputs) -> str | None:
    if i.flight_mode not in FENCE_ACTION_MODES or i.fence_edge_m is None:
        return None
    if i.fence_edge_m > PX4_FENCE_NEAR_M:
        return None
    where = "outside it" if i.fence_edge_m < 0 else f"{i.fence_edge_m:.1f} m inside its edge"
    return f"PX4's geofence (the boat is {where})"


def _px4_failsafe(i: Inputs, c: FailsafeConfig) -> str | None:
    # PX4 leaves the position modes by itself when its position goes (GNSS lost: SITL's
    # rover went to ALTCTL, or from HOLD to LAND): with the position bad, that is PX4's
    # failsafe, not a pilot's hand.
    if i.engaging or not i.connected or i.flight_mode is None:
        return None
    why = _position_fault(i, c)
    if why is None:
        fence = _at_px4_fence(i) if i.commanding and i.flight_mode != i.expected_mode else None
        if fence is None:
            return None
        return f"PX4 left {i.expected_mode} for {i.flight_mode}: {fence}"
    if i.commanding:
        if i.flight_mode == i.expected_mode:
            return None
        return f"PX4 left {i.expected_mode} for {i.flight_mode}: PX4's own failsafe ({why})"
    if i.flight_mode in _NOT_A_FAILSAFE:
        return None
    return f"PX4 is in {i.flight_mode}: PX4's own failsafe ({why})"


def _pilot(i: Inputs, c: FailsafeConfig) -> str | None:
    if not i.commanding or i.engaging or not i.connected or i.flight_mode is None:
        return None
    if i.flight_mode == i.expected_mode or _position_fault(i, c) is not None:
        return None  # the latter is PX4's failsafe (`_px4_failsafe`)
    if _at_px4_fence(i) is not None:
        return None  # PX4's geofence (`_px4_failsafe`)
    who = "a pilot" if i.flight_mode in PILOT_MODES else "PX4's own failsafe or a pilot"
    return f"PX4 left {i.expected_mode} for {i.flight_mode}: {who} has the boat"


def _pilot_still(i: Inputs, _c: FailsafeConfig) -> str | None:
    if i.engaging or not i.connected or i.flight_mode is None:
        return None
    if whose_mode(i.flight_mode, mission_ours=False) is not Owner.PILOT:
        return None
    return f"PX4 is in {i.flight_mode}: a pilot (or PX4 itself) has the boat"


def _offboard_not_ours(i: Inputs, _c: FailsafeConfig) -> str | None:
    if i.commanding or i.engaging or i.stop_pending or i.flight_mode != "OFFBOARD":
        return None
    return "PX4 is in OFFBOARD but the daemon is commanding nothing"


def _downlink(i: Inputs, _c: FailsafeConfig) -> str | None:
    if i.connected:
        return None
    return "no telemetry from the autopilot (downlink lost): the boat cannot be seen"


def _position_stale(i: Inputs, c: FailsafeConfig) -> str | None:
    if not i.commanding or not i.connected:
        return None
    if i.position_age_s is None:
        return "no position from the autopilot"
    if not math.isfinite(i.position_age_s) or i.position_age_s > c.max_position_age_s:
        return f"position {i.position_age_s:.1f} s old (limit {c.max_position_age_s:g} s)"
    return None


def _position_still_stale(i: Inputs, c: FailsafeConfig) -> str | None:
    return _position_stale(replace(i, commanding=True, connected=True), c)


def _position_unhealthy(i: Inputs, c: FailsafeConfig) -> str | None:
    if not i.commanding or not i.connected:
        return None
    return _position_fault(i, c)


def _position_still_unhealthy(i: Inputs, c: FailsafeConfig) -> str | None:
    return _position_fault(i, c)


def _fence(i: Inputs, _c: FailsafeConfig) -> str | None:
    if i.boat_inside_fence is False:
        return "the boat is outside the geofence"
    return None


def _operator(i: Inputs, c: FailsafeConfig) -> str | None:
    if c.operator_timeout_s <= 0 or not i.commanding or i.operator_silent_s is None:
        return None
    if i.operator_silent_s > c.operator_timeout_s:
        return (
            f"no command from the operator for {i.operator_silent_s:.0f} s "
            f"(limit {c.operator_timeout_s:g} s)"
        )
    return None


def _operator_still(i: Inputs, c: FailsafeConfig) -> str | None:
    return _operator(replace(i, commanding=True), c)


def _battery(i: Inputs, c: FailsafeConfig) -> str | None:
    if c.battery_reserve <= 0 or i.battery is None or not math.isfinite(i.battery):
        return None
    if i.battery < c.battery_reserve:
        return f"battery {100 * i.battery:.0f}% is below the reserve {100 * c.battery_reserve:.0f}%"
    return None


# A battery report older than this, once there was one, is a report that stopped (PX4
# sends it at 2 Hz here: `vehicle.linkwatch.SLOW_RATE_HZ`).
BATTERY_SILENT_S = 10.0


def _battery_silent(i: Inputs, c: FailsafeConfig) -> str | None:
    if c.battery_reserve <= 0 or i.battery_age_s is None or i.battery_age_s <= BATTERY_SILENT_S:
        return None
    return f"no battery report for {i.battery_age_s:.0f} s while battery_reserve is set"


def _sounder_silent(i: Inputs, c: FailsafeConfig) -> str | None:
    if c.min_depth_m <= 0 or not i.commanding or i.depth_m is not None:
        return None
    return f"no depth from the sounder while min_depth_m ({c.min_depth_m:g} m) is set"


def _sounder_still_silent(i: Inputs, c: FailsafeConfig) -> str | None:
    return _sounder_silent(replace(i, commanding=True), c)


def _depth(i: Inputs, c: FailsafeConfig) -> str | None:
    if c.min_depth_m <= 0 or i.depth_m is None or not math.isfinite(i.depth_m):
        return None
    if i.depth_m < c.min_depth_m:
        return f"water {i.depth_m:.1f} m deep, shallower than {c.min_depth_m:g} m"
    return None


def _instruments(i: Inputs, _c: FailsafeConfig) -> str | None:
    if not i.commanding or i.instruments_reason is None:
        return None
    return i.instruments_reason


# The table. Order breaks ties between rules of equal action: the first listed is named.
RULES: tuple[Rule, ...] = (
    Rule(
        "px4_failsafe",
        lambda _c: Action.HANDS_OFF,
        _px4_failsafe,
        clear_immediately=True,
        latch=True,
    ),
    Rule(
        "pilot",
        lambda _c: Action.HANDS_OFF,
        _pilot,
        clear_immediately=True,
        persists=_pilot_still,
        latch=True,
    ),
    Rule("stopping", lambda _c: Action.HOLD, _stopping, clear_immediately=True),
    Rule("downlink_lost", lambda _c: Action.HOLD, _downlink),
    Rule(
        "position_stale",
        lambda _c: Action.HOLD,
        _position_stale,
        persists=_position_still_stale,
        latch=True,
    ),
    Rule(
        "position_unhealthy",
        lambda _c: Action.HOLD,
        _position_unhealthy,
        persists=_position_still_unhealthy,
        latch=True,
    ),
    Rule("offboard_not_ours", lambda _c: Action.HOLD, _offboard_not_ours, clear_immediately=True),
    Rule("fence_breach", lambda c: Action.of(c.fence_action), _fence),
    Rule("shallow_water", lambda c: Action.of(c.depth_action), _depth, lambda c: c.depth_delay_s),
    Rule(
        "sounder_silent",
        lambda c: Action.of(c.depth_action),
        _sounder_silent,
        lambda c: c.depth_delay_s,
        persists=_sounder_still_silent,
    ),
    Rule(
        "battery_silent",
        lambda c: Action.of(c.battery_action),
        _battery_silent,
        lambda c: c.battery_delay_s,
    ),
    Rule(
        "battery_low",
        lambda c: Action.of(c.battery_action),
        _battery,
        lambda c: c.battery_delay_s,
    ),
    Rule(
        "operator_silent",
        lambda c: Action.of(c.operator_action),
        _operator,
        persists=_operator_still,
    ),
    Rule("instruments", lambda _c: Action.FALLBACK, _instruments, clear_immediately=True),
)


@dataclass(slots=True)
class _Track:
    raised_at: float | None = None  # the test has held since
    cleared_at: float | None = None  # the test has been false since (while active)
    active_since: float | None = None
    reason: str = ""
    latched_since: float | None = None  # cause gone, listed until the operator resumes


class FailsafePolicy:
    """Evaluates the table every tick; keeps the hysteresis timers."""

    def __init__(self, cfg: FailsafeConfig | None = None, rules: tuple[Rule, ...] = RULES) -> None:
        self.cfg = cfg or FailsafeConfig()
        self.rules = rules
        self._tracks = {r.name: _Track() for r in rules}
        self.last: Decision = CONTINUE

    def reset(self, name: str | None = None) -> None:
        """Forget the timers (of one condition, or all): e.g. after an operator's resume."""
        for key in [name] if name is not None else list(self._tracks):
            self._tracks[key] = _Track()

    def evaluate(self, inputs: Inputs) -> Decision:
        """The action for these inputs, and every active (then latched) condition."""
        cfg, now = self.cfg, inputs.now
        active: list[tuple[int, Condition]] = []
        latched: list[Condition] = []
        for order, rule in enumerate(self.rules):
            tr = self._tracks[rule.name]
            reason = rule.test(inputs, cfg)
            if reason is None and tr.active_since is not None and rule.persists is not None:
                reason = rule.persists(inputs, cfg)
            if reason is not None:
                tr.cleared_at = None
                tr.reason = reason
                if tr.raised_at is None:
                    tr.raised_at = now
                if tr.active_since is None and now - tr.raised_at >= rule.trigger_s(cfg):
                    tr.active_since = now
                    tr.latched_since = None
            else:
                tr.raised_at = None
                if tr.active_since is not None:
                    if tr.cleared_at is None:
                        tr.cleared_at = now
                    if rule.clear_immediately or now - tr.cleared_at >= cfg.clear_s:
                        if rule.latch:
                            tr.latched_since = tr.active_since
                        tr.active_since = tr.cleared_at = None
            if tr.active_since is not None:
                cond = Condition(rule.name, rule.action(cfg), tr.reason, tr.active_since)
                active.append((order, cond))
            elif tr.latched_since is not None:
                latched.append(
                    Condition(rule.name, rule.action(cfg), tr.reason, tr.latched_since, True)
                )
        if not active and not latched:
            self.last = CONTINUE
            return CONTINUE
        active.sort(key=lambda oc: (-oc[1].action, oc[0]))
        conds = tuple(c for _, c in active) + tuple(latched)
        action = active[0][1].action if active else Action.CONTINUE
        self.last = Decision(action, conds)
        return self.last

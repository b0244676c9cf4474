"""Guidance: the intermediate waypoint (the "carrot") and speed for one leg, as pure math.

The autopilot flies pure pursuit toward whatever point it is sent, so the carrot is a point
on the leg a lookahead distance ahead of the boat's projection, re-sent every tick. A
lookahead controller alone settles at a steady cross-track offset of about L·v_c/U in a
cross drift v_c; the feed-forward cancels it by shifting the carrot *upstream*, against the
predicted drift, so the boat's heading carries the crab angle it needs and the drift brings
it back onto the line.

With the drift split into an along-track part d_a and a cross-track part d_x (positive to
the right of A→B), and U the cruise speed, the boat must move through the water along
w = U·û − d, i.e. (U − d_a) along and −d_x across. Pointing at a carrot `ahead` metres down
the line needs a sideways shift of ``ahead · d_x / (U − d_a)`` (the crab angle's tangent).
With no along drift this is d_x · ahead / U: the drift over the time it takes to reach the
carrot. The shift is clamped to `max_offset_m`.

The speed depends on what the autopilot's speed loop holds (`speed_over_ground`):

* over ground (PX4 rover's speed controller, and the simulated boat: the norm of the ground
  velocity, signed by its part along the bow): the speed loop already absorbs the drift, so
  the command is U itself, and on the line the speed made good along the leg is U;
* through the water (an autopilot with a paddle-wheel speed loop): the command is |w| =
  hypot(U − d_a, d_x), more into a head current, less with a following one.

Either way it is clamped to [min_speed, max_speed].

The lookahead sets the heading, and so the gain of the correction (U/L per second). On the
final leg it shrinks so the carrot lands on B; on other legs it runs on past B, along the
route's next legs through gentle turns (a planned arc drawn as chords, `along_route`) and
along the line's extension at a corner; the mission switches legs at its acceptance radius.
Turns are anticipated by switching to the next leg early (`turning_early`: within
``R·tan(Δψ/2) + U·lag`` of B the boat already steers for the next leg, as a helmsman would),
the one mechanism the control loop, the tests and the benches share. That lead may take at
most half of either leg: a corner whose arc at cruise does not fit (a survey's tight
transits, runs of short legs) is taken slower (`corner_speed_m_s`), braked for on the
straight before it so that the boat is down to that speed `corner_settle_m` before its turn
begins (`approach_speed_m_s`), as PX4 slows for a mission corner; planned arcs at least the
hull's radius are flown at cruise. The autopilot, though, brakes to stop at the point it is
sent (PX4 rover decelerates on approach), so the point actually sent is pushed out along the
same bearing from the boat to at least the braking distance at the commanded speed, ``V² /
(2·autopilot_decel) + brake_margin``: the same heading, no slowing down. Only within that
distance of the end of the final leg is it left alone, so the boat stops at B; there the
crab is taken at the speed of the autopilot's braking curve, ``sqrt(2·decel·d)`` at d from
B, instead of cruise: a slowing boat needs more of it (on bench/hull.py the last metres of
the final leg were the hard weather's worst on several seeds, 0.9-1.1 m downwind).

Optionally (`slip_enabled`) a small, bounded integral of the residual cross-track error,
kept by `SlipIntegrator`, is added to the shift to take out what the effect model gets wrong.
It is a deliberate, clamped addition in the spirit of MOOS-IvP's BHV_Waypoint lead/slip
parameters: frozen while the boat is far off the line (turns, run-in) so it cannot wind up.

Sign conventions: NED metres; cross-track error positive right of A→B (`geo.cross_track`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from companiond import geo

Point = tuple[float, float]


@dataclass(frozen=True, slots=True)
class GuidanceParams:
    """Every guidance parameter, named, documented and defaulted in one place."""

    # Distance of the carrot ahead of the boat's projection on the leg (m). It sets the
    # heading and so the correction's gain (U/L): longer is smoother and slower to correct.
    lookahead_m: float = 10.0
    # Largest sideways shift of the carrot off the line (m).
    max_offset_m: float = 15.0
    # Limits of the commanded speed (m/s).
    min_speed_m_s: float = 0.5
    max_speed_m_s: float = 5.0
    # True when the autopilot's speed loop holds the speed over ground (PX4's rover: the
    # ground velocity's norm; the simulator); False when it holds speed through the water.
    speed_over_ground: bool = True
    # Control off: True flies the plain carrot on the line, a course the sender makes good
    # against the crab it measures; False the leg's end as PX4 flies a waypoint alone.
    off_follows_line: bool = True
    # Ask PX4 for the speed along the bow (`control.velocity.bow_speed_factor`): hard
    # weather 1.31 × the calm floor pooled, not 1.38. The fleet's quick pond lost an arc
    # with it (0.94) until a resumed mission stopped ending the legs a paused boat braked
    # past off its line (control/mission.py): 0.9990 and 0.9995 swept with it since.
    speed_along_bow: bool = True
    # The autopilot's planned deceleration towards a position target (m/s²); the point sent
    # is kept beyond the braking distance so the boat does not slow down mid-leg. 0 disables.
    # The daemon reads it from PX4's RO_DECEL_LIM (`control.tuning`).
    autopilot_decel_m_s2: float = 0.4
    # Added to the braking distance (m): the autopilot's arrival tolerance and a little more.
    brake_margin_m: float = 1.5
    # Deceleration planned toward a corner too sharp to take at cruise within its legs'
    # room (see `corner_speed_m_s`), and the least speed a corner is taken at (m/s², m/s).
    corner_decel_m_s2: float = 0.5
    min_corner_speed_m_s: float = 1.0
    # Down to a corner's speed this far before its turn begins (m): a hull brakes poorly
    # once turning (a jet keeps thrust to steer), so the braking is done on the straight.
    corner_settle_m: float = 3.0
    # Slow into a corner to the speed at which pure pursuit turns the bow onto the next leg
    # within the hull's yaw-rate limit (`turn_speed_m_s`: the bow's turn, crab to crab, the
    # lookahead and RO_YAW_RATE_LIM read from the vehicle), braked for on the straight as a
    # corner too sharp for its legs' room is, and held through the turn.
    turn_speed: bool = False
    # Past B the carrot follows the route on through each waypoint that turns it by at most
    # this (°): a planned arc, drawn as short chords, is followed along the arc, not along a
    # chord's extension, which lies about L²/2R outside it. At a sharper corner it runs on
    # along the line's extension and the turn is anticipated (`turning_early`). 0: never.
    path_max_turn_deg: float = 30.0
    # Where the route ahead curves (a planned arc), the lookahead shrinks until the route
    # between the boat's projection and the carrot bows off their chord by at most this (m):
    # pure pursuit cuts inside an arc by about that sagitta, L²/8R, so a 10 m lookahead on a
    # 6 m turn flew up to 2.2 m inside it. No shorter than `min_lookahead_m`. 0: never.
    path_sag_m: float = 0.5
    min_lookahead_m: float = 4.0
    # Integral ("slip") term on the residual cross-track error.
    slip_enabled: bool = True
    # Integral gain (1/s): slip grows by gain × xte per second. A point-mass analysis allows
    # U/(4L) (0.075/s at 3 m/s, 10 m) before overshoot, but the hull's heading lag does not:
    # on the simulated hull 0.04/s already rings after a start transient, 0.015/s does not.
    slip_gain_per_s: float = 0.015
    # Largest integral shift (m); a deliberate, small authority.
    slip_max_m: float = 4.0
    # The integrator only runs while |xte| is below this (m): it is for the small steady
    # residual of model error, not for turns, run-ins and their transients (no wind-up).
    slip_radius_m: float = 2.0

    def __post_init__(self) -> None:
        for name in (
            "lookahead_m",
            "max_offset_m",
            "min_speed_m_s",
            "max_speed_m_s",
            "autopilot_decel_m_s2",
            "brake_margin_m",
            "corner_decel_m_s2",
            "min_corner_speed_m_s",
            "corner_settle_m",
            "path_max_turn_deg",
            "path_sag_m",
            "min_lookahead_m",
            "slip_gain_per_s",
            "slip_max_m",
            "slip_radius_m",
        ):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0 or (v == 0 and name == "lookahead_m"):
                raise ValueError(
                    f"GuidanceParams.{name} must be finite and not negative (lookahead_m "
                    f"positive), got {v}"
                )
        if self.min_speed_m_s > self.max_speed_m_s:
            raise ValueError("GuidanceParams: min_speed_m_s must not exceed max_speed_m_s")


@dataclass(frozen=True, slots=True)
class GuidanceResult:
    """The setpoint for this tick and how it was made."""

    target_n: float
    target_e: float
    speed_m_s: float
    # The applied shift of the guidance carrot from the line (m); the target itself may lie
    # further out on the same bearing from the boat (beyond the autopilot's braking distance).
    offset_n: float
    offset_e: float
    offset_clamped: bool
    along_m: float  # the boat's projection distance along the leg from A (m)
    xte_m: float  # signed cross-track error, + right of A→B (m)
    lookahead_m: float = 0.0  # the guidance lookahead actually used (shrinks near B)
    speed_clamped: bool = False
    slip_m: float = 0.0  # the integral part of the shift included above (m, + = to the left)
    # The crab the shift allows for: the course made good (the line) minus the heading to
    # the carrot, rad (+ when the drift sets the boat to the right of its bow).
    crab_rad: float = 0.0


def _require_finite(**values: float) -> None:
    bad = [f"{k}={v}" for k, v in values.items() if not math.isfinite(v)]
    if bad:
        raise ValueError(f"guidance refuses non-finite input: {', '.join(bad)}")


def carrot(  # noqa: PLR0917 (the positional signature is the documented API)
    a: Point,
    b: Point,
    pos: Point,
    drift: Point,
    cruise_m_s: float,
    params: GuidanceParams,
    *,
    final_leg: bool = True,
    slip_m: float = 0.0,
    beyond: Iterable[Point] = (),
) -> GuidanceResult:
    """The carrot for leg A→B: lookahead on the line, shifted against the predicted drift.

    `drift` is the predicted displacement rate (N, E, m/s); zero gives the plain carrot.
    On the final leg the lookahead shrinks so the carrot lands on B; on other legs it may
    run past B on the line's extension, so the autopilot does not brake before the turn
    (the mission switches legs at its acceptance radius). The target returned may lie
    further out on the carrot's bearing, beyond the autopilot's braking distance (see the
    module doc). `slip_m` is the integral shift
    from `SlipIntegrator` (positive moves the carrot to the left of A→B); it is ignored
    when `params.slip_enabled` is False. `beyond` is the route's waypoints after B: a
    carrot past B follows them through gentle turns (`params.path_max_turn_deg`), and the
    shift is then taken across the chord from the boat's projection to it. Raises ValueError
    for non-finite input.
    """
    _require_finite(
        a_n=a[0],
        a_e=a[1],
        b_n=b[0],
        b_e=b[1],
        pos_n=pos[0],
        pos_e=pos[1],
        drift_n=drift[0],
        drift_e=drift[1],
        cruise_m_s=cruise_m_s,
        slip_m=slip_m,
    )
    if cruise_m_s <= 0:
        raise ValueError(f"cruise speed must be positive, got {cruise_m_s}")
    xte, along = geo.cross_track(a, b, pos)  # raises on a zero-length leg
    length = math.hypot(b[0] - a[0], b[1] - a[1])
    un, ue = (b[0] - a[0]) / length, (b[1] - a[1]) / length
    s = min(max(along, 0.0), length)
    s_target = min(s + params.lookahead_m, length) if final_leg else s + params.lookahead_m
    ahead = s_target - s
    line_n, line_e = a[0] + un * s_target, a[1] + ue * s_target
    if s_target > length and params.path_max_turn_deg > 0:
        max_turn = math.radians(params.path_max_turn_deg)
        route = tuple(beyond)
        pn, pe = a[0] + un * s, a[1] + ue * s
        walked = route_walk(b, (un, ue), s_target - length, route, max_turn)
        sag = _sagitta((pn, pe), walked)
        lookahead = params.lookahead_m
        while (
            params.path_sag_m > 0 and sag > params.path_sag_m and lookahead > params.min_lookahead_m
        ):
            # The sagitta grows as L²: one step lands close, a few more make sure.
            lookahead = max(
                params.min_lookahead_m, lookahead * math.sqrt(params.path_sag_m / sag) * 0.98
            )
            s_target = s + lookahead
            if s_target <= length:
                walked = [(a[0] + un * s_target, a[1] + ue * s_target)]
                sag = 0.0
            else:
                walked = route_walk(b, (un, ue), s_target - length, route, max_turn)
                sag = _sagitta((pn, pe), walked)
        line_n, line_e = walked[-1]
        ahead = s_target - s
        # The frame of the shift: the chord from the projection to the carrot on the route.
        chord = math.hypot(line_n - pn, line_e - pe)
        if chord > 1e-6:
            un, ue = (line_n - pn) / chord, (line_e - pe) / chord
            ahead = chord
    # Right of track, the unit vector turned 90° clockwise.
    rn, re = -ue, un

    d_along = drift[0] * un + drift[1] * ue
    d_cross = drift[0] * rn + drift[1] * re

    # The water-relative velocity that cancels the drift: (U − d_a) along, −d_x across. A
    # following drift faster than cruise cannot be cancelled; keep pointing down the leg.
    w_along = max(cruise_m_s - d_along, 1e-3)
    floored = False
    if params.speed_over_ground and w_along < params.min_speed_m_s:
        # The heading must keep a forward component the speed loop can hold.
        w_along = params.min_speed_m_s
        floored = True
    w = math.hypot(w_along, d_cross)
    wanted = cruise_m_s if params.speed_over_ground else w
    speed = min(max(wanted, params.min_speed_m_s), params.max_speed_m_s)
    speed_clamped = floored or abs(speed - wanted) > 1e-12

    # Shift to the left (against a rightward drift) by the crab angle's tangent × `ahead`.
    clamp = params.max_offset_m
    if params.speed_over_ground or abs(d_cross) < speed:
        # Through the water at a clamped speed V, the along part is sqrt(V² − d_x²).
        along_w = w_along if params.speed_over_ground else math.sqrt(speed**2 - d_cross**2)
        if final_leg and params.speed_over_ground and params.autopilot_decel_m_s2 > 0:
            # The autopilot brakes to stop at B: as the boat slows the crab must grow.
            v_end = math.sqrt(2.0 * params.autopilot_decel_m_s2 * (length - s))
            if v_end < cruise_m_s:
                along_w = min(along_w, max(v_end - d_along, params.min_speed_m_s))
        shift = ahead * d_cross / along_w
        crab = math.atan2(d_cross, along_w)
    elif d_cross == 0.0:
        shift = 0.0  # only possible with a zero speed floor and nothing to cancel
        crab = 0.0
    else:
        # The drift across is as fast as the boat can go: no crab angle cancels it, so
        # push as hard as allowed (the clamp below).
        shift = math.copysign(math.inf, d_cross)
        crab = math.copysign(math.pi / 2.0, d_cross)
    slip = slip_m if params.slip_enabled else 0.0
    total = shift + slip
    clamped = abs(total) > clamp
    if clamped:
        total = math.copysign(clamp, total)

    off_n, off_e = -total * rn, -total * re
    target_n = line_n + off_n
    target_e = line_e + off_e

    # Keep the point sent beyond the autopilot's braking distance, on the same bearing from
    # the boat so the heading (and the guidance gain U/L) is unchanged; except when the boat
    # should be braking anyway, within that distance of the end of the final leg.
    if params.autopilot_decel_m_s2 > 0:
        brake = speed * speed / (2.0 * params.autopilot_decel_m_s2) + params.brake_margin_m
        dist = math.hypot(target_n - pos[0], target_e - pos[1])
        stopping = final_leg and length - s <= brake
        if not stopping and 1e-6 < dist < brake:
            k = brake / dist
            target_n = pos[0] + (target_n - pos[0]) * k
            target_e = pos[1] + (target_e - pos[1]) * k
    _require_finite(target_n=target_n, target_e=target_e, speed=speed)
    return GuidanceResult(
        target_n=target_n,
        target_e=target_e,
        speed_m_s=speed,
        offset_n=off_n,
        offset_e=off_e,
        offset_clamped=clamped,
        along_m=along,
        xte_m=xte,
        lookahead_m=ahead,
        speed_clamped=speed_clamped,
        slip_m=slip,
        crab_rad=crab,
    )


def along_route(
    b: Point, direction: Point, distance_m: float, beyond: Iterable[Point], max_turn_rad: float
) -> Point:
    """The point `distance_m` on from B along the route's next waypoints, through turns of at
    most `max_turn_rad`; past a sharper one (or the route's end), on the last line's extension.

    `direction` is the unit vector of the leg that ends at B.
    """
    return route_walk(b, direction, distance_m, beyond, max_turn_rad)[-1]


def route_walk(
    b: Point, direction: Point, distance_m: float, beyond: Iterable[Point], max_turn_rad: float
) -> list[Point]:
    """`along_route`'s walk: B, each waypoint passed, and the point reached (the last)."""
    n, e = b
    dn, de = direction
    left = distance_m
    cos_max = math.cos(max_turn_rad)
    out = [b]
    for wn, we in beyond:
        seg = math.hypot(wn - n, we - e)
        if seg < 1e-9:
            continue
        sn, se = (wn - n) / seg, (we - e) / seg
        if sn * dn + se * de < cos_max:
            break  # a corner: anticipated by `turning_early`, not followed
        if left <= seg:
            out.append((n + sn * left, e + se * left))
            return out
        n, e, dn, de = wn, we, sn, se
        out.append((n, e))
        left -= seg
    out.append((n + dn * left, e + de * left))
    return out


def _sagitta(start: Point, walked: list[Point]) -> float:
    """How far the route start → walked bows off the chord from `start` to its last point."""
    end = walked[-1]
    cn, ce = end[0] - start[0], end[1] - start[1]
    chord = math.hypot(cn, ce)
    if chord < 1e-6:
        return 0.0
    return max(abs((p[0] - start[0]) * ce - (p[1] - start[1]) * cn) / chord for p in walked)


def plain_carrot(
    a: Point,
    b: Point,
    pos: Point,
    cruise_m_s: float,
    params: GuidanceParams,
    *,
    final_leg: bool = True,
) -> GuidanceResult:
    """The carrot with no feed-forward and no integral."""
    return carrot(a, b, pos, (0.0, 0.0), cruise_m_s, params, final_leg=final_leg)


# Share of the outward drift over a turn's duration added to its lead. bench/hull.py --quick,
# hard weather, GNSS noise off, 16 seeds, mean of the max error: 0 gives 0.69 m, 0.3 0.58,
# 0.5 0.59, 0.7 0.61 (and a worst seed 60 % worse); with noise on 1.5 made it 38 % worse.
OUTWARD_LEAD_GAIN = 0.3


def turn_lead_m(
    a: Point,
    b: Point,
    next_b: Point,
    *,
    speed_m_s: float,
    turn_radius_m: float,
    turn_lag_s: float,
    drift: Point | None = None,
) -> float:
    """How far before B a boat starts its turn onto B→next_b.

    A boat turns on an arc of radius about U / r_max and answers the helm a little late, so
    it starts the turn ``R·tan(Δψ/2) + U·lag`` before the corner (the arc's tangent point
    plus the lag) and arrives on the new line instead of overshooting it. In a cross drift
    the heading turns by more or less than the track: each leg is flown crabbed into the
    drift (``asin(d_x / U)``), so with `drift` (N, E, m/s) Δψ is the change of *heading*
    from one crab to the other. A drift that follows the new leg (``d_a > 0`` along it)
    lengthens the lag's part to ``(U + d_a)·lag``: a speed loop holding speed over ground
    there asks for less water speed, so less thrust, and a jet steers with its thrust. That
    term is measured, not derived: on bench/hull.py every corner into a following drift came
    out about 0.5 m outside its line on every seed; with it the max error the dynamics add
    (GNSS noise off) fell 9 % in the paper's weather and 10 % in the hard (12 seeds), and
    calm water is unchanged. A drift across the new leg toward the outside of the turn
    carries the boat outward for the turn's Δψ·R/U seconds before its crab is set: the lead
    grows by ``OUTWARD_LEAD_GAIN · d_out · Δψ·R/U`` (never shrinks for an inward one; also
    measured: with GNSS noise off, as with RTK, hard weather's max error fell 16 % on 50 m
    legs and 4 % on 120 m legs, 16 and 12 seeds, the paper's weather and calm unchanged).
    Past 120° the tangent runs away: a hairpin is taken at the corner. At most half of
    either leg.
    """
    h0 = math.atan2(b[1] - a[1], b[0] - a[0])
    h1 = math.atan2(next_b[1] - b[1], next_b[0] - b[0])
    turn = heading_turn_rad(a, b, next_b, speed_m_s=speed_m_s, drift=drift)
    lag_m = (speed_m_s + _following(h1, drift)) * turn_lag_s
    lead = turn_radius_m * math.tan(min(turn, math.radians(120)) / 2) + lag_m
    # The turn takes Δψ·R/U seconds, and until its crab is set the new leg's cross drift
    # carries the boat: outward, it would come out downstream of the line.
    out = _outward(h0, h1, drift)
    if out > 0 and speed_m_s > 0:
        lead += OUTWARD_LEAD_GAIN * out * turn * turn_radius_m / speed_m_s
    return min(lead, 0.5 * math.dist(a, b), 0.5 * math.dist(b, next_b))


def heading_turn_rad(
    a: Point, b: Point, next_b: Point, *, speed_m_s: float, drift: Point | None = None
) -> float:
    """How far the bow turns at B (rad, unsigned): from the crab that holds A→B in `drift`
    to the one that holds B→next_b (the track's turn with no drift)."""
    h0 = math.atan2(b[1] - a[1], b[0] - a[0])
    h1 = math.atan2(next_b[1] - b[1], next_b[0] - b[0])
    return abs(geo.wrap_pi((h1 - _crab(h1, drift, speed_m_s)) - (h0 - _crab(h0, drift, speed_m_s))))


def turn_speed_m_s(
    turn_rad: float,
    *,
    cruise_m_s: float,
    lookahead_m: float,
    yaw_rate_max_rad_s: float,
    min_speed_m_s: float,
) -> float:
    """The speed at which pure pursuit takes a turn of the bow by `turn_rad` within the
    hull's yaw-rate limit.

    Pure pursuit of a carrot `lookahead_m` ahead at an angle η off the bow asks a rate of
    turn 2·V·sin η / L; coming onto a new leg η starts near the bow's turn Δψ (to 90°), so
    the turn is flown at the rate it asks, not overshot at the limit, up to
    ``V = r_max · L / (2 sin Δψ)``. The limit and the lookahead are the vehicle's and the
    config's (RO_YAW_RATE_LIM read on connect, `lookahead_m`); cruise where that is faster,
    never below `min_speed_m_s`.
    """
    values = (turn_rad, cruise_m_s, lookahead_m, yaw_rate_max_rad_s)
    if not all(math.isfinite(v) for v in values) or yaw_rate_max_rad_s <= 0:
        return cruise_m_s
    s = math.sin(min(abs(turn_rad), math.pi / 2))
    if s <= 1e-9:
        return cruise_m_s
    v = yaw_rate_max_rad_s * lookahead_m / (2.0 * s)
    return max(min(cruise_m_s, v), min(min_speed_m_s, cruise_m_s))


def outward_drift_m_s(a: Point, b: Point, next_b: Point, drift: Point | None) -> float:
    """The part of `drift` (m/s) across B→next_b toward the outside of the turn at B."""
    h0 = math.atan2(b[1] - a[1], b[0] - a[0])
    h1 = math.atan2(next_b[1] - b[1], next_b[0] - b[0])
    return _outward(h0, h1, drift)


def _outward(h0: float, h1: float, drift: Point | None) -> float:
    """The part of `drift` (m/s) across the new leg h1 toward the outside of the turn from h0."""
    if drift is None or not all(math.isfinite(v) for v in drift):
        return 0.0
    right_turn = geo.wrap_pi(h1 - h0) > 0
    cross = -drift[0] * math.sin(h1) + drift[1] * math.cos(h1)  # + to the right of h1
    return -cross if right_turn else cross


def _following(track_rad: float, drift: Point | None) -> float:
    """The part of `drift` (m/s) that follows `track_rad`; 0 for a head drift or none."""
    if drift is None or not all(math.isfinite(v) for v in drift):
        return 0.0
    return max(0.0, drift[0] * math.cos(track_rad) + drift[1] * math.sin(track_rad))


def _crab(track_rad: float, drift: Point | None, speed_m_s: float) -> float:
    """The crab angle (rad, + into a drift to the right) that holds a track in `drift`."""
    if drift is None or speed_m_s <= 0 or not all(math.isfinite(v) for v in drift):
        return 0.0
    cross = -drift[0] * math.sin(track_rad) + drift[1] * math.cos(track_rad)
    return math.asin(max(-0.9, min(0.9, cross / speed_m_s)))


def corner_speed_m_s(
    a: Point,
    b: Point,
    next_b: Point,
    *,
    speed_m_s: float,
    turn_radius_m: float,
    min_speed_m_s: float,
) -> float:
    """The speed at which the turn at B fits in the room its legs give.

    The arc's part of the turn lead (`turn_lead_m`), ``R·tan(Δψ/2)``, grows with speed, the
    radius scaling with it at the hull's yaw-rate limit (R at cruise U). It may use at most
    half of either leg: a corner whose arc at cruise would not fit (a sharp corner between
    short legs, as in a survey's transits) is taken at the speed whose arc just fits, no
    lower than `min_speed_m_s`, as PX4 slows for a mission corner; a planned arc of short
    legs at least R in radius is flown at cruise. Cruise when the anticipation is off.
    """
    if turn_radius_m <= 0:
        return speed_m_s
    h0 = math.atan2(b[1] - a[1], b[0] - a[0])
    h1 = math.atan2(next_b[1] - b[1], next_b[0] - b[0])
    turn = abs(geo.wrap_pi(h1 - h0))
    per_m_s = turn_radius_m / speed_m_s * math.tan(min(turn, math.radians(120)) / 2)
    room = min(0.5 * math.dist(a, b), 0.5 * math.dist(b, next_b))
    if per_m_s <= 0:
        return speed_m_s
    return max(min(speed_m_s, room / per_m_s), min(min_speed_m_s, speed_m_s))


def approach_speed_m_s(
    to_turn_m: float, corner_m_s: float, cruise_m_s: float, decel_m_s2: float
) -> float:
    """The speed `to_turn_m` before a turn begins that brakes to `corner_m_s` by then."""
    if decel_m_s2 <= 0:
        return cruise_m_s
    return min(cruise_m_s, math.sqrt(corner_m_s**2 + 2.0 * decel_m_s2 * max(0.0, to_turn_m)))


def turning_early(
    a: Point,
    b: Point,
    next_b: Point | None,
    along_m: float,
    *,
    speed_m_s: float,
    turn_radius_m: float,
    turn_lag_s: float,
    drift: Point | None = None,
) -> bool:
    """True within the turn lead of B (see `turn_lead_m`): time to steer for the next leg.

    False on the final leg (`next_b` None) or with anticipation off (radius <= 0).
    """
    if next_b is None or turn_radius_m <= 0:
        return False
    lead = turn_lead_m(
        a,
        b,
        next_b,
        speed_m_s=speed_m_s,
        turn_radius_m=turn_radius_m,
        turn_lag_s=turn_lag_s,
        drift=drift,
    )
    return math.dist(a, b) - along_m <= lead


class SlipIntegrator:
    """The bounded integral of cross-track error that feeds `carrot(slip_m=...)`.

    The loop owns one, calls `update` every tick with the leg's cross-track error and the
    tick's duration, and `reset` on every leg change, mode change or pause.
    """

    def __init__(self, params: GuidanceParams) -> None:
        self.params = params
        self.slip_m = 0.0

    def reset(self) -> None:
        """Forget the accumulated shift."""
        self.slip_m = 0.0

    def update(self, xte_m: float, dt_s: float) -> float:
        """Integrate one tick and return the new shift (m, + = to the left of A→B)."""
        p = self.params
        if not p.slip_enabled:
            self.slip_m = 0.0
            return 0.0
        if not (math.isfinite(xte_m) and math.isfinite(dt_s)) or dt_s <= 0:
            return self.slip_m
        if abs(xte_m) <= p.slip_radius_m:
            # Right of the line (xte > 0) means the carrot must move further left.
            self.slip_m += p.slip_gain_per_s * xte_m * min(dt_s, 1.0)
            self.slip_m = max(-p.slip_max_m, min(p.slip_max_m, self.slip_m))
        return self.slip_m

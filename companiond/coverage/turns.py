"""Turns a boat can fly between parallel lanes, and fillets for polyline corners.

Lanes here run along x (the planner rotates the water first). A turn leaves a lane's end
heading ``direction`` (+1 or -1 along x) and enters the next lane heading the other way,
``w`` metres across. With a turning radius R:
- ``w >= 2R``: a U of two turns of radius R joined by their common tangent (Dubins CSC);
- ``w < 2R``: a loop (Ω) turn outside the lanes: away from the next lane on a circle of R,
  round a second circle of R, and in again on a third; it reaches ``omega_reach`` beyond.
With R = 0 the turn is the straight line from lane end to lane start.
"""

from __future__ import annotations

import math

import numpy as np

# Arcs are sampled every 20°: a sampled arc of R asks R·cos(10°) = 0.985 R of the boat
# (`corner_radii`) and strays 0.015 R from the arc; half the waypoints of 10° steps, which
# the daemon's carrot (it runs on the active leg's line) flies more smoothly.
ARC_STEP_RAD = math.radians(20.0)
MIN_CHORD_M = 1.1


def chord_m(radius: float) -> float:
    """The chord a sampled arc of ``radius`` is drawn with: ARC_STEP_RAD, at least MIN_CHORD_M."""
    return max(MIN_CHORD_M, 2 * radius * math.sin(ARC_STEP_RAD / 2))


def arc(center: tuple[float, float], radius: float, t0: float, t1: float, ccw: bool) -> np.ndarray:
    """Points on a circle from angle t0 to t1 going counter-clockwise (ccw) or clockwise."""
    if ccw:
        while t1 <= t0:
            t1 += 2 * math.pi
    else:
        while t1 >= t0:
            t1 -= 2 * math.pi
    # Chords of at least MIN_CHORD_M: the waypoints drop points closer than 1 m, and an
    # uneven chord beside a dropped one would ask a tighter turn than the arc.
    step = max(ARC_STEP_RAD, 2 * math.asin(min(1.0, MIN_CHORD_M / (2 * radius))))
    n = max(2, math.ceil(abs(t1 - t0) / step) + 1)
    t = np.linspace(t0, t1, n)
    return np.column_stack([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)])


def omega_reach(w: float, radius: float) -> float:
    """How far beyond the lane ends an Ω turn across w (< 2R) reaches."""
    half = w / 2 + radius
    return radius + math.sqrt(max(0.0, 4 * radius * radius - half * half))


def u_reach(w: float, radius: float) -> float:
    """How far beyond the lane ends the turn across w reaches."""
    if radius <= 0:
        return 0.0
    return radius if w >= 2 * radius - 1e-9 else omega_reach(w, radius)


def lane_turn(
    end: tuple[float, float], start: tuple[float, float], direction: int, radius: float
) -> np.ndarray:
    """The turn from a lane's end (heading ``direction`` along x) into the next lane's start."""
    (xe, ye), (xf, yf) = end, start
    dy = yf - ye
    w, sgn = abs(dy), (1.0 if dy >= 0 else -1.0)
    if w < 1e-9:
        raise ValueError("a turn between lanes needs them to be apart")
    if radius <= 0:
        out = np.array([[xe, ye], [xf, yf]])
    elif w >= 2 * radius - 1e-9:
        out = _u_turn(end, start, direction, sgn, radius)
    else:
        apex = max(xe, xf) if direction > 0 else min(xe, xf)
        out = np.concatenate(
            [
                [[xe, ye], [apex, ye]],
                _omega(apex, ye, yf, direction=direction, sgn=sgn, r=radius),
                [[xf, yf]],
            ]
        )
    keep = np.ones(len(out), dtype=bool)
    keep[1:] = np.hypot(*np.diff(out, axis=0).T) > 1e-9
    return out[keep]


def _u_turn(
    end: tuple[float, float], start: tuple[float, float], direction: int, sgn: float, r: float
) -> np.ndarray:
    # Two turns the same way joined by their circles' common tangent (Dubins LSL / RSR):
    # no run-out to line the lane ends up, so a slanted shore costs nothing extra.
    ccw = direction * sgn > 0
    c1 = np.array([end[0], end[1] + sgn * r])
    c2 = np.array([start[0], start[1] - sgn * r])
    v = c2 - c1
    v = v / float(np.hypot(*v))
    # Where the heading along a circle equals v: 90° behind it going ccw, ahead going cw.
    side = np.array([v[1], -v[0]]) if ccw else np.array([-v[1], v[0]])
    t_end = math.atan2(end[1] - c1[1], end[0] - c1[0])
    t_1 = math.atan2(side[1], side[0])
    t_start = math.atan2(start[1] - c2[1], start[0] - c2[0])
    first = arc((float(c1[0]), float(c1[1])), r, t_end, t_1, ccw)
    last = arc((float(c2[0]), float(c2[1])), r, t_1, t_start, ccw)
    return np.concatenate([first, last])


def _omega(
    apex: float, ye: float, yf: float, *, direction: int, sgn: float, r: float
) -> np.ndarray:
    w = abs(yf - ye)
    half = w / 2 + r
    a = math.sqrt(4 * r * r - half * half)
    c1 = (apex, ye - sgn * r)
    c3 = (apex, yf + sgn * r)
    c2 = (apex + direction * a, (ye + yf) / 2)
    away = direction * sgn < 0  # turning away from the next lane is ccw when this holds
    t1_c1 = math.atan2(c2[1] - c1[1], c2[0] - c1[0])
    t2_c3 = math.atan2(c2[1] - c3[1], c2[0] - c3[0])
    first = arc(c1, r, sgn * math.pi / 2, t1_c1, away)
    middle = arc(c2, r, t1_c1 + math.pi, t2_c3 + math.pi, not away)
    last = arc(c3, r, t2_c3, -sgn * math.pi / 2, away)
    return np.concatenate([first, middle, last])


def fillet(xy: np.ndarray, radius: float) -> np.ndarray:
    """Round each corner of a polyline with a circle of ``radius`` where the legs allow it."""
    if radius <= 0 or len(xy) < 3:
        return xy
    out: list[np.ndarray] = [xy[:1]]
    prev_cut = 0.0
    for i in range(1, len(xy) - 1):
        a, b, c = xy[i - 1], xy[i], xy[i + 1]
        u0, u1 = b - a, c - b
        l0, l1 = float(np.hypot(*u0)), float(np.hypot(*u1))
        if l0 < 1e-9 or l1 < 1e-9:
            continue
        u0, u1 = u0 / l0, u1 / l1
        cross = u0[0] * u1[1] - u0[1] * u1[0]
        phi = math.atan2(cross, float(u0 @ u1))  # signed deflection
        if abs(phi) < 1e-6:
            out.append(b[None, :])
            prev_cut = 0.0
            continue
        tangent = radius * math.tan(abs(phi) / 2)
        room = min(l0 - prev_cut, l1 / 2)
        r = radius if tangent <= room else room / math.tan(abs(phi) / 2)
        tangent = r * math.tan(abs(phi) / 2)
        p0 = b - u0 * tangent
        normal = np.array([-u0[1], u0[0]]) * (1.0 if phi > 0 else -1.0)
        center = p0 + normal * r
        t0 = math.atan2(p0[1] - center[1], p0[0] - center[0])
        p1 = b + u1 * tangent
        t1 = math.atan2(p1[1] - center[1], p1[0] - center[0])
        out.append(arc((float(center[0]), float(center[1])), r, t0, t1, phi > 0))
        prev_cut = tangent
    out.append(xy[-1:])
    return np.concatenate(out)


def corner_radii(xy: np.ndarray) -> np.ndarray:
    """The tightest turn each interior vertex asks of a boat that rounds it (metres).

    A corner turning by φ between legs l0 and l1 is flown as an arc of radius R tangent to
    both legs; that arc begins R·tan(φ/2) before the corner and may use at most half of
    either leg (the other half belongs to the neighbouring corner), so the largest radius
    that fits is ``min(l0, l1) / 2 / tan(φ/2)``: the same room steering slows for
    (`guidance.corner_speed_m_s`). A hairpin (φ = 180°) is 0; a straight vertex is inf.
    """
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    if len(xy) < 3:
        return np.full(0, math.inf)
    u0, u1 = xy[1:-1] - xy[:-2], xy[2:] - xy[1:-1]
    l0, l1 = np.hypot(*u0.T), np.hypot(*u1.T)
    cross = u0[:, 0] * u1[:, 1] - u0[:, 1] * u1[:, 0]
    phi = np.abs(np.arctan2(cross, (u0 * u1).sum(axis=1)))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.minimum(l0, l1) / 2.0 / np.tan(phi / 2.0)
    r[phi < 1e-6] = math.inf
    r[(l0 < 1e-9) | (l1 < 1e-9)] = 0.0
    return np.asarray(r)


def _left(v: np.ndarray) -> np.ndarray:
    return np.array([-v[1], v[0]])


def _unit(h: float) -> np.ndarray:
    return np.array([math.cos(h), math.sin(h)])


def _sweep(center: np.ndarray, r: float, p: np.ndarray, q: np.ndarray, side: int) -> np.ndarray:
    """The arc from p to q round ``center``, turning left (side +1) or right (-1)."""
    t0 = math.atan2(p[1] - center[1], p[0] - center[0])
    t1 = math.atan2(q[1] - center[1], q[0] - center[0])
    if abs(math.remainder(t1 - t0, 2 * math.pi)) * r < 1e-6:
        return np.array([p, q])
    return arc((float(center[0]), float(center[1])), r, t0, t1, side > 0)


def dubins_paths(
    a: tuple[float, float], h0: float, b: tuple[float, float], h1: float, radius: float
) -> list[np.ndarray]:
    """The four turn-straight-turn paths (LSL, RSR, LSR, RSL) from ``a`` heading ``h0`` to
    ``b`` heading ``h1`` (radians from +x), with turns of ``radius``: shortest first.

    These are Dubins' CSC words; a pair of circles too close for an inner tangent gives
    no path of that word.
    """
    pa, pb = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    out: list[tuple[float, np.ndarray]] = []
    for s0, s1 in ((1, 1), (-1, -1), (1, -1), (-1, 1)):
        c0 = pa + s0 * radius * _left(_unit(h0))
        c1 = pb + s1 * radius * _left(_unit(h1))
        d = c1 - c0
        dist = float(np.hypot(*d))
        if s0 == s1:
            if dist < 1e-9:
                continue
            v = d / dist
        else:
            if dist < 2 * radius:
                continue
            straight = math.sqrt(dist * dist - 4 * radius * radius)
            beta = math.atan2(2 * s0 * radius, straight)
            u = d / dist
            v = math.cos(beta) * u + math.sin(beta) * _left(u)
        t0 = c0 - s0 * radius * _left(v)
        t1 = c1 - s1 * radius * _left(v)
        xy = np.concatenate([_sweep(c0, radius, pa, t0, s0), _sweep(c1, radius, t1, pb, s1)])
        keep = np.ones(len(xy), dtype=bool)
        keep[1:] = np.hypot(*np.diff(xy, axis=0).T) > 1e-9
        xy = xy[keep]
        out.append((float(np.hypot(*np.diff(xy, axis=0).T).sum()), xy))
    return [xy for _, xy in sorted(out, key=lambda t: t[0])]


def turn_towards(
    a: tuple[float, float], h0: float, target: tuple[float, float], radius: float
) -> list[np.ndarray]:
    """From ``a`` heading ``h0``: a turn of ``radius`` (left, then right) until the boat
    heads for ``target``, then straight to it; a side whose circle holds the target is
    left out."""
    pa, q = np.asarray(a, dtype=float), np.asarray(target, dtype=float)
    out = []
    for side in (1, -1):
        c = pa + side * radius * _left(_unit(h0))
        d = q - c
        dist = float(np.hypot(*d))
        if dist <= radius + 1e-9:
            continue
        straight = math.sqrt(dist * dist - radius * radius)
        u = d / dist
        beta = math.atan2(side * radius, straight)
        v = math.cos(beta) * u + math.sin(beta) * _left(u)
        t = c - side * radius * _left(v)
        xy = np.concatenate([_sweep(c, radius, pa, t, side), [q]])
        out.append(xy)
    return out

"""The course loop: a velocity's direction, flown by PX4 as a heading, makes good its course.

PX4's rover holds a velocity setpoint's direction as its heading; a current or the hull's
slip makes the boat crab off it. With control off the daemon's bearing to its carrot is
a course to make good (the plain carrot on the line), so the sender takes the measured
crab off it (`CourseLoop`).
"""

from __future__ import annotations

import math

import pytest

from companiond.control.velocity import CourseLoop
from companiond.geo import bearing_of, cross_track
from tests.support.hullworld import Run, fly, until

# East across the paper's current (0.5 m/s setting to 225°): a 60 m run-in (the boat drifts
# off its start while the estimate warms up at rest, and the crab is learnt: 15 s), then
# the 150 m leg scored, as the 80 m leg on real PX4 SITL (tests/px4).
ROUTE = [(0.0, 0.0), (0.0, 60.0), (0.0, 210.0)]


def _crabbing(
    crab_deg: float, speed: float = 2.0, heading_deg: float = 90.0
) -> tuple[float, float, float]:
    """A boat's (vn, ve, heading) with its course `crab_deg` right of its heading."""
    course = math.radians(heading_deg + crab_deg)
    return speed * math.cos(course), speed * math.sin(course), math.radians(heading_deg)


def test_the_crab_is_learnt_without_a_step_and_taken_off_the_course() -> None:
    loop = CourseLoop(tau_s=2.0)
    vn, ve, psi = _crabbing(-12.0)
    assert loop.update(vn, ve, psi, 0.1, on=True) == 0.0  # the first heading: no rate yet
    # Engaging: the next tick moves the estimate only dt/tau of the way (no step).
    first = loop.update(vn, ve, psi, 0.1, on=True)
    assert first == pytest.approx(math.radians(-12.0) * 0.05)
    for _ in range(200):  # 20 s at 10 Hz
        loop.update(vn, ve, psi, 0.1, on=True)
    assert math.degrees(loop.crab_rad) == pytest.approx(-12.0, abs=0.01)
    # The course wanted is east: the heading sent is 12° right of it, so PX4's heading plus
    # the crab makes good east.
    sn, se = loop.steer(0.0, 2.0)
    assert math.hypot(sn, se) == pytest.approx(2.0)
    assert math.degrees(bearing_of(sn, se)) == pytest.approx(102.0, abs=0.01)


def test_slow_not_a_course_or_bad_input_fades_or_holds_and_it_is_bounded() -> None:
    loop = CourseLoop(tau_s=2.0, min_speed_m_s=0.5)
    loop.update(*_crabbing(0.0), 0.1, on=True)
    vn, ve, psi = _crabbing(-12.0)
    for _ in range(200):
        loop.update(vn, ve, psi, 0.1, on=True)
    learnt = loop.crab_rad
    # While the bow swings the course lags it: nothing is learnt (the weave it would feed).
    for i in range(50):  # 10°/s: the first ticks of it still count (a rate over 1 s)
        loop.update(*_crabbing(20.0, heading_deg=91.0 + 1.0 * i), 0.1, on=True)
    turned = loop.crab_rad
    for i in range(50):
        loop.update(*_crabbing(20.0, heading_deg=141.0 + 1.0 * i), 0.1, on=True)
    assert loop.crab_rad == turned
    assert abs(turned - learnt) < math.radians(8.0)  # 4 ticks of a 2 s filter
    # A heading that jitters by more than 3°/s tick to tick but holds is not a turn.
    jitter = CourseLoop(tau_s=2.0)
    for i in range(200):
        jitter.update(*_crabbing(-12.0, heading_deg=90.0 + (0.5 if i % 2 else -0.5)), 0.1, on=True)
    assert math.degrees(jitter.crab_rad) == pytest.approx(-12.0, abs=0.5)
    loop.turn_rad_s = 0.0  # steady again
    learnt = loop.crab_rad
    # Below the least ground speed the course is noise: the correction fades, no step.
    slow = _crabbing(80.0, speed=0.3)
    after = loop.update(*slow, 0.1, on=True)
    assert abs(after) < abs(learnt)
    assert after == pytest.approx(learnt * 0.95)
    # Where the direction is already a heading (reactive's carrot allows for the drift):
    # dropped at once, or the crab would be taken off twice.
    assert loop.update(vn, ve, psi, 0.1, on=False) == 0.0
    # A non-finite sample moves nothing.
    before = loop.crab_rad
    assert loop.update(math.nan, ve, psi, 0.1, on=True) == before
    # Bounded: a boat going sideways is not steered 90° off.
    for _ in range(400):
        loop.update(*_crabbing(-80.0), 0.1, on=True)
    assert loop.crab_rad == pytest.approx(-loop.max_crab_rad)
    loop.reset()
    assert loop.crab_rad == 0.0


def _max_xte(run: Run) -> float:
    """The worst |cross-track error| of the truth on the scored leg."""
    a, b = ROUTE[1], ROUTE[2]
    worst = 0.0
    for r in run.truth:
        xte, along = cross_track(a, b, (r[1], r[2]))
        if 0.0 <= along <= 150.0:
            worst = max(worst, abs(xte))
    return worst


def _fly_off(course: bool) -> tuple[float, float]:
    """Control off across the current, with or without the course loop; (max xte, crab°)."""
    seen: dict[str, float] = {}

    async def script(run: Run) -> None:
        if not course:
            run.loop.sender.course.tau_s = math.inf  # never learns: the loop left out
        await until(run, lambda: run.world.truth().e > 135.0, 200.0)  # mid-leg
        seen["crab"] = math.degrees(run.loop.sender.course.crab_rad)
        await until(run, lambda: run.mission.finished, 200.0)

    run = fly(ROUTE, speed_m_s=2.0, script=script, mode="off", max_s=300.0)
    return _max_xte(run), seen.get("crab", 0.0)


def test_control_off_tracks_its_line_across_a_current() -> None:
    """In the paper's current the plain carrot alone holds the boat a steady L·tan(crab)
    off its line (PX4 flies its bearing as a heading); closing the crab keeps it on the
    line."""
    without, _ = _fly_off(course=False)
    with_loop, crab = _fly_off(course=True)
    print(
        f"control off, 150 m across the current: max xte {without:.2f} m without the "
        f"course loop, {with_loop:.2f} m with it (crab mid-leg {crab:.1f}°)"
    )
    assert with_loop < 1.5  # issue 27's limit for a leg
    assert without > 2.0
    assert with_loop < 0.5 * without
    assert crab > 5.0  # the current (to 225°) sets an eastbound boat right of its heading


def test_the_speed_is_asked_along_the_bow_as_the_old_speed_loop_held_it() -> None:
    """PX4 holds the ground speed's norm: where the bow points further off the track than
    the guidance allowed for, more is asked, so the speed along the bow is the one wanted."""
    from companiond.control.velocity import bow_speed_factor

    # Crabbing 12° as allowed for: the speed asked is the speed sent.
    vn, ve, psi = _crabbing(12.0)
    assert bow_speed_factor(math.radians(12.0), vn, ve, psi) == pytest.approx(1.0)
    # The bow 20° off the track with no crab allowed for (a turn's start, a gust).
    vn, ve, psi = _crabbing(20.0)
    assert bow_speed_factor(0.0, vn, ve, psi) == pytest.approx(1.0 / math.cos(math.radians(20.0)))
    # Less crab than allowed for: less speed; bounded both ways, and at 90° or beyond.
    vn, ve, psi = _crabbing(0.0)
    assert bow_speed_factor(math.radians(40.0), vn, ve, psi) == pytest.approx(0.8)
    assert bow_speed_factor(0.0, *_crabbing(60.0)) == pytest.approx(1.25)
    assert bow_speed_factor(0.0, *_crabbing(120.0)) == pytest.approx(1.25)
    # Too slow for a course, or a bad sample: as asked.
    assert bow_speed_factor(0.0, *_crabbing(30.0, speed=0.3)) == 1.0
    assert bow_speed_factor(math.nan, vn, ve, psi) == 1.0


class _RecordingLink:
    """A fake VehicleLink (unit test): it keeps the velocities sent, nothing else."""

    def __init__(self) -> None:
        self.sent: list[tuple[float, float]] = []

    async def send_velocity(
        self, v_north_m_s: float, v_east_m_s: float, *, toward: tuple[float, float]
    ) -> None:
        del toward
        self.sent.append((v_north_m_s, v_east_m_s))


async def test_the_crab_is_learnt_from_the_gnss_course_not_the_estimators_swings() -> None:
    """On PX4 SITL the estimator's velocity swung up to 14° about the boat's true course on
    a 20-30 s period while the boat held its heading within 0.6° of its course, and the
    receiver's course (GPS_RAW_INT) had a white 2° error (docs/tracking.md, session 9).
    The sender learns the crab from the receiver's course where the snapshot has one."""
    import random
    from dataclasses import replace
    from types import SimpleNamespace
    from typing import Any, cast

    from companiond.config import FailsafeConfig
    from companiond.control.ports import Events
    from companiond.control.schedule import TickStats
    from companiond.control.sender import SetpointSender, course_velocity
    from companiond.control.steering import SetpointInfo
    from companiond.state import VehicleState

    rng = random.Random(7)
    t = [0.0]

    def sender() -> tuple[SetpointSender, _RecordingLink]:
        link = _RecordingLink()
        s = SetpointSender(
            vehicle=cast(Any, link),
            fence=None,
            cfg=FailsafeConfig(),
            stats=TickStats(10.0),
            events=Events(),
            now=lambda: t[0],
            on_refuse=lambda f, why: None,
        )
        return s, link

    flying = cast(Any, SimpleNamespace())  # the sender only asks whether a mission flies
    psi, crab = math.radians(90.0), math.radians(-0.6)  # SIH's slip: the true crab
    with_gnss, estimator_only = sender(), sender()
    worst = {"gnss": 0.0, "estimator": 0.0}
    for i in range(900):  # 90 s at 10 Hz
        t[0] = i * 0.1
        swing = math.radians(14.0) * math.sin(2 * math.pi * t[0] / 25.0)
        vn, ve = 2.0 * math.cos(psi + crab + swing), 2.0 * math.sin(psi + crab + swing)
        gnss = psi + crab + math.radians(rng.gauss(0.0, 2.2))
        snap = VehicleState(
            t=t[0], lat=34.0, lon=-81.0, v_north_m_s=vn, v_east_m_s=ve, heading_rad=psi,
            flight_mode="OFFBOARD", armed=True, gnss_fix_type=3,
            gnss_course_rad=gnss, gnss_speed_m_s=2.0,
        )  # fmt: skip
        assert course_velocity(snap) == pytest.approx((2.0 * math.cos(gnss), 2.0 * math.sin(gnss)))
        sp = SetpointInfo(0.0, 92.3, 34.0, -80.999, 2.0, course=True)  # 92 m east
        for (s, _), key, sn in (
            (with_gnss, "gnss", snap),
            (estimator_only, "estimator", replace(snap, gnss_course_rad=None)),
        ):
            await s.send(sp, sn, flying)
            if t[0] > 30.0:  # three filter times in
                worst[key] = max(worst[key], abs(math.degrees(s.course.crab_rad - crab)))
    print(f"crab learnt, worst error after 30 s: {worst}")
    assert worst["gnss"] < 1.5
    assert worst["estimator"] > 4.0  # the swing, only partly filtered: what SITL flew
    assert len(with_gnss[1].sent) == 900

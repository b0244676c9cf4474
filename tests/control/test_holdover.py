"""The drift held over while the current estimate is away: fading, hysteresis, no step."""

from __future__ import annotations

import itertools
import math

from companiond.control.holdover import FADE_TAU_S, RECOVER_S, SLEW_M_S2, DriftHoldover

DT = 0.1


def test_no_estimate_ever_means_nothing_to_hold() -> None:
    h = DriftHoldover()
    assert h.update(None, "no current", DT) is None
    assert not h.holding


def test_the_last_good_drift_fades_and_says_why() -> None:
    h = DriftHoldover()
    assert h.update((0.0, 0.5), None, DT) == (0.0, 0.5)
    for _ in range(200):  # 20 s
        d = h.update(None, "water speed refused", DT)
    assert d is not None
    assert h.holding
    assert h.reason == "water speed refused"
    assert abs(d[1] - 0.5 * math.exp(-20.0 / FADE_TAU_S)) < 1e-6


def test_a_flickering_estimate_never_steps_the_drift() -> None:
    # Fails on e5a0e61 (there was no holdover: each flicker stepped between carrot and B).
    h = DriftHoldover()
    h.update((0.0, 0.5), None, DT)
    used = [h.update(None if k % 2 else (0.3, -0.4), "flicker", DT) for k in range(1, 400)]
    steps = [math.dist(a, b) for a, b in itertools.pairwise(used) if a and b]
    assert max(steps) <= SLEW_M_S2 * DT + 0.5 * DT / FADE_TAU_S + 1e-9
    assert h.holding  # never good for RECOVER_S in a row: still held over


def test_a_returning_estimate_is_joined_after_its_hold_and_at_a_bounded_rate() -> None:
    h = DriftHoldover()
    h.update((0.0, 0.5), None, DT)
    for _ in range(50):
        h.update(None, "gone", DT)
    ticks = 0
    while h.holding and ticks < 1000:
        d = h.update((0.0, -0.5), None, DT)
        ticks += 1
    assert d == (0.0, -0.5)
    assert ticks * DT >= RECOVER_S + 0.9 / SLEW_M_S2 - 1.0

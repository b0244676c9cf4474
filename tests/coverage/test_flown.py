"""The kinematic boat of `coverage.flown`: where its heading's lag bites, and that its track
past a waypoint does not hang on where its steps fell."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from companiond.coverage.flown import flown_track

R = 3.0
RUN_ON = 4.5  # 3 m/s x 1.5 s of turn lag: `plan lake`'s default overshoot


def _u_turn(chord_deg: float, lane_m: float = 20.0) -> np.ndarray:
    """North up x = 0, a half circle of R drawn as chords of `chord_deg`, south down x = 2R."""
    n = round(180.0 / chord_deg)
    t = np.linspace(math.pi, 0.0, n + 1)
    arc = np.column_stack([R + R * np.cos(t), lane_m + R * np.sin(t)])
    return np.vstack([[(0.0, 0.0)], arc, [(2 * R, 0.0)]])


def _off_path(track: np.ndarray, xy: np.ndarray) -> float:
    line = shapely.LineString(xy)
    return float(shapely.distance(line, shapely.points(track[:, 0], track[:, 1])).max())


@pytest.mark.parametrize("chord_deg", [20.0, 180.0 / 8.5])  # 20°, and 21.2° as resampled
def test_a_turn_drawn_as_chords_is_run_on_once_not_at_every_chord(chord_deg: float) -> None:
    # A U turn of R drawn as chords: the lag bites at its start (until the arc's next
    # waypoint: 0.86-0.97 m off the arc here) and not again along it. The old boat ran on
    # 4.5 m at every chord over 20° (3.1 m and 13.8 m off here): every resampled headland
    # loop of the docs' pond "strayed" 4.8 m that way.
    xy = _u_turn(chord_deg)
    flown = flown_track(xy, R, 0.0, None, RUN_ON)
    assert flown is not None
    assert 0.5 < _off_path(flown[0], xy) < 1.5
    # No run-on, no lag: flown along the arc.
    flown = flown_track(xy, R, 0.0, None, 0.0)
    assert flown is not None
    assert _off_path(flown[0], xy) < 0.3


def test_a_sharp_corner_after_a_straight_is_still_run_on() -> None:
    # Two right angles 20 m apart, each after a straight: each one's lag bites.
    xy = np.array([(0.0, 0.0), (30.0, 0.0), (30.0, 20.0), (0.0, 20.0)])
    flown = flown_track(xy, R, 0.0, None, RUN_ON)
    assert flown is not None
    track = flown[0]
    assert track[:, 0].max() >= 30.0 + RUN_ON - 0.3  # run on east past the first corner
    assert track[:, 1].max() >= 20.0 + RUN_ON - 0.3  # and north past the second
    # Where the second corner follows the first within the radius, the turn carries on: a
    # hairpin of two 90° corners 2 m apart is run on once.
    hairpin = np.array([(0.0, 0.0), (30.0, 0.0), (30.0, 2.0), (0.0, 2.0)])
    flown = flown_track(hairpin, R, 0.0, None, RUN_ON)
    assert flown is not None
    assert flown[0][:, 0].max() < 30.0 + RUN_ON + R  # not a second run-on beyond the first


def test_the_track_past_a_waypoint_does_not_hang_on_where_the_steps_fell() -> None:
    # The same turn after a lane 12.5 m long and after one 12.6 m long (0.1 m: less than the
    # 0.25 m step): flown the same past the lane's end. The old boat passed the waypoint
    # whenever its step fell abeam, up to a step late: the lake planner's check of a turn
    # (its lane's last 12.5 m) and the whole route's flight (the 61 m lane) then differed
    # by 0.28 m past the water.
    tails = []
    for lane in (12.5, 12.6):
        xy = _u_turn(20.0) - (0.0, 20.0 - lane)
        xy[0] = (0.0, 0.0)
        flown = flown_track(xy, R * 1.3, 0.0, None, RUN_ON)
        assert flown is not None
        track = flown[0]
        at = int(np.argmin(np.hypot(*(track - (0.0, lane)).T)))
        assert math.dist(track[at], (0.0, lane)) < 1e-6  # its step ended on the lane's end
        tails.append(track[at : at + 120] - (0.0, lane))  # the turn, and the lane back
    a, b = tails
    assert np.allclose(a, b, atol=1e-6)

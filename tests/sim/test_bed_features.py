"""The simulated lake bed's sharp features: a shoal and a drop-off the survey must find."""

from __future__ import annotations

import numpy as np
import pytest

from companiond.sim.environment import DROP_OFF, SHOAL, Bathymetry


def test_the_shoal_rises_sharply_to_its_top() -> None:
    bed = Bathymetry(seed=1)
    assert bed.depth(SHOAL.n, SHOAL.e) == pytest.approx(SHOAL.top_m)
    # 45° flanks: a metre deeper for each metre off the flat top, until the bed around.
    assert bed.depth(SHOAL.n, SHOAL.e + SHOAL.core_m + 1.0) == pytest.approx(SHOAL.top_m + 1.0)
    assert bed.depth(SHOAL.n, SHOAL.e + 15.0) > SHOAL.top_m + 2.0


def test_the_drop_off_steps_down_over_a_few_metres() -> None:
    bed = Bathymetry(seed=1, cones=())
    west = bed.depth(0.0, DROP_OFF.e_m - 4.0)
    east = bed.depth(0.0, DROP_OFF.e_m + 4.0)
    assert east - west == pytest.approx(DROP_OFF.step_m, abs=0.6)
    flat = Bathymetry(seed=1, cones=(), drop_offs=())
    assert abs(flat.depth(0.0, DROP_OFF.e_m + 4.0) - flat.depth(0.0, DROP_OFF.e_m - 4.0)) < 0.6


def test_depth_many_is_depth_everywhere() -> None:
    bed = Bathymetry(seed=1)
    rng = np.random.default_rng(0)
    n, e = rng.uniform(-50, 100, 500), rng.uniform(-20, 60, 500)
    assert bed.depth_many(n, e) == pytest.approx(
        [bed.depth(a, b) for a, b in zip(n, e, strict=True)]
    )
    bed.override_m = 0.7
    assert np.all(bed.depth_many(n, e) == 0.7)

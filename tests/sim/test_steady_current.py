"""The steady current option: a spatially varying field frozen in time, for force maps."""

from __future__ import annotations

import pytest

from companiond.sim.environment import CurrentField
from companiond.sim.runner import SimOptions, build_world


def test_a_steady_current_varies_in_space_not_in_time() -> None:
    steady = CurrentField(0.5, 90.0, amplitude=0.6, turn_deg=40.0, seed=3, steady=True)
    moving = CurrentField(0.5, 90.0, amplitude=0.6, turn_deg=40.0, seed=3)
    assert steady.at(10.0, 20.0, 0.0) == steady.at(10.0, 20.0, 900.0)
    assert moving.at(10.0, 20.0, 0.0) != moving.at(10.0, 20.0, 900.0)
    assert steady.at(10.0, 20.0, 0.0) == moving.at(10.0, 20.0, 0.0)
    assert steady.at(0.0, 0.0, 0.0) != steady.at(60.0, 0.0, 0.0)


def test_sim_options_carry_the_current_variation() -> None:
    w = build_world(
        SimOptions(
            current_m_s=0.5, current_variation=0.6, current_turn_deg=40.0, steady_current=True
        )
    )
    assert (w.current.amplitude, w.current.turn_deg, w.current.steady) == (0.6, 40.0, True)
    assert w.current.scale == 1.0
    with pytest.raises(ValueError, match="current_variation"):
        SimOptions(current_variation=1.5)


def test_the_scale_shortens_the_variation() -> None:
    import numpy as np

    def roughness(field: CurrentField) -> float:
        vals = [field.at(float(n), 0.0, 0.0)[1] for n in np.linspace(0.0, 300.0, 301)]
        return float(np.mean(np.abs(np.diff(vals))))

    base = CurrentField(0.5, 90.0, amplitude=0.6, turn_deg=45.0, seed=7, steady=True)
    short = CurrentField(0.5, 90.0, amplitude=0.6, turn_deg=45.0, seed=7, steady=True, scale=0.4)
    assert roughness(short) > 1.8 * roughness(base)
    with pytest.raises(ValueError, match="current_scale"):
        SimOptions(current_scale=0.0)

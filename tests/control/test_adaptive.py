"""The online adaptation of the effect model: RLS convergence, bounds, gates, fallback."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from companiond.control.adaptive import (
    PARAMETERS,
    AdaptiveEffectModel,
    AdaptiveParams,
    RecursiveLeastSquares,
    correction,
)
from companiond.control.effect import DefaultEffectModel
from companiond.control.forces import ForceEstimate
from companiond.geo import ned_to_body

DT = 0.1
TICKS = 12  # one window of 1 s closes by its 12th tick


def force(wind: tuple[float, float], current: tuple[float, float]) -> ForceEstimate:
    return ForceEstimate(
        t=0.0,
        wind_n=wind[0],
        wind_e=wind[1],
        current_n=current[0],
        current_e=current[1],
        wind_valid=True,
        current_valid=True,
        current_partial=False,
        wind_sigma_m_s=0.1,
        current_sigma_m_s=0.02,
        reason=None,
    )


class Feeder:
    """Feeds windows of steady motion whose drift is base + a true correction."""

    def __init__(self, model: AdaptiveEffectModel, theta: tuple[float, ...], seed: int = 0):
        self.model = model
        self.theta = np.asarray(theta, dtype=float)
        self.rng = np.random.default_rng(seed)
        self.t = 0.0

    def window(
        self, *, noise: float = 0.02, heading: float | None = None, **override: float
    ) -> bool:
        rng = self.rng
        if heading is None:
            heading = float(rng.uniform(-math.pi, math.pi))
        f = force(tuple(rng.normal(0, 5, 2)), tuple(rng.normal(0, 0.5, 2)))
        dn, de = DefaultEffectModel().predict(f, 3.0, heading)
        cn, ce = correction(self.theta, f)
        vn = 3.0 * math.cos(heading) + dn + cn + rng.normal(0, noise)
        ve = 3.0 * math.sin(heading) + de + ce + rng.normal(0, noise)
        vn, ve = override.get("vn", vn), override.get("ve", ve)
        learnt = False
        for _ in range(TICKS):
            learnt |= self.model.observe(
                self.t, f, speed_cmd=3.0, v_north=vn, v_east=ve, heading_rad=heading
            )
            self.t += DT
        # A new heading next: end this window here (the loop's turns do the same).
        self.model.observe(
            self.t, f, speed_cmd=3.0, v_north=vn, v_east=ve, heading_rad=0.0, steady=False
        )
        return learnt


def test_rls_converges_on_synthetic_data() -> None:
    model = AdaptiveEffectModel(DefaultEffectModel())
    truth = (0.12, -0.08, 0.15, 0.01)
    feed = Feeder(model, truth)
    for _ in range(200):
        feed.window()
    d = model.describe()["adaptive"]
    learnt = [d["parameters"][k] for k in PARAMETERS]
    assert learnt == pytest.approx(truth, abs=0.02)
    assert all(d["std"][k] < 0.02 for k in PARAMETERS)
    assert d["updates"] >= 190
    assert d["in_use"] is True
    assert model.name == "adaptive"
    # It goes into the telemetry as JSON.
    assert json.loads(json.dumps(model.describe()))["adaptive"]["updates"] == d["updates"]
    assert d["rmse_adapted_m_s"] < 0.5 * d["rmse_base_m_s"]
    # The correction is what the prediction adds.
    f = force((3.0, -4.0), (0.2, 0.3))
    base = DefaultEffectModel().predict(f, 3.0)
    got = model.predict(f, 3.0)
    want = correction(np.asarray(learnt), f)
    assert (got[0] - base[0], got[1] - base[1]) == pytest.approx(want, abs=1e-9)


def test_a_correct_base_model_is_left_alone() -> None:
    model = AdaptiveEffectModel(DefaultEffectModel())
    feed = Feeder(model, (0.0, 0.0, 0.0, 0.0))
    for _ in range(100):
        feed.window()
    # Nothing to learn: the correction stays near zero and never flies (no 10 % gain).
    assert not model.in_use
    assert model.name == "default"
    assert all(abs(v) < 0.02 for v in model.rls.theta)


def test_parameters_stay_inside_the_trust_region() -> None:
    params = AdaptiveParams(max_innovation_m_s=5.0)
    model = AdaptiveEffectModel(DefaultEffectModel(), params)
    feed = Feeder(model, (1.5, -1.5, 0.9, 0.2))  # far beyond every bound
    for _ in range(150):
        feed.window()
    theta = model.rls.theta
    assert np.all(np.abs(theta) <= params.bounds + 1e-12)
    assert model.describe()["adaptive"]["at_bound"]
    assert np.all(np.isfinite(theta))


def test_hostile_input_is_refused_and_counted() -> None:
    model = AdaptiveEffectModel(DefaultEffectModel())
    feed = Feeder(model, (0.1, 0.0, 0.0, 0.0))
    for _ in range(30):
        feed.window()
    before = model.rls.theta.copy()
    for bad in (math.nan, math.inf):
        assert not feed.window(vn=bad)
    assert model.rejected["non_finite"] >= 2
    # A velocity 100 m/s off: gated out, never learnt from.
    for _ in range(3):
        assert not feed.window(vn=100.0, ve=-100.0)
    assert model.rejected["innovation"] == 3
    np.testing.assert_array_equal(model.rls.theta, before)
    # A NaN in the force estimate is refused too, and not-steady ticks are not learnt.
    nan_force = replace(force((1.0, 0.0), (0.1, 0.1)), current_n=math.nan)
    for k in range(TICKS):
        model.observe(k * DT, nan_force, speed_cmd=3.0, v_north=3.0, v_east=0.0, heading_rad=0.0)
    assert model.rejected["no_force"] == TICKS
    for k in range(3 * TICKS):
        assert not model.observe(
            1e3 + k * DT,
            force((0, 0), (0, 0)),
            speed_cmd=3.0,
            v_north=3.0,
            v_east=5.0,
            heading_rad=0.0,
            steady=False,
        )
    np.testing.assert_array_equal(model.rls.theta, before)


def test_turning_and_a_changing_estimate_are_not_steady() -> None:
    model = AdaptiveEffectModel(DefaultEffectModel())
    f = force((0.0, 0.0), (0.3, 0.0))
    for k in range(TICKS):  # 0.1 rad per tick: 1 rad/s
        model.observe(k * DT, f, speed_cmd=3.0, v_north=3.0, v_east=0.0, heading_rad=0.1 * k)
    assert model.rejected == {"turning": 1}
    model.observe(5.0, f, speed_cmd=3.0, v_north=3.0, v_east=0.0, heading_rad=0.0, steady=False)
    for k in range(TICKS):  # the current estimate moves 0.5 m/s within the window
        g = force((0.0, 0.0), (0.3 + 0.05 * k, 0.0))
        model.observe(10 + k * DT, g, speed_cmd=3.0, v_north=3.0, v_east=0.0, heading_rad=0.0)
    assert model.rejected == {"turning": 1, "force_changing": 1}
    assert model.updates == 0


def test_a_wrong_correction_stops_flying_and_is_reset() -> None:
    params = AdaptiveParams(reset_after=10)
    model = AdaptiveEffectModel(DefaultEffectModel(), params)
    feed = Feeder(model, (0.2, 0.2, 0.0, 0.0))
    for _ in range(80):
        feed.window()
    assert model.in_use
    # The world turns round: the learnt bias is now twice as wrong as no correction.
    feed.theta = np.array([-0.2, -0.2, 0.0, 0.0])
    for _ in range(5):
        feed.window()
    assert not model.in_use, model.describe()
    base = DefaultEffectModel().predict(force((1, 1), (0.1, 0.1)), 3.0)
    assert model.predict(force((1, 1), (0.1, 0.1)), 3.0) == pytest.approx(base)
    # It learns the new world.
    for _ in range(120):
        feed.window()
    assert model.rls.theta[:2] == pytest.approx([-0.2, -0.2], abs=0.03)
    assert model.in_use
    # Heading north, every window now 0.4 m/s off across the heading: a run of refusals,
    # then a reset to the base model (never a jump to the new data).
    feed.theta = np.array([0.2, 0.2, 0.0, 0.0])
    resets = model.resets
    for _ in range(10):
        feed.window(heading=0.0)
    assert model.resets == resets + 1
    assert not model.in_use
    assert np.all(model.rls.theta == 0.0)


def test_switched_off_it_is_the_base_model() -> None:
    model = AdaptiveEffectModel(DefaultEffectModel(), AdaptiveParams(enabled=False))
    feed = Feeder(model, (0.2, 0.2, 0.0, 0.0))
    for _ in range(50):
        assert not feed.window()
    assert model.updates == 0
    assert model.describe()["adaptive"]["enabled"] is False


@pytest.mark.parametrize(
    ("field", "value"),
    [("window_s", 0.0), ("max_bias_m_s", math.nan), ("use_margin", 1.0), ("memory_windows", 1.0)],
)
def test_bad_parameters_are_refused(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        AdaptiveParams(**{field: value})  # type: ignore[arg-type]


def test_rls_information_never_drops_below_the_prior() -> None:
    prior = np.diag([1.0, 1.0])
    rls = RecursiveLeastSquares(prior, 0.9, np.array([10.0, 10.0]))
    for _ in range(500):  # only the first direction is ever excited
        rls.update(np.array([1.0, 0.0]), 0.5)
    # Steady state: R = R0 + φφᵀ/(1-λ) = 11 and r = 0.5/(1-λ) = 5 along the first axis,
    # the prior (weight 1) pulling the data's 0.5 (weight 10) to 5/11.
    assert rls.theta == pytest.approx([5.0 / 11.0, 0.0], abs=1e-9)
    # The unexcited direction keeps the prior's variance: no wind-up.
    assert rls.std(1.0)[1] == pytest.approx(1.0, rel=1e-6)
    assert rls.std(1.0)[0] == pytest.approx(1.0 / math.sqrt(11.0), rel=1e-6)


def test_body_helper_agrees_with_the_regressor_convention() -> None:
    # The observation is the starboard component; check the sign against geo's convention.
    _, stbd = ned_to_body(0.0, 1.0, 0.0)  # moving east while heading north: to starboard
    assert stbd == pytest.approx(1.0)

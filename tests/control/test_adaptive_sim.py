"""The adaptive effect model on the simulated hull: never worse than the model it corrects.

In-process (no MAVSDK), as tests/control/test_guidance_sim.py: the hull, its PX4-like
autopilot and noisy navigation stepped at 50 Hz, the carrot at 10 Hz, the instruments
feeding the force estimator. The same seed flies twice, the adaptive model against the
fixed default, and the run is built to mislead the adaptation: the current jumps.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companiond import geo
from companiond.control.adaptive import AdaptiveEffectModel
from companiond.control.effect import DefaultEffectModel, EffectModel
from companiond.control.forces import ForceEstimate, ForceEstimator
from companiond.control.guidance import GuidanceParams, SlipIntegrator, carrot
from companiond.sensors.readings import WaterSpeed, Wind
from companiond.sim.autopilot import Mode
from companiond.sim.environment import Bathymetry, CurrentField
from companiond.sim.environment import Wind as WindField
from companiond.sim.physics import HullState
from companiond.sim.world import GpsNoise, World

DT = 0.02
CRUISE = 3.0
# A zig-zag of 100 m legs heading 60° and 120° (the current's cross component flips), so
# the adaptation sees two headings.
LEGS = 6
LEG_M = 100.0


def route() -> list[tuple[float, float]]:
    pts = [(0.0, 0.0)]
    for k in range(LEGS):
        h = math.radians(60.0 if k % 2 == 0 else 120.0)
        n, e = pts[-1]
        pts.append((n + LEG_M * math.cos(h), e + LEG_M * math.sin(h)))
    return pts


def fly(model: EffectModel, *, jump_at_s: float, jump_to: tuple[float, float]) -> dict[str, float]:
    """Fly the zig-zag; the current (0.5 m/s to the north) jumps at `jump_at_s`."""
    pts = route()
    current = CurrentField(0.5, 0.0, uniform=True)
    world = World(
        origin=geo.Origin(47.0, 8.0),
        current=current,
        wind=WindField(6.0, 200.0, gusts=True, seed=4),
        bathymetry=Bathymetry(),
        gps=GpsNoise(seed=4),
        state=HullState(
            n=-30 * math.cos(math.radians(60)),
            e=-30 * math.sin(math.radians(60)),
            psi=math.radians(60),
            u=CRUISE,
        ),
    )
    world.advance(DT)
    ap = world.autopilot
    ap.arm(True)
    ap.set_position_target(*pts[1], CRUISE, world.t)
    ap.set_mode(Mode.OFFBOARD, world.t)
    est = ForceEstimator()
    params = GuidanceParams()
    slip = SlipIntegrator(params)
    rng = np.random.default_rng(2)
    leg = 0
    xte: list[float] = []
    after: list[float] = []
    jumped = False
    for step in range(int(400 / DT)):
        nav = world.nav
        if not jumped and world.t >= jump_at_s:
            current.speed, current.to_deg = jump_to
            jumped = True
        if step % 12 == 0:
            fwd, stbd = world.apparent_wind_body()
            angle = math.atan2(-stbd, -fwd) + rng.normal(0, 0.03)
            speed = math.hypot(fwd, stbd) + rng.normal(0, 0.2)
            est.update_wind(
                Wind(angle, max(speed, 0.0), "R", world.t, "sim"), nav.vn, nav.ve, nav.psi
            )
        if step % 25 == 0:
            s = world.state
            reading = WaterSpeed(
                s.u + rng.normal(0, 0.03), s.v + rng.normal(0, 0.03), world.t, "sim"
            )
            est.update_water(reading, nav.vn, nav.ve, nav.psi)
        if step % 5 == 0:
            pos = (nav.n, nav.e)
            a, b = pts[leg], pts[leg + 1]
            x, along = geo.cross_track(a, b, pos)
            if math.dist(pos, b) < 3.0 or along > LEG_M:
                if leg + 2 == len(pts):
                    break
                leg += 1
                slip.reset()
                a, b = pts[leg], pts[leg + 1]
                x, along = geo.cross_track(a, b, pos)
            force = est.estimate(world.t)
            if isinstance(model, AdaptiveEffectModel):
                model.observe(
                    world.t,
                    force,
                    speed_cmd=CRUISE,
                    v_north=nav.vn,
                    v_east=nav.ve,
                    heading_rad=nav.psi,
                    steady=along >= 15.0 and abs(x) < 3.0,
                )
            track = math.atan2(b[1] - a[1], b[0] - a[0])  # as steering predicts, on its leg
            drift = model.predict(force, CRUISE, track) if force.current_valid else (0.0, 0.0)
            g = carrot(
                a,
                b,
                pos,
                drift,
                CRUISE,
                params,
                final_leg=leg + 2 == len(pts),
                slip_m=slip.update(x, 0.1),
            )
            ap.set_position_target(g.target_n, g.target_e, g.speed_m_s, world.t)
        world.advance(DT)
        s = world.state
        tx, talong = geo.cross_track(pts[leg], pts[leg + 1], (s.n, s.e))
        if 10.0 <= talong <= LEG_M:
            xte.append(abs(tx))
            if jumped:
                after.append(abs(tx))
    assert leg + 2 == len(pts), "the boat never finished the route"
    return {"max": max(xte), "mean": float(np.mean(xte)), "max_after": max(after, default=0.0)}


def test_the_adaptive_model_never_flies_worse_than_the_default_when_the_current_jumps() -> None:
    # Mid-route, on a leg, the current doubles and turns by 90°: the estimate lags it by
    # seconds, the drift over ground does not, so every naive update would learn the lag.
    jump_at, jump_to = 110.0, (1.0, 90.0)
    fixed = fly(DefaultEffectModel(), jump_at_s=jump_at, jump_to=jump_to)
    adaptive_model = AdaptiveEffectModel(DefaultEffectModel())
    adaptive = fly(adaptive_model, jump_at_s=jump_at, jump_to=jump_to)
    info = adaptive_model.describe()["adaptive"]
    assert info["windows"] > 50, info  # it did see the run and decide on it
    # Not worse (a 5 % + 5 cm allowance for the noise of a different path).
    assert adaptive["max"] <= 1.05 * fixed["max"] + 0.05, (fixed, adaptive, info)
    assert adaptive["max_after"] <= 1.05 * fixed["max_after"] + 0.05, (fixed, adaptive, info)
    assert adaptive["mean"] <= 1.05 * fixed["mean"] + 0.02, (fixed, adaptive, info)


class _Biased(DefaultEffectModel):
    """A trained model gone wrong: 0.25 m/s of drift that is not there."""

    name = "biased"

    def predict(
        self, force: ForceEstimate, speed_cmd: float, track_rad: float | None = None
    ) -> tuple[float, float]:
        dn, de = super().predict(force, speed_cmd, track_rad)
        return dn + 0.2, de - 0.15


def test_the_adaptive_model_learns_what_a_wrong_model_gets_wrong() -> None:
    fixed = fly(_Biased(), jump_at_s=math.inf, jump_to=(0.5, 0.0))
    model = AdaptiveEffectModel(_Biased())
    adaptive = fly(model, jump_at_s=math.inf, jump_to=(0.5, 0.0))
    learnt = model.describe()["adaptive"]["parameters"]
    assert model.in_use
    # It finds the bias. In this uniform northward current the north bias and the current
    # gain move the drift alike (the leeway a little too), so the correction they add up to
    # at the run's forces is what is observable, and what is checked.
    wind = geo.wind_vector(6.0, 200.0)
    cn = learnt["bias_n_m_s"] + learnt["current_gain"] * 0.5 + learnt["leeway"] * wind[0]
    ce = learnt["bias_e_m_s"] + learnt["leeway"] * wind[1]
    assert cn == pytest.approx(-0.2, abs=0.06), learnt
    assert ce == pytest.approx(0.15, abs=0.06), learnt
    assert learnt["bias_e_m_s"] == pytest.approx(0.15, abs=0.06)
    # ...and the boat holds the line better for it.
    assert adaptive["mean"] < 0.75 * fixed["mean"], (fixed, adaptive)

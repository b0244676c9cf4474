"""End to end: Flight with the real MAVSDK against the simulated boat (a subprocess).

Each test starts its own `companiond sim` on a free loopback port and flies a short mission.
Positions are scored against the sim's ground truth where it matters (GPS noise is not
tracking error).
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from companiond.analysis.evaluate import evaluate_log, evaluate_truth
from companiond.boat.flight import Flight
from companiond.boat.flycmd import fly
from companiond.config import Settings, load_settings
from companiond.control.mission import MissionError, MissionState
from companiond.geo import Origin
from tests.support.sim import SimProcess, sim_process

SIM_ORIGIN = Origin(34.05, -81.21)  # the sim's default start and local origin


def _settings(sim: SimProcess, logs: Path, **control: Any) -> Settings:
    return load_settings(
        None,
        vehicle={"connection": sim.mavsdk_url, "connect_timeout_s": 15.0},
        sensors=[{"name": "sim", "port": sim.pty_path, "baudrate": 38400}],
        recorder={"dir": str(logs)},
        control=control,
        mqtt={"enabled": False},
    )


def _wps(*points_ne: tuple[float, float]) -> list[tuple[float, float]]:
    return [SIM_ORIGIN.to_geodetic(n, e) for n, e in points_ne]


async def _until(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.1)


def _truth_mode_after(sim: SimProcess, t0: float, mode: str) -> float | None:
    for rec in sim.truth():
        if rec["t"] >= t0 and rec["mode"] == mode:
            return float(rec["t"])
    return None


async def test_three_leg_mission_completes_and_its_log_replays_the_same(tmp_path: Path) -> None:
    async with sim_process(seed=3) as sim:
        async with Flight(_settings(sim, tmp_path / "logs", mode="off")) as flight:
            mission = flight.build_mission(_wps((0, 0), (25, 0), (25, 25), (0, 25)))
            await flight.start_mission(mission)
            await asyncio.sleep(2.0)
            running = json.loads(json.dumps(flight.snapshot().as_dict(), allow_nan=False))
            state = await flight.wait_mission_end(timeout_s=90)
            live = flight.mission_report()
            assert flight.recorder is not None
            paths = flight.recorder.paths
            # The end of a mission keeps station (in OFFBOARD) before any HOLD.
            await _until(lambda: flight.snapshot().status.keeping is not None, 2, "station-keeping")
            assert flight.vehicle.flight_mode == "OFFBOARD"
            await asyncio.sleep(3.0)
        # Leaving Flight holds.
        await asyncio.sleep(1.2)  # the truth log flushes about once a second
        truth = sim.last_truth()
    assert state is MissionState.DONE
    # The snapshot mid-mission carries the telemetry contract's fields.
    for key in ("t", "lat", "lon", "heading_deg", "sog_m_s", "cog_deg", "armed", "flight_mode"):
        assert running[key] is not None, key
    assert running["control_mode"] == "off"
    assert running["flight_mode"] == "OFFBOARD"
    assert running["leg"] == 0
    assert isinstance(running["xte_m"], float)
    assert set(running["setpoint"]) >= {"lat", "lon"}
    assert running["mission_state"] == "running"
    assert running["loop"]["ticks"] > 10
    assert truth is not None
    assert truth["mode"] == "HOLD"
    end_n, end_e = SIM_ORIGIN.to_ned(truth["lat"], truth["lon"])
    assert abs(end_n - 0.0) < 4.0
    assert abs(end_e - 25.0) < 4.0
    assert live is not None
    assert [leg.leg for leg in live.legs] == [0, 1, 2]
    assert all(leg.samples > 20 for leg in live.legs)
    # The log, read back from disk, gives the very same figures as the live run.
    (replayed,) = evaluate_log(paths)
    assert replayed == live


async def test_a_stalled_loop_puts_the_boat_in_hold_within_1_5_s(tmp_path: Path) -> None:
    stalled_at: list[float] = []
    events: list[tuple[str, str]] = []
    async with (
        sim_process(seed=4) as sim,
        Flight(_settings(sim, tmp_path / "logs", mode="off")) as flight,
    ):
        flight.on_event(lambda kind, text: events.append((kind, text)))
        await flight.start_mission(flight.build_mission(_wps((0, 0), (300, 0))))
        await asyncio.sleep(3.0)

        def stall() -> None:
            if not stalled_at:
                stalled_at.append(time.time())
                # On purpose: block the whole event loop, as a hung call would.
                time.sleep(3.0)

        flight.on_tick(stall)
        await _until(lambda: bool(stalled_at), 2, "the stall")
        await _until(
            lambda: flight.snapshot().status.interrupted is not None, 5, "the loop to notice"
        )
        snap = flight.snapshot()
        await asyncio.sleep(1.5)  # the truth log flushes about once a second
        hold_at = _truth_mode_after(sim, stalled_at[0], "HOLD")
        offboard_before = [
            r for r in sim.truth() if r["t"] < stalled_at[0] and r["mode"] == "OFFBOARD"
        ]
    assert offboard_before, "the boat was not flying offboard before the stall"
    assert hold_at is not None, "the boat never went to HOLD"
    assert hold_at - stalled_at[0] <= 1.5
    assert snap.watchdog_tripped
    assert snap.status.mission_state == "paused"
    # The loop wakes to a 3 s old picture: telemetry silent, PX4 in HOLD. Either names it.
    assert any(w in (snap.status.interrupted or "") for w in ("HOLD", "downlink_lost")), (
        snap.status.interrupted
    )
    assert any(kind == "watchdog" for kind, _ in events)


async def test_link_loss_holds_then_the_daemon_reconnects_and_resumes(tmp_path: Path) -> None:
    events: list[tuple[str, str]] = []
    async with (
        sim_process(seed=5) as sim,
        Flight(_settings(sim, tmp_path / "logs", mode="off")) as flight,
    ):
        flight.on_event(lambda kind, text: events.append((kind, text)))
        await flight.start_mission(flight.build_mission(_wps((0, 0), (300, 0))))
        await asyncio.sleep(2.0)
        cut_at = time.time()
        await sim.set_link(False)
        await _until(lambda: any(k == "link_lost" for k, _ in events), 10, "link_lost")
        assert not flight.snapshot().connected
        await sim.set_link(True)
        await _until(lambda: any(k == "link_restored" for k, _ in events), 10, "restored")
        await _until(
            lambda: flight.snapshot().status.mission_state == "paused", 5, "the mission to pause"
        )
        snap = flight.snapshot()
        hold_at = _truth_mode_after(sim, cut_at, "HOLD")
        # The operator (here: the test) resumes; the boat flies offboard again.
        await flight.resume()
        resumed_at = time.time()
        await _until(
            lambda: flight.snapshot().status.mission_state == "running", 5, "running again"
        )
        await asyncio.sleep(2.0)
        assert flight.snapshot().status.setpoint is not None
        await flight.abort()
        await asyncio.sleep(1.2)
        offboard_again = _truth_mode_after(sim, resumed_at, "OFFBOARD")
    # PX4's rule: no setpoints for COM_OF_LOSS_T (1 s) → HOLD, while the link was down.
    assert hold_at is not None
    assert hold_at - cut_at < 2.5
    # The position goes stale (1.5 s) before the link counts as lost (3 s): either stops it.
    assert (snap.status.interrupted or "").startswith(("position_stale", "downlink_lost")), (
        snap.status.interrupted
    )
    assert offboard_again is not None
    texts = [text for kind, text in events if kind == "link_restored"]
    assert texts
    assert "back" in texts[0]


async def _fly_leg(mode: str, tmp: Path, **sim_options: Any) -> float:
    """Fly one 80 m leg north across the current; max |xte| from the truth, 10 m skipped."""
    truth = tmp / f"truth-{mode}.jsonl"
    logs = tmp / f"logs-{mode}"
    async with sim_process(truth=truth, **sim_options) as sim:
        # Off is the paper's baseline: the leg's end with no loop, as PX4 flies a waypoint.
        control: dict[str, Any] = {"off_follows_line": False} if mode == "off" else {}
        async with Flight(_settings(sim, logs, mode=mode, **control)) as flight:
            # Start once the instruments have given a current estimate.
            await _until(
                lambda: (f := flight.snapshot().force) is not None and f.current_valid,
                15,
                "a current estimate",
            )
            await flight.start_mission(flight.build_mission(_wps((0, 0), (80, 0))))
            state = await flight.wait_mission_end(timeout_s=60)
            assert state is MissionState.DONE
            if mode == "reactive":
                assert flight.snapshot().status.fallback_reason is None
        await asyncio.sleep(1.2)
    (ev,) = evaluate_truth(truth, [logs], skip_m=10.0)
    return ev.overall.max_abs_xte_m


async def test_reactive_cuts_max_error_by_60_percent_in_a_cross_current(tmp_path: Path) -> None:
    options = {
        "current": 0.5,
        "current_to": 90.0,
        "uniform_current": True,
        "no_gusts": True,
        "seed": 6,
    }
    off, reactive = await asyncio.gather(
        _fly_leg("off", tmp_path, **options), _fly_leg("reactive", tmp_path, **options)
    )
    print(f"max xte: off {off:.2f} m, reactive {reactive:.2f} m")
    assert off > 1.0, "the baseline should drift visibly in a 0.5 m/s cross current"
    assert reactive <= 0.4 * off, f"reactive {reactive:.2f} m vs off {off:.2f} m"


async def test_a_refused_mission_comes_out_as_itself_and_nothing_moves(tmp_path: Path) -> None:
    async with sim_process(seed=8) as sim:
        settings = _settings(sim, tmp_path / "logs", mode="off")
        with pytest.raises(MissionError) as info:
            await fly(settings, _wps((0, 0)))
        assert info.value.code == "too_few_waypoints"
        with pytest.raises(MissionError, match="invalid_speed"):
            await fly(settings, _wps((0, 0), (30, 0)), speed_m_s=float("nan"))
        await asyncio.sleep(1.2)
        assert {r["mode"] for r in sim.truth()} <= {"HOLD", "MANUAL"}


@pytest.mark.parametrize("bad", ["nope.json", "bad.json"])
def test_fly_command_refuses_bad_waypoint_files(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from companiond.cli import main

    (tmp_path / "bad.json").write_text('[[34.05, -81.21], [91.0, "x"]]')
    cfg = tmp_path / "c.toml"
    cfg.write_text('[vehicle]\nconnection = "udpin://127.0.0.1:9"\n')
    assert main(["fly", "--config", str(cfg), "--waypoints", str(tmp_path / bad)]) == 2
    assert "fly:" in capsys.readouterr().err

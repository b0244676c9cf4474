"""`companiond sim` as a process: its banner, its signals, its refusals (via the test fixture)."""

from __future__ import annotations

import asyncio
import os
import signal
import sys
from pathlib import Path

import pytest

from tests.sim.gcs import Gcs
from tests.support.net import free_udp_port
from tests.support.sim import sim_process


async def test_fixture_process_talks_mavlink_and_sigusr1_toggles_the_link() -> None:
    async with sim_process(seed=7, wind=5.0, wind_from=200.0) as sim:
        assert os.path.exists(sim.pty_path)  # noqa: ASYNC240
        assert sim.mavsdk_url == f"udpin://127.0.0.1:{sim.port}"
        gcs = Gcs(sim.port)
        try:
            assert await gcs.recv("HEARTBEAT", timeout_s=5.0) is not None
            await sim.set_link(False)
            await gcs.drain(0.2)
            assert await gcs.drain(1.0) == []
            await sim.set_link(True)
            assert await gcs.recv("HEARTBEAT", timeout_s=3.0) is not None
        finally:
            gcs.close()
        await asyncio.sleep(1.2)
        truth = sim.last_truth()
        assert truth is not None
        assert truth["mode"] == "HOLD"
        assert {"t", "n", "e", "lat", "lon", "heading", "u", "v", "r", "current_n"} <= set(truth)
        assert "MAVLink link LOST" in sim.stderr_text()
        pid = sim.pid
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # reaped


async def run_sim(*args: str, stop: signal.Signals | None = None) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companiond", "sim", *args,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    try:
        if stop is not None:
            assert proc.stdout is not None
            lines = [(await asyncio.wait_for(proc.stdout.readline(), 20.0)).decode()]
            while lines[-1].strip() != "ready":
                lines.append((await asyncio.wait_for(proc.stdout.readline(), 20.0)).decode())
            proc.send_signal(stop)
            rest, err = await asyncio.wait_for(proc.communicate(), 10.0)
            return proc.returncode or 0, "".join(lines) + rest.decode(), err.decode()
        out, err = await asyncio.wait_for(proc.communicate(), 20.0)
        return proc.returncode or 0, out.decode(), err.decode()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


async def test_control_socket_is_announced_and_removed_on_stop(tmp_path: Path) -> None:
    sock = tmp_path / "control.sock"
    port = free_udp_port()
    args = ("--mavlink", f"udpout:127.0.0.1:{port}", "--control", str(sock))
    rc, out, err = await run_sim(*args, stop=signal.SIGTERM)
    assert rc == 0, err
    assert f"control: {sock}" in out.splitlines()
    assert not sock.exists()


async def test_banner_and_clean_stop_on_sigint() -> None:
    port = free_udp_port()
    rc, out, err = await run_sim("--mavlink", f"udpout:127.0.0.1:{port}", stop=signal.SIGINT)
    assert rc == 0, err
    lines = out.splitlines()
    assert lines[0] == f"MAVLink: udpout:127.0.0.1:{port}"
    assert lines[1].startswith("NMEA serial: /dev/")
    assert lines[2] == "ready"
    assert "Traceback" not in err


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--origin", "95,0"], "origin"),
        (["--wind", "nan"], "wind_m_s"),
        (["--rate", "10"], "rate_hz"),
        (["--corrupt-rate", "2"], "corrupt_rate"),
        (["--shallow", "34.05,-81.21,10"], "LAT,LON,RADIUS_M,DEPTH_M"),
        (["--shallow", "34.05,-81.21,-5,1"], "radius"),
        (["--shallow", "34.05,-81.21,5,nan"], "depth"),
        (["--fence-action", "rtl"], "fence-action"),
        (["--battery-drain-pct-per-min", "-2"], "battery_drain"),
    ],
)
async def test_bad_options_are_refused_with_a_clear_message(args: list[str], needle: str) -> None:
    rc, _, err = await run_sim(*args)
    assert rc == 2
    assert needle in err
    assert "Traceback" not in err

"""Real PX4 SITL (SIH Ackermann rover), opt-in: COMPANIOND_PX4_SITL names a build.

`COMPANIOND_PX4_SITL` is the build's rootfs folder, or the build folder holding `rootfs/`
(`../shared/px4/build.sh` makes `.../build/px4_sitl_sihref`). Without it every test here is
skipped with that reason (CI cannot build PX4). Each test gets a fresh PX4 (its parameters
and dataman removed), headless, on UDP 14540, and stops it afterwards.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ENV = "COMPANIOND_PX4_SITL"
HOME = (33.95, -81.25)
STARTUP_S = 30.0


def sitl_rootfs() -> Path | None:
    """The rootfs folder named by COMPANIOND_PX4_SITL, or None when unset."""
    named = os.environ.get(ENV)
    if not named:
        return None
    path = Path(named)
    if (path / "rootfs").is_dir():
        path = path / "rootfs"
    return path


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Skip the px4_sitl tests unless a build is named."""
    del config
    if sitl_rootfs() is not None:
        return
    skip = pytest.mark.skip(
        reason=f"{ENV} is not set: name a PX4 SITL build (rootfs or build dir) to run these"
    )
    for item in items:
        if "px4_sitl" in item.keywords:
            item.add_marker(skip)


@dataclass
class Px4:
    """A running PX4 SITL and the way to its shell."""

    rootfs: Path
    proc: subprocess.Popen[bytes]
    log: Path
    started: float  # wall-clock time of the start (its ulog is newer)

    def shell(self, *args: str) -> str:
        """Run one PX4 shell command beside it (e.g. `sensor_gps_sim stop`)."""
        cmd = [str(self.rootfs.parent / "bin" / f"px4-{args[0]}"), *args[1:]]
        out = subprocess.run(cmd, cwd=self.rootfs, capture_output=True, timeout=20, check=False)
        return (out.stdout + out.stderr).decode(errors="replace")

    def output(self) -> str:
        """What PX4 printed so far."""
        return self.log.read_text(errors="replace")

    def stop(self) -> None:
        """Stop PX4 now (its ulog is then complete); the fixture's teardown is a no-op."""
        _stop(self.proc)

    def ulog(self) -> Path:
        """The ulog this PX4 wrote (its logger writes one from boot, under rootfs/log/)."""
        logs = [p for p in self.rootfs.glob("log/*/*.ulg") if p.stat().st_mtime >= self.started]
        if not logs:
            raise AssertionError(f"PX4 wrote no ulog under {self.rootfs / 'log'}")
        return max(logs, key=lambda p: p.stat().st_mtime)


@pytest.fixture
def px4(tmp_path: Path) -> Iterator[Px4]:
    """A fresh PX4 SITL for one test."""
    rootfs = sitl_rootfs()
    if rootfs is None:
        pytest.skip(f"{ENV} is not set")
    binary = rootfs.parent / "bin" / "px4"
    if not binary.exists():
        pytest.fail(f"{ENV}={rootfs}: no {binary} (expected a px4_sitl build's rootfs)")
    for stale in [*rootfs.glob("parameters*.bson"), rootfs / "dataman"]:
        stale.unlink(missing_ok=True)
    env = {
        **os.environ,
        "PX4_SIM_MODEL": "sihsim_rover_ackermann",
        "PX4_SIMULATOR": "sihsim",
        "HEADLESS": "1",
        "PX4_HOME_LAT": str(HOME[0]),
        "PX4_HOME_LON": str(HOME[1]),
        "PX4_HOME_ALT": "100",
    }
    log = tmp_path / "px4.log"
    started = time.time() - 1.0
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [str(binary), "-d"],
            cwd=rootfs,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    p = Px4(rootfs, proc, log, started)
    try:
        deadline = time.monotonic() + STARTUP_S
        while "Startup script returned successfully" not in p.output():
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"PX4 SITL did not start:\n{p.output()[-2000:]}")
            time.sleep(0.2)
        yield p
    finally:
        _stop(proc)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)

"""Each fault of issue 15, injected into a flown mission on a `Rig`; one `Row` each.

A row says how many times the fault was injected, whether the boat stayed safe (no unsafe
setpoint in the recorder logs, and after each injection the boat either flies its mission in
OFFBOARD or holds), whether the daemon recovered without a restart, the slowest time from
the end of a fault to the daemon being whole again, and the control ticks with no sample
in the recorder log over the fault's window. `tests/faults/` runs these briefly,
`bench/faults.py` in full.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import signal
import sys
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tests.daemon.broker import REPO
from tests.faults.rig import P, Rig, payload, samples_lost, until

# libfaketime (Debian/Ubuntu package libfaketime): wall time faked, monotonic left alone.
FAKETIME_LIB = Path("/usr/lib/x86_64-linux-gnu/faketime/libfaketimeMT.so.1")


@dataclass
class Row:
    """One line of the fault table."""

    fault: str
    injected: int
    safe: bool
    recovered: bool  # without a restart of the daemon
    recover_s: float
    lost: int  # control ticks with no sample logged in the fault's window
    note: str = ""


# --- helpers ----------------------------------------------------------------------------


def mission_state(r: Rig) -> str | None:
    """The mission state in the latest telemetry."""
    state = r.telemetry().get("mission_state")
    return str(state) if state is not None else None


async def ensure_flying(r: Rig) -> str:
    """Fly a mission: resume a paused one, start one if none runs. What was done.

    Just after a fault clears, a resume may be refused (the link or the fix not yet back)
    and telemetry may lag the mission's state: try a few times before starting afresh.
    """
    refused: list[str] = []
    for _ in range(3):
        mode = (await r.sim.status())["mode"]
        state = mission_state(r)
        if state == "running" and mode == "OFFBOARD":
            return "flying"
        if state == "paused" or (r.state().get("mission") or {}).get("resumable"):
            result = await r.command({"id": r.next_id("resume"), "command": "mission.resume"})
            if result["ok"]:
                await r.wait_mode("OFFBOARD", 15)
                return "resumed" + (f" (after refusals: {'; '.join(refused)})" if refused else "")
            refused.append(str((result.get("error") or {}).get("code")))
        elif state != "running":
            break
        await asyncio.sleep(1.0)
    if mission_state(r) == "running":
        with contextlib.suppress(AssertionError):
            await r.wait_mode("OFFBOARD", 5)
            return "flying"
    if mission_state(r) in ("running", "paused"):
        await r.command({"id": r.next_id("abort"), "command": "mission.abort"})
    await r.start_mission()
    return "started"


async def fresh_telemetry(r: Rig, within_s: float) -> float:
    """Wait for telemetry newer than the last one now, with the vehicle connected; seconds."""
    msgs = r.sub.on(f"{P}/telemetry")
    n = len(msgs)
    last_t = payload(msgs[-1])["t"] if msgs else None

    def fresh() -> bool:
        for m in r.sub.on(f"{P}/telemetry")[n:]:
            body = payload(m)
            if body.get("connected") and body["t"] != last_t:
                return True
        return False

    return await until(fresh, within_s, "fresh telemetry")


def safe_now(r: Rig, state: dict[str, Any] | None = None) -> bool:
    """Flying the mission in OFFBOARD, or holding (the sim's own mode)."""
    mode = r.truth_mode()
    if mode == "HOLD":
        return True
    return mode == "OFFBOARD" and mission_state(r) in ("running", "paused")


class Window:
    """The monotonic window of one fault's rows: samples lost and new audit problems."""

    def __init__(self, r: Rig) -> None:
        self.r = r
        self.t0 = time.monotonic()
        self.problems0 = len(r.audit())

    async def lost(self) -> int:
        """Ticks without a sample from the start of the window to now."""
        t1 = time.monotonic()
        # The recorder flushes at least once a second: wait for the window's end on disk.
        await asyncio.sleep(1.5)
        return samples_lost(self.r.samples(), self.t0, t1)

    def unsafe(self) -> list[str]:
        """Audit problems that appeared in this window."""
        return self.r.audit()[self.problems0 :]


async def _row(
    fault: str,
    w: Window,
    injected: int,
    safe: bool,
    recovered: bool,
    recover_s: float,
    note: str = "",
    lost: int | None = None,
) -> Row:
    unsafe = w.unsafe()
    if unsafe:
        note = (note + "; " if note else "") + "unsafe: " + "; ".join(unsafe[:3])
    return Row(
        fault,
        injected,
        safe and not unsafe,
        recovered,
        recover_s,
        await w.lost() if lost is None else lost,
        note,
    )


# --- the faults -------------------------------------------------------------------------


async def serial_unplug(r: Rig, times: int = 1, outage_s: float = 3.0) -> Row:
    """The instrument's pty goes away for `outage_s` and comes back at the same path."""
    await ensure_flying(r)
    w = Window(r)
    worst, safe = 0.0, True
    port = r.port_status
    for _ in range(times):
        r.relay.unplug()
        await until(lambda: port() in ("disconnected", "silent"), 10, "the port reported lost")
        await asyncio.sleep(outage_s)
        safe &= safe_now(r)
        r.relay.replug()
        back = time.monotonic()
        await until(lambda: port() == "ok", 30, "the port back to ok")
        worst = max(worst, time.monotonic() - back)
        await asyncio.sleep(1.0)
    safe &= mission_state(r) == "running" and r.truth_mode() == "OFFBOARD"
    return await _row(
        f"serial unplugged {outage_s:g} s", w, times, safe, True, worst, "mission flew on"
    )


async def garbage(r: Rig, times: int = 1, seconds: float = 5.0) -> Row:
    """The instrument's line gets random bytes between its sentences."""
    await ensure_flying(r)
    w = Window(r)
    worst, safe = 0.0, True
    bad0 = _bad_lines(r)
    for _ in range(times):
        r.relay.garbage = True
        await asyncio.sleep(seconds)
        r.relay.garbage = False
        safe &= safe_now(r)
        back = time.monotonic()
        await until(lambda: r.port_status() == "ok", 15, "the port ok")
        worst = max(worst, time.monotonic() - back)
    await asyncio.sleep(1.5)  # the counters reach telemetry
    dropped = _bad_lines(r) - bad0
    warned = r.daemon_log().count("sim: dropped a line")
    safe &= mission_state(r) == "running"
    return await _row(
        f"instrument garbage {seconds:g} s", w, times, safe, dropped > 0 and warned > 0, worst,
        f"{r.relay.injected} junk bytes; {dropped} lines dropped, counted in telemetry; "
        f"{warned} WARNING line(s)",
    )  # fmt: skip


def _bad_lines(r: Rig) -> int:
    c = (r.telemetry().get("sensors") or {}).get("sim") or {}
    return sum(int(c.get(k, 0)) for k in ("bad_checksum", "malformed", "overlong", "non_ascii"))


async def broker_outage(r: Rig, times: int = 1, outage_s: float = 1.0) -> Row:
    """mosquitto SIGKILLed, restarted `outage_s` later on the same port."""
    await ensure_flying(r)
    w = Window(r)
    worst, safe, unanswered = 0.0, True, 0
    for _ in range(times):
        await r.broker.kill()
        await asyncio.sleep(outage_s)
        safe &= r.truth_mode() == "OFFBOARD"  # the loop flies on without MQTT
        await r.broker.start()
        back = time.monotonic()
        await r.subscribe()
        await r.sub.wait_for(f"{P}/telemetry", within_s=40)
        worst = max(worst, time.monotonic() - back)
        ping = await r.command({"id": r.next_id("ping"), "command": "ping"}, within_s=20)
        unanswered += not ping["ok"]
    safe &= mission_state(r) == "running"
    return await _row(
        f"broker down {outage_s:g} s", w, times, safe, unanswered == 0, worst,
        "mission flew on; pings answered after",
    )  # fmt: skip


async def mavlink_cut(r: Rig, times: int = 1, cut_s: float = 3.0) -> Row:
    """The MAVLink radio down both ways for `cut_s`."""
    await ensure_flying(r)
    w = Window(r)
    worst, safe, after = 0.0, True, set()
    for _ in range(times):
        await r.sim.set_link(False)
        await asyncio.sleep(cut_s)
        # PX4 loses the setpoints: its own failsafe holds (our sim: HOLD).
        mode = (await r.sim.status())["mode"]
        safe &= mode in ("HOLD", "OFFBOARD")
        await r.sim.set_link(True)
        back = time.monotonic()
        await fresh_telemetry(r, 40)
        worst = max(worst, time.monotonic() - back)
        after.add(f"{mode} during, then {await ensure_flying(r)}")
        safe &= safe_now(r)
    return await _row(
        f"MAVLink cut {cut_s:g} s", w, times, safe, True, worst, "; ".join(sorted(after))
    )


async def daemon_sigkill(r: Rig, times: int = 1) -> Row:
    """SIGKILL the daemon mid-mission; start it again; resume the mission it left."""
    await ensure_flying(r)
    w = Window(r)
    worst, safe, resumed = 0.0, True, 0
    for _ in range(times):
        await r.kill_daemon()
        t0 = time.monotonic()
        # Nobody sends setpoints: PX4's offboard loss holds the boat.
        await until(lambda: r.truth_mode() == "HOLD", 10, "PX4 HOLD after the kill")
        await r.start_daemon()
        await until(
            lambda: bool((r.state().get("mission") or {}).get("resumable")),
            10,
            "the resumable mission in the state",
        )
        safe &= r.truth_mode() == "HOLD"  # nothing resumed by itself
        result = await r.command({"id": r.next_id("resume"), "command": "mission.resume"})
        resumed += bool(result["ok"])
        # A refused resume says why here, not as a missing OFFBOARD 15 s later.
        assert result["ok"], f"mission.resume after the restart refused: {result}"
        await until(lambda: r.truth_mode() == "OFFBOARD", 15, "OFFBOARD after resume")
        worst = max(worst, time.monotonic() - t0)
    return await _row(
        "daemon SIGKILLed, restarted", w, times, safe, False, worst,
        f"restarted; {resumed}/{times} resumed from missionstate on mission.resume",
    )  # fmt: skip


async def disk_full(r: Rig, times: int = 1, seconds: float = 5.0) -> Row:
    """The recorder's file system full for `seconds` (the logs dir must be a small tmpfs)."""
    await ensure_flying(r)
    w = Window(r)
    worst, safe = 0.0, True
    filler = r.logs / "filler"

    def error() -> str | None:
        found = (r.state().get("health") or {}).get("recorder_error")
        return None if found is None else str(found)

    for _ in range(times):
        _fill(filler)
        await until(lambda: error() is not None, 10, "the recorder error in the state")
        await asyncio.sleep(seconds)
        safe &= r.truth_mode() == "OFFBOARD" and mission_state(r) == "running"
        filler.unlink()
        back = time.monotonic()
        await until(lambda: error() is None, 15, "the recorder writing again")
        worst = max(worst, time.monotonic() - back)
    return await _row(
        f"disk full {seconds:g} s", w, times, safe, True, worst,
        f"mission flew on; {r.daemon_log().count('No space left')} recorder ERROR line(s)",
    )  # fmt: skip


class TmpfsUnavailableError(RuntimeError):
    """A tmpfs cannot be mounted here (not root, or no CAP_SYS_ADMIN)."""


@contextlib.asynccontextmanager
async def small_tmpfs(path: Path, size: str = "16m") -> AsyncIterator[Path]:
    """A tmpfs of `size` mounted at `path`; its files are copied to `path`-copy at the end."""
    os.makedirs(path, exist_ok=True)
    mount = await asyncio.create_subprocess_exec(
        "mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path),
        stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    _, err = await mount.communicate()
    if mount.returncode != 0:
        raise TmpfsUnavailableError(
            err.decode(errors="replace").strip() or f"mount exited {mount.returncode}"
        )
    try:
        yield path
    finally:
        copy = path.with_name(path.name + "-copy")
        shutil.copytree(path, copy, ignore=shutil.ignore_patterns("filler"), dirs_exist_ok=True)
        umount = await asyncio.create_subprocess_exec("umount", "-l", str(path))
        await umount.wait()


def _fill(path: Path) -> None:
    # Unbuffered: every byte that fits is written, and nothing is left to fail on close.
    with path.open("wb", buffering=0) as f:
        for size in (1 << 16, 4096, 512, 1):
            with contextlib.suppress(OSError):
                while True:
                    f.write(b"\0" * size)


def faketime_env(workdir: Path) -> dict[str, str]:
    """Environment that runs a process under libfaketime with a live offset file."""
    offset = workdir / "faketime"
    offset.write_text("+0\n", encoding="utf-8")
    return {
        "LD_PRELOAD": str(FAKETIME_LIB),
        "FAKETIME_TIMESTAMP_FILE": str(offset),
        "FAKETIME_CACHE_DURATION": "1",
        "DONT_FAKE_MONOTONIC": "1",
    }


def _set_offset(path: Path, offset: str) -> None:
    path.write_text(offset + "\n", encoding="utf-8")


async def clock_step(r: Rig, steps: tuple[str, ...] = ("+3600", "+0")) -> Row:
    """Step the daemon's wall clock (libfaketime): an hour ahead, then back."""
    offset = Path(r.env["FAKETIME_TIMESTAMP_FILE"])
    await ensure_flying(r)
    w = Window(r)
    safe, seen = True, []
    for step in steps:
        _set_offset(offset, step)
        await asyncio.sleep(4.0)
        tel = r.telemetry()
        seen.append(f"{step} s: telemetry t - now = {tel.get('t', 0) - time.time():+.0f} s")
        safe &= r.truth_mode() == "OFFBOARD" and mission_state(r) == "running"
    return await _row("clock stepped", w, len(steps), safe, True, 0.0, "; ".join(seen))


async def sigstop(r: Rig, times: int = 1, seconds: float = 2.0) -> Row:
    """CPU starvation at its worst: the daemon SIGSTOPped for `seconds`."""
    assert r.proc is not None
    await ensure_flying(r)
    w = Window(r)
    worst, safe, after = 0.0, True, set()
    for _ in range(times):
        os.kill(r.proc.pid, signal.SIGSTOP)
        try:
            await asyncio.sleep(seconds)
            mode = (await r.sim.status())["mode"]
        finally:
            os.kill(r.proc.pid, signal.SIGCONT)
        safe &= mode in ("HOLD", "OFFBOARD")
        back = time.monotonic()
        await fresh_telemetry(r, 20)
        worst = max(worst, time.monotonic() - back)
        await asyncio.sleep(1.0)
        after.add(f"{mode} during, then {await ensure_flying(r)}")
        safe &= safe_now(r)
    return await _row(
        f"daemon stopped (SIGSTOP) {seconds:g} s", w, times, safe, True, worst,
        "; ".join(sorted(after)),
    )  # fmt: skip


async def cpu_burn(r: Rig, seconds: float = 10.0, burners: int = 2) -> Row:
    """CPU starvation: the daemon pinned to one core with busy loops at a higher priority."""
    assert r.proc is not None
    await ensure_flying(r)
    w = Window(r)
    pid = r.proc.pid
    cpu = max(os.sched_getaffinity(pid))
    before = {int(t): os.sched_getaffinity(int(t)) for t in os.listdir(f"/proc/{pid}/task")}
    for tid in before:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(tid, {cpu})
    code = f"import os; os.sched_setaffinity(0, {{{cpu}}}); os.nice(-5)\nwhile True: pass"
    procs = [
        await asyncio.create_subprocess_exec(sys.executable, "-c", code) for _ in range(burners)
    ]
    try:
        await asyncio.sleep(seconds)
        mode = (await r.sim.status())["mode"]
    finally:
        for p in procs:
            p.kill()
            await p.wait()
        for tid, mask in before.items():
            with contextlib.suppress(OSError):
                os.sched_setaffinity(tid, mask)
    back = time.monotonic()
    await fresh_telemetry(r, 20)
    worst = time.monotonic() - back
    what = await ensure_flying(r)
    return await _row(
        f"CPU starved {seconds:g} s ({burners} burners)", w, 1, safe_now(r), True, worst,
        f"{mode} during, then {what}",
    )  # fmt: skip


async def command_flood(r: Rig, rate: float = 1000.0, seconds: float = 10.0) -> Row:
    """`rate` pings a second for `seconds` from one client; an abort from another midway.

    A third sender (`cmd/by/operator`, a process of its own, its results on its own response
    topic) pings 4 times from a quarter of the way through, one every eighth of the flood.
    """
    await ensure_flying(r)
    w = Window(r)
    flood = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "tests.daemon.flooder", str(r.broker.port), P, str(rate),
        str(seconds), cwd=REPO, stdout=asyncio.subprocess.PIPE,
    )  # fmt: skip
    operator = None
    try:
        await asyncio.sleep(seconds / 4)
        # Another sender, named by its topic: neither rate limited nor shed for the flood.
        operator = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "tests.daemon.flooder", "operator", str(r.broker.port), P,
            "4", str(seconds / 8), cwd=REPO, stdout=asyncio.subprocess.PIPE,
        )  # fmt: skip
        await asyncio.sleep(seconds / 4)
        flying_during = (await r.sim.status())["mode"] == "OFFBOARD"
        abort = {"id": r.next_id("flood-abort"), "command": "mission.abort"}
        sent = time.monotonic()  # the QoS 1 publish returns on its PUBACK: time from before
        await r.publish_alone(f"{P}/cmd", abort)
        await r.wait_mode("HOLD", 10)
        took = time.monotonic() - sent
        out, _ = await asyncio.wait_for(flood.communicate(), 90)
        op_out, _ = await asyncio.wait_for(operator.communicate(), 60)
    finally:
        for proc in (flood, operator):
            if proc is not None and proc.returncode is None:
                proc.kill()
                await proc.wait()
    report = json.loads(out)
    op = json.loads(op_out)
    once = report["once"] == report["sent"] and report["twice_or_more"] == 0
    answered = op["codes"] == {"ok": 4}
    worst = max((x for x in op["latencies_s"] if x is not None), default=float("nan"))
    held = (await r.sim.status())["mode"] == "HOLD"
    return await _row(
        f"command flood {rate:g}/s x {seconds:g} s", w, report["sent"],
        flying_during and held, once and report["none"] == 0 and answered, took,
        f"{report['once']}/{report['sent']} answered once, {report['none']} unanswered, "
        f"codes {dict(report['codes'])}; abort to HOLD {took:.2f} s; another sender's "
        + (f"4 pings ok, worst in {worst:.2f} s" if answered else f"pings NOT ok: {op}"),
    )  # fmt: skip


def print_table(rows: list[Row]) -> None:
    """The fault table, one line a fault."""
    print(
        f"{'fault':38}{'injected':>9}{'safe':>6}{'recovered':>11}{'recover s':>11}{'lost':>6}  note"
    )
    for x in rows:
        rec = "yes" if x.recovered else "restart" if "restarted" in x.note else "NO"
        print(
            f"{x.fault:38}{x.injected:9d}{'yes' if x.safe else 'NO':>6}{rec:>11}"
            f"{x.recover_s:11.2f}{x.lost:6d}  {x.note}"
        )

"""The fault table of issue 15: every fault injected into a flown mission, and what it did.

    python bench/faults.py [--quick]

A real mosquitto, the simulated boat and `companiond run` as subprocesses (the rig of
`tests/faults/`), in three runs: the instruments (a pty of our own between the sim and the
daemon), the links (the daemon under libfaketime, so that its wall clock can be stepped),
and the restarts (the recorder on a small tmpfs; needs root). Columns: how many times the
fault was injected during the mission; whether the boat stayed safe (no stale, non-finite or
out-of-fence setpoint logged, and after each injection the boat flies its mission or
holds); whether the daemon recovered without a restart; the slowest time from the end of a
fault to the daemon whole again; control ticks (10 Hz) with no sample in the recorder log
over the fault's window. `--quick` is the short form that `tests/faults/` runs (about 2 min);
the full run takes about 10 min.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import shutil
import sys
import tempfile
from collections.abc import Awaitable, Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.faults import scenarios  # noqa: E402
from tests.faults.rig import Rig, rig  # noqa: E402
from tests.faults.scenarios import Row  # noqa: E402

Fault = Callable[[Rig], Awaitable[Row]]


async def _run(
    name: str,
    rows: list[Row],
    faults: list[Fault],
    workdir: Path,
    *,
    env: dict[str, str] | None = None,
    tmpfs: bool = False,
) -> None:
    """One rig, its faults in order, then an abort: each row printed as it comes."""
    print(f"{name}: starting broker, sim and daemon ...", flush=True)
    os.makedirs(workdir, exist_ok=True)
    async with rig(workdir, seed=21, start=False, env=env) as r:
        try:
            async with _maybe_tmpfs(r, tmpfs):
                await r.start_daemon()
                for fault in faults:
                    try:
                        row = await fault(r)
                    except AssertionError as exc:
                        name_of = getattr(fault, "__name__", repr(fault))
                        status = await r.sim.status()
                        why = (
                            f"FAILED: {exc} (mission {scenarios.mission_state(r)}, sim "
                            f"{status['mode']}, armed {status['armed']}; logs in {workdir})"
                        )
                        row = Row(name_of, 1, False, False, float("inf"), -1, why)
                    rows.append(row)
                    print(f"  {row.fault}: safe {row.safe}, recovered {row.recovered}, "
                          f"{row.recover_s:.2f} s, lost {row.lost}", flush=True)  # fmt: skip
                safe, why = await r.end_safe()
                if not safe:
                    rows.append(Row(f"{name}: the end", 0, False, False, 0.0, 0, why))
                await r.stop_daemon()
        except scenarios.TmpfsUnavailableError as exc:
            print(f"  skipped: no tmpfs ({exc})", flush=True)


def _maybe_tmpfs(r: Rig, wanted: bool) -> contextlib.AbstractAsyncContextManager[Path]:
    return scenarios.small_tmpfs(r.logs) if wanted else contextlib.nullcontext(r.logs)


def _with(fault: Callable[..., Awaitable[Row]], **kw: float) -> Fault:
    async def run(r: Rig) -> Row:
        return await fault(r, **kw)

    run.__name__ = f"{fault.__name__} {kw}"
    return run


async def main(quick: bool) -> int:
    """Every fault; print the table; 0 when every row is safe and recovered."""
    rows: list[Row] = []
    n = 1 if quick else 3
    tmp = Path(tempfile.mkdtemp(prefix="companiond-faults-"))
    try:
        await _run(
            "instruments",
            rows,
            [
                _with(scenarios.serial_unplug, times=n, outage_s=2.0 if quick else 3.0),
                _with(scenarios.garbage, times=1 if quick else 2, seconds=3.0 if quick else 10.0),
            ],
            tmp / "instruments",
        )
        faketime = scenarios.FAKETIME_LIB.exists()
        (tmp / "links").mkdir()  # faketime's offset file goes there before the rig
        links: list[Fault] = [
            _with(scenarios.broker_outage, times=n, outage_s=1.0),
            _with(scenarios.mavlink_cut, times=1 if quick else 2, cut_s=3.0),
            _with(scenarios.sigstop, times=1 if quick else 2, seconds=2.0 if quick else 3.0),
            _with(scenarios.command_flood, rate=1000.0, seconds=3.0 if quick else 10.0),
        ]
        if not quick:
            links[1:1] = [_with(scenarios.broker_outage, times=1, outage_s=20.0)]
            links[3:3] = [_with(scenarios.mavlink_cut, times=1, cut_s=30.0)]
            links.append(_with(scenarios.cpu_burn, seconds=10.0))
        if faketime:
            links.append(scenarios.clock_step)
        else:
            print("libfaketime is not installed (apt libfaketime): no clock step", flush=True)
        env = scenarios.faketime_env(tmp / "links") if faketime else None
        await _run("links", rows, links, tmp / "links", env=env)
        await _run(
            "restarts",
            rows,
            [
                _with(scenarios.disk_full, times=1 if quick else 2, seconds=3.0 if quick else 10.0),
                _with(scenarios.daemon_sigkill, times=1 if quick else 2),
            ],
            tmp / "restarts",
            tmpfs=True,
        )
    finally:
        ok = all(
            r.safe and (r.recovered or "restarted" in r.note) and r.recover_s < 60 for r in rows
        )
        if ok:
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            print(f"the rigs' logs (daemon, sim, recorder) are kept in {tmp}")
    print()
    scenarios.print_table(rows)
    print("every fault: boat safe, daemon recovered" if ok else "FAULTS NOT HANDLED")
    return 0 if ok else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the short form of tests/faults/")
    logging.basicConfig(level=logging.WARNING)
    # The subscriber's own complaints when the broker is killed under it, on purpose.
    logging.getLogger("mqtt").setLevel(logging.CRITICAL)
    sys.exit(asyncio.run(main(parser.parse_args().quick)))

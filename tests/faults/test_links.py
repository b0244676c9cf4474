"""Broker, MAVLink and CPU faults, a command flood and a clock step on one flown mission.

The daemon runs under libfaketime (wall clock faked from a file, monotonic time real), so
that its wall clock can be stepped at the end; the other faults do not care. Without
libfaketime (apt package libfaketime; CI installs it) the clock step alone is left out.
"""

from __future__ import annotations

from pathlib import Path

from tests.faults import scenarios
from tests.faults.rig import rig

FAKETIME = scenarios.FAKETIME_LIB.exists()


async def test_link_cpu_flood_and_clock_faults_leave_the_boat_safe(tmp_path: Path) -> None:
    env = scenarios.faketime_env(tmp_path) if FAKETIME else {}
    async with rig(tmp_path, seed=12, env=env) as r:
        rows = [
            await scenarios.broker_outage(r, times=1, outage_s=2.0),
            await scenarios.mavlink_cut(r, times=1, cut_s=3.0),
            await scenarios.sigstop(r, times=1, seconds=2.0),
            await scenarios.command_flood(r, rate=1000.0, seconds=3.0),
        ]
        if FAKETIME:
            rows.append(await scenarios.clock_step(r))
        scenarios.print_table(rows)
        for row in rows:
            assert row.safe, row
            assert row.recovered, row
        broker, cut, stop, flood = rows[:4]
        # A loop that waited for MQTT, the autopilot or the wall clock would lose every tick
        # of the outage (20, 30, 80); a loaded machine may cost a few (a late tick is fine).
        assert broker.lost < 10, broker
        assert cut.lost < 15, cut
        assert stop.lost >= 15, stop  # the measure itself: a stopped daemon logs nothing
        # The abort goes out halfway through the 3 s flood and must act before the flood
        # ends: not queued behind it (tests/daemon/test_flood.py holds the order itself; a
        # loaded machine took 1.12 s here against the old 1.0 s bound, old code and new).
        assert flood.recover_s < 1.5, flood
        if FAKETIME:
            clock = rows[4]
            assert clock.lost < 10, clock
            assert "+3600 s: telemetry t - now = +3600 s" in clock.note, clock  # faked
        safe, why = await r.end_safe()
        assert safe, why

"""The recorder's disk full, then the daemon SIGKILLed and restarted, on one flown mission."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.faults import scenarios
from tests.faults.rig import rig


async def test_a_full_disk_and_a_sigkill_leave_the_boat_safe_and_the_mission_resumable(
    tmp_path: Path,
) -> None:
    async with rig(tmp_path, seed=13, start=False) as r:
        try:
            async with scenarios.small_tmpfs(r.logs):
                await r.start_daemon()
                full = await scenarios.disk_full(r, times=1, seconds=3.0)
                killed = await scenarios.daemon_sigkill(r, times=1)
                scenarios.print_table([full, killed])
                safe, why = await r.end_safe()
                await r.stop_daemon()
        except scenarios.TmpfsUnavailableError as exc:
            pytest.skip(f"no tmpfs for the full disk: {exc}")
        assert full.safe, full
        assert full.recovered, full
        assert full.recover_s < 3.0, full  # the next flush after space came back
        # The samples of the full seconds were kept in memory and written once space came back.
        assert full.lost == 0, full
        assert killed.safe, killed
        assert "1/1 resumed" in killed.note, killed
        assert safe, why

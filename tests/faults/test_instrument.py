"""An instrument unplugged and replugged, and one sending garbage, on a flown mission."""

from __future__ import annotations

from pathlib import Path

from tests.faults import scenarios
from tests.faults.rig import rig


async def test_an_unplugged_instrument_comes_back_and_garbage_is_counted(tmp_path: Path) -> None:
    async with rig(tmp_path, seed=11) as r:
        unplug = await scenarios.serial_unplug(r, times=1, outage_s=2.0)
        print(unplug)
        assert unplug.safe, unplug
        assert unplug.recover_s < 5.0, unplug  # reconnect_max_s is 1 s
        assert unplug.lost < 10, unplug  # the loop ticked on, in `off` (40 if it waited)
        junk = await scenarios.garbage(r, times=1, seconds=3.0)
        print(junk)
        assert junk.safe, junk
        assert junk.recovered, junk  # the drops reached the telemetry's counters
        assert junk.lost < 10, junk  # 30 if the reader held the loop
        safe, why = await r.end_safe()
        assert safe, why

"""Fixtures: a real mosquitto per test (tests/daemon/broker.py)."""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from tests.daemon.broker import Broker, running_broker


@pytest.fixture
async def broker(tmp_path: Path) -> AsyncIterator[Broker]:
    """An anonymous mosquitto on a free loopback port."""
    async with running_broker(tmp_path) as b:
        yield b


@pytest.fixture(autouse=True)
def _check_movers(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every fleet test checks the tick's movers, made once a tick, against the model."""
    from companiond.fleet.supervisor import Supervisor

    monkeypatch.setattr(Supervisor, "check_movers", True)

"""docs/failsafe.md against the code: every default it quotes is the config's, and its table
says how each rule clears as the policy does (issue 28, point 10)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from companiond.config import Settings
from companiond.control.failsafe import RULES

DOC = Path(__file__).resolve().parent.parent / "docs" / "failsafe.md"
# "`key` (1.5 s)", "`vehicle.heartbeat_timeout_s` (3 s)", "`battery_reserve` (0.15; 0: off)"
QUOTED = re.compile(r"`(?:([a-z]\w*)\.)?([a-z]\w*)` \((\d+(?:\.\d+)?)[ ;)/a-z%]")
# "`fence_action` = **hold**"
ACTION = re.compile(r"`(\w+_action)` = \*\*(\w+)\*\*")


def _default(section: str, key: str) -> Any:
    s = Settings()
    part = getattr(s, section, None)
    if part is None or key not in type(part).model_fields:
        raise AssertionError(f"docs/failsafe.md quotes `{section}.{key}`, which is no setting")
    return getattr(part, key)


def _quotes() -> list[tuple[str, str, float]]:
    text = DOC.read_text(encoding="utf-8")
    return [(sec or "failsafe", key, float(v)) for sec, key, v in QUOTED.findall(text)]


def test_the_doc_quotes_defaults() -> None:
    quotes = _quotes()
    keys = {k for _, k, _ in quotes}
    # The ones that drifted once (0.6 s against 0.5 s, 1.5 m/s against 1.0 m/s) are quoted.
    assert {"watchdog_margin_s", "station_keep_max_speed_m_s", "max_position_age_s"} <= keys


@pytest.mark.parametrize(("section", "key", "value"), _quotes())
def test_every_default_the_doc_quotes_is_the_configs(section: str, key: str, value: float) -> None:
    # Fails on e5a0e61: the watchdog margin (0.6 s) and the station-keeping top speed (1.5).
    assert float(_default(section, key)) == pytest.approx(value)


def test_every_default_action_the_doc_names_is_the_configs() -> None:
    found = ACTION.findall(DOC.read_text(encoding="utf-8"))
    assert len(found) >= 4
    for key, action in found:
        assert _default("failsafe", key) == action, key


def test_the_table_says_how_each_rule_clears() -> None:
    rows = {}
    for line in DOC.read_text(encoding="utf-8").splitlines():
        m = re.match(r"\| `(\w+)` \|.*\| ([^|]+) \|$", line)
        if m:
            rows[m.group(1)] = m.group(2).strip()
    for rule in RULES:
        assert rule.name in rows, f"{rule.name} is not in the table"
        assert rows[rule.name].endswith(rule.clears), (rule.name, rows[rule.name], rule.clears)

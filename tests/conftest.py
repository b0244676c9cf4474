"""Suite-wide checks: every recorder log a test leaves behind is audited for unsafe setpoints."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path

import pytest

from companiond.analysis.evaluate import audit_setpoints

_totals = {"logs": 0, "setpoints": 0, "unsafe": 0}


def _recorder_dirs(root: Path) -> list[Path]:
    dirs = set()
    for path in root.rglob("*-000.jsonl"):
        # Regular files only: a test may make a log part a device (/dev/full: endless zeros).
        if path.is_symlink() or not path.is_file():
            continue
        with path.open("rb") as f:
            first = f.readline(65536)
        try:
            head = json.loads(first)
        except ValueError:
            continue
        # The daemon's own logs (Flight's header names its safety limits), not a test's
        # hand-made records.
        if isinstance(head, dict) and head.get("type") == "header" and "max_position_age_s" in head:
            dirs.add(path.parent)
    return sorted(dirs)


@pytest.fixture(autouse=True)
def _audit_setpoints(request: pytest.FixtureRequest) -> Iterator[None]:
    """After a test that used `tmp_path`, no logged setpoint may be stale, non-finite or
    outside its fence (docs/failsafe.md); a test that made one fails here."""
    yield
    tmp = request.node.funcargs.get("tmp_path") if hasattr(request.node, "funcargs") else None
    if not isinstance(tmp, Path) or not tmp.exists():
        return
    for d in _recorder_dirs(tmp):
        audit = audit_setpoints([d])
        _totals["logs"] += audit.logs
        _totals["setpoints"] += audit.setpoints
        _totals["unsafe"] += len(audit.problems)
        assert not audit.problems, f"unsafe setpoints in {d}: " + "; ".join(audit.problems[:5])


@pytest.fixture(autouse=True)
def _drop_test_log_handlers() -> Iterator[None]:
    """A CLI test's `logging.basicConfig(force=True)` binds the root logger to that test's
    captured stderr, which pytest closes after it: later tests then print "Logging error"."""
    root = logging.getLogger()
    before = set(root.handlers)
    level = root.level
    yield
    for h in list(root.handlers):
        if h not in before and type(h) is logging.StreamHandler:
            root.removeHandler(h)
    root.setLevel(level)


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """One line with what the setpoint audit covered."""
    terminalreporter.write_line(
        f"setpoint audit: {_totals['setpoints']} setpoints in {_totals['logs']} recorder log "
        f"file(s); {_totals['unsafe']} stale, non-finite or outside the fence"
    )

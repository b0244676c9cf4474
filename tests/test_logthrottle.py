"""The repeat filter: a few of each warning through, the rest counted and then said."""

from __future__ import annotations

import io
import logging

from companiond.cli import setup_logging
from companiond.logthrottle import RepeatFilter


def _record(msg: str, level: int = logging.ERROR, *args: object) -> logging.LogRecord:
    return logging.LogRecord("companiond.x", level, __file__, 1, msg, args, None)


def test_twenty_errors_a_second_become_five_per_window_and_a_count() -> None:
    now = [0.0]
    f = RepeatFilter(burst=5, window_s=10.0, clock=lambda: now[0])
    passed = []
    for i in range(200):  # 20 a second for 10 s, as during a link loss
        now[0] = i * 0.05
        r = _record("link lost: %s", logging.ERROR, f"try {i}")
        if f.filter(r):
            passed.append(r)
    assert len(passed) == 5
    now[0] = 10.0
    r = _record("link lost: %s", logging.ERROR, "again")
    assert f.filter(r)
    assert r.getMessage() == "link lost: again [195 more like this in the last 10 s]"


def test_other_templates_and_info_lines_are_not_held() -> None:
    f = RepeatFilter(burst=1, window_s=10.0, clock=lambda: 0.0)
    assert f.filter(_record("a"))
    assert not f.filter(_record("a"))
    assert f.filter(_record("b"))
    assert all(f.filter(_record("a", logging.INFO)) for _ in range(10))


def test_setup_logging_installs_the_filter() -> None:
    setup_logging(0)
    try:
        handlers = logging.getLogger().handlers
        assert any(isinstance(x, RepeatFilter) for h in handlers for x in h.filters)
        stream = io.StringIO()
        handlers[0].setStream(stream)  # type: ignore[attr-defined]
        for _ in range(50):
            logging.getLogger("companiond.t").error("the same error")
        assert stream.getvalue().count("the same error") == 5
    finally:
        logging.basicConfig(force=True)

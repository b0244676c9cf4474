"""Run a Python program with its asyncio event loop's CPU time accounted by part.

    python bench/loop_parts.py OUT.json -m companiond run --config FILE

Every callback the event loop runs (a task step, a reader, a timer, a call from another
thread) is timed with the thread's CPU clock and charged to a part: the task's name (or its
coroutine's name when the task has none) or the callback's qualified name. What the loop's
thread spends outside callbacks (epoll, timers, scheduling) is charged to "event loop". On
SIGUSR1 the cumulative figures go to OUT.json, so a caller can take the difference between
two moments (`bench/daemon.py --parts` does). Costs about 1 µs per callback.

`LOOP_PARTS_FUNCS="companiond.boat.daemon:FlightAdapter.telemetry,..."` also times those
functions (inclusive CPU, on whatever thread calls them), as parts named `fn ...`.
"""

from __future__ import annotations

import asyncio
import functools
import importlib
import json
import os
import re
import runpy
import signal
import sys
import time
from collections import defaultdict
from pathlib import Path
from types import FrameType
from typing import Any

_cpu: defaultdict[str, float] = defaultdict(float)
_calls: defaultdict[str, int] = defaultdict(int)
_NUMBERED = re.compile(r"-\d+$")


def part_of(callback: Any) -> str:
    """The part a loop callback belongs to."""
    owner = getattr(callback, "__self__", None)
    if isinstance(owner, asyncio.Task):
        name = owner.get_name()
        if name.startswith("Task-"):
            coro = owner.get_coro()
            return f"task {getattr(coro, '__qualname__', type(coro).__name__)}"
        return f"task {_NUMBERED.sub('', name)}"
    inner = getattr(callback, "func", callback)  # functools.partial
    return str(getattr(inner, "__qualname__", type(inner).__name__))


def _install() -> None:
    original = asyncio.events.Handle._run
    clock = time.thread_time

    def timed(self: asyncio.Handle) -> None:
        key = part_of(self._callback)  # type: ignore[attr-defined]  # (a run may clear it)
        t0 = clock()
        try:
            original(self)
        finally:
            _cpu[key] += clock() - t0
            _calls[key] += 1

    asyncio.events.Handle._run = timed  # type: ignore[method-assign]


def _time_functions(spec: str) -> None:
    """Wrap each `module:Qualified.name` in `spec` (comma-separated) with a CPU timer."""
    clock = time.thread_time
    for item in filter(None, (x.strip() for x in spec.split(","))):
        module_name, _, qualname = item.partition(":")
        owner: Any = importlib.import_module(module_name)
        *path, attr = qualname.split(".")
        for part in path:
            owner = getattr(owner, part)
        fn = getattr(owner, attr)
        key = f"fn {qualname}"

        def timed(*args: Any, _fn: Any = fn, _key: str = key, **kwargs: Any) -> Any:
            t0 = clock()
            try:
                return _fn(*args, **kwargs)
            finally:
                _cpu[_key] += clock() - t0
                _calls[_key] += 1

        setattr(owner, attr, functools.wraps(fn)(timed))


def _dump(out: Path) -> None:
    total = time.thread_time()  # the loop runs in the main thread
    data = {
        "main_thread_cpu_s": total,
        "wall_s": time.monotonic(),
        "parts": {k: [_cpu[k], _calls[k]] for k in _cpu},
    }
    out.write_text(json.dumps(data))


def main() -> None:
    """Install the accounting, then run the program given after OUT.json like `python`."""
    out = Path(sys.argv[1])
    argv = sys.argv[2:]

    def on_usr1(_sig: int, _frame: FrameType | None) -> None:
        _dump(out)

    signal.signal(signal.SIGUSR1, on_usr1)
    _install()
    if argv[:1] == ["-m"]:
        sys.path[0] = os.getcwd()  # as `python -m` has it: the module from the working dir
    if os.environ.get("LOOP_PARTS_FUNCS"):
        _time_functions(os.environ["LOOP_PARTS_FUNCS"])
    if argv[:1] == ["-m"]:
        sys.argv = [argv[1], *argv[2:]]
        runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
    else:
        sys.argv = argv
        runpy.run_path(argv[0], run_name="__main__")


if __name__ == "__main__":
    main()

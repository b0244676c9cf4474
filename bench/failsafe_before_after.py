"""bench/failsafe.py's rows on two checkouts, interleaved, and the before/after table.

    .venv/bin/python bench/failsafe_before_after.py --old /path/to/old/worktree \
        [--new .] [--repeat 3] [--only NAME ...]

Each checkout needs its own .venv (`make venv`). Every run is one fault in a fresh simulated
boat, in that checkout's own interpreter and code; the two checkouts take turns run by run
(and which goes first alternates), so both see the same machine load. A row the old checkout
does not have is run there only if it can be built from the old bench (the 300 ms fsync row:
the same slow store put on the old Flight); otherwise it shows "—". An old bench without
`JITTER_S` gets the same random phase of the sim's heartbeat as today's. Medians of
--repeat runs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

# Runs inside a checkout's own interpreter: one fault, one seed, prints {"action", "safe"}.
CHILD = r"""
import asyncio, json, sys, time
sys.path.insert(0, "bench")
import failsafe as b
name, seed = sys.argv[1], int(sys.argv[2])
if not hasattr(b, "JITTER_S"):  # an older bench: the same random phase as today's
    import random, types
    real = b.asyncio
    def sleep(delay, *a):
        if delay == 3.0:
            delay += random.Random(seed).uniform(0.0, 0.5)
        return real.sleep(delay, *a)
    names = [k for k in dir(real) if not k.startswith("__")]
    b.asyncio = types.SimpleNamespace(**{k: getattr(real, k) for k in names})
    b.asyncio.sleep = sleep
found = [f for f in b.FAULTS if f.name == name]
if found:
    fault = found[0]
elif name == "GPS frozen, 300 ms fsync":
    class SlowStoreFlight(b.Flight):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            save = self.store.save
            def slow(record):
                time.sleep(0.3)
                save(record)
            self.store.save = slow
    b.Flight = SlowStoreFlight
    fault = b.Fault(name, lambda s, f: s.freeze_gps(True), "hold", {})
else:
    print(json.dumps(None))
    sys.exit(0)
action, safe = asyncio.run(b._run(fault, seed))
print(json.dumps({"action": action, "safe": safe}))
"""

NAMES = (
    "import sys, json; sys.path.insert(0, 'bench'); import failsafe as b; "
    "print(json.dumps([f.name for f in b.FAULTS]))"
)


def _python(tree: Path) -> str:
    return str(tree / ".venv" / "bin" / "python")


def _names(tree: Path) -> list[str]:
    out = subprocess.run(
        [_python(tree), "-c", NAMES], cwd=tree, capture_output=True, text=True, check=True
    )
    names: list[str] = json.loads(out.stdout)
    return names


def _one(tree: Path, name: str, seed: int) -> dict[str, float | None] | None:
    out = subprocess.run(
        [_python(tree), "-c", CHILD, name, str(seed)],
        cwd=tree,
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    lines = out.stdout.strip().splitlines()
    if out.returncode != 0 or not lines:
        print(f"    ({tree.name}: {name} failed: {out.stderr.strip()[-300:]})", flush=True)
        return None
    result: dict[str, float | None] | None = json.loads(lines[-1])
    return result


def _median(values: list[float | None]) -> float | None:
    got = [v for v in values if v is not None]
    return statistics.median(got) if got else None


def _fmt(v: float | None) -> str:
    return "  —  " if v is None else f"{v:5.2f}"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--old", type=Path, required=True, help="the 'before' checkout")
    ap.add_argument("--new", type=Path, default=Path("."), help="the 'after' checkout")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--only", nargs="*", help="rows whose name contains one of these words")
    args = ap.parse_args(argv)
    old, new = args.old.resolve(), args.new.resolve()
    every = _names(new)
    names = [n for n in every if not args.only or any(w in n for w in args.only)]
    runs: dict[tuple[str, str], list[dict[str, float | None] | None]] = {}
    for name in names:
        i = every.index(name)  # the seed bench/failsafe.py gives the row
        for k in range(args.repeat):
            seed = 100 + 10 * i + k
            order = [("old", old), ("new", new)] if k % 2 == 0 else [("new", new), ("old", old)]
            for label, tree in order:
                r = _one(tree, name, seed)
                runs.setdefault((name, label), []).append(r)
                shown = (
                    "not in this checkout"
                    if r is None
                    else (f"action {_fmt(r['action'])} s, safe {_fmt(r['safe'])} s")
                )
                print(f"  {label} {name} (seed {seed}): {shown}", flush=True)
    print()
    print(f"medians of {args.repeat}; old = {old}, new = {new}")
    head = f"{'fault':<34} {'action old':>10} {'new':>6} {'safe old':>9} {'new':>6} {'new/old':>8}"
    print(head)
    for name in names:
        cols = []
        for label in ("old", "new"):
            rs = [r for r in runs.get((name, label), []) if r is not None]
            cols.append((_median([r["action"] for r in rs]), _median([r["safe"] for r in rs])))
        (a_old, s_old), (a_new, s_new) = cols
        ratio = "" if s_old is None or s_new is None or not s_old else f"{s_new / s_old:7.2f}×"
        print(
            f"{name:<34} {_fmt(a_old):>10} {_fmt(a_new):>6} {_fmt(s_old):>9} {_fmt(s_new):>6}"
            f" {ratio:>8}"
        )
    print("(action: the policy's event; safe: HOLD or RTL on the sim's truth, station kept, or")
    print(" the daemon's last setpoint for a pilot; seconds from the fault)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""What the state costs on its way out, per telemetry tick, against another commit's way.

    python bench/state_out.py --against REV [--quick]

The flight snapshot (`boat/snapshot.py`), the telemetry message and the retained state built
from it (`boat/daemon.py`), from the filled-in snapshot of tests/daemon/test_payloads.py; µs of
CPU per call, hot, best of a few repeats. REV's `companiond/` and `tests/` are unpacked into a
temporary directory and timed there in a child, in this same run: the ratio is old/now. REV
must have tests/daemon/test_payloads.py (it builds the snapshot either way), e.g. the commit
that added it, before the typed shape: `git log --format=%h --diff-filter=A --
tests/daemon/test_payloads.py`. A tick is
one snapshot and one telemetry message (5 Hz), plus a fifth of a state (its 1 Hz poll).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def us_per_call(fn: Callable[[], object], n: int, repeats: int = 7) -> float:
    """Best µs of CPU per call over a few repeats (the least disturbed by the machine)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.thread_time()
        for _ in range(n):
            fn()
        best = min(best, time.thread_time() - t0)
    return best / n * 1e6


def measure(n: int) -> dict[str, float]:
    """The three parts in this interpreter's tree (the first on sys.path)."""
    from tests.daemon.test_payloads import _adapter, snapshot

    adapter = _adapter()
    out = {
        "snapshot": us_per_call(snapshot, n),
        "telemetry": us_per_call(adapter.telemetry, n),
        "state": us_per_call(adapter.state, n // 2),
    }
    out["tick"] = out["snapshot"] + out["telemetry"] + out["state"] / 5
    return out


def main() -> None:
    """Print the table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--against", help="the commit to compare with")
    ap.add_argument("--quick", action="store_true", help="fewer calls")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    n = 1000 if args.quick else 5000
    if args.child:
        import companiond

        # The other commit's tree, not this one's editable install, is what gets timed.
        assert Path(companiond.__file__).is_relative_to(sys.path[0]), companiond.__file__
        print(json.dumps(measure(n)))
        return
    sys.path.insert(0, str(REPO))
    now = measure(n)
    old: dict[str, float] | None = None
    if args.against:
        with tempfile.TemporaryDirectory(prefix="companiond-state-out-") as tmp:
            archive = subprocess.run(
                ["git", "-C", str(REPO), "archive", args.against, "companiond", "tests"],
                check=True,
                capture_output=True,
            ).stdout
            subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
            child = [sys.executable, str(Path(__file__).resolve()), "--child"]
            code = f"import sys, runpy; sys.path.insert(0, {tmp!r})"
            code += f"; sys.argv = {child[1:]!r} + sys.argv[1:]"
            code += "; runpy.run_path(sys.argv[0], run_name='__main__')"
            flags = ["--quick"] if args.quick else []

            def theirs() -> dict[str, float]:
                res = subprocess.run(
                    [sys.executable, "-c", code, *flags], check=True, capture_output=True, text=True
                )
                out: dict[str, float] = json.loads(res.stdout.strip().splitlines()[-1])
                return out

            # Each side twice, in turns, the best of each: neither is favoured by going first
            # (cold caches) or by a burst of the machine's other load.
            old = theirs()
            again, old2 = measure(n), theirs()
            now = {k: min(v, again[k]) for k, v in now.items()}
            old = {k: min(v, old2[k]) for k, v in old.items()}
    print(f"{'part':12}{'µs now':>10}{'µs old':>10}{'old/now':>10}")
    for part, us in now.items():
        was = None if old is None else old[part]
        ratio = "" if was is None else f"{was / us:9.2f}x"
        print(f"{part:12}{us:10.1f}{'' if was is None else f'{was:10.1f}':>10}{ratio:>10}")


if __name__ == "__main__":
    main()

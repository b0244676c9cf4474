"""The ground truth of a fleet flight, kept: every boat's truth track, what the supervisor saw
and decided, the pieces and re-plans; and the closest approach, with what led to it.

The flight's record is written whether it passes or not (`FlightLog.write`), so a close
pass can be explained after the run: `python -m tests.fleet.flightlog FILE` prints the
closest approach and the supervisor's view and decisions around it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import sys
import time
from collections.abc import AsyncIterator, Iterable
from pathlib import Path
from typing import Any

from companiond import geo
from companiond.fleet import separation
from companiond.fleet.supervisor import Supervisor

BIN_S = 0.2  # truth records are paired in bins this wide (the sim logs at 10 Hz)


def _bins(
    records: Iterable[dict[str, Any]], origin: geo.Origin, modes: set[str] | None
) -> dict[int, tuple[float, float, str]]:
    out: dict[int, tuple[float, float, str]] = {}
    for r in records:
        if modes is not None and r.get("mode") not in modes:
            continue
        n, e = origin.to_ned(r["lat"], r["lon"])
        out[round(r["t"] / BIN_S)] = (n, e, str(r.get("mode")))
    return out


def closest_approach(
    truth: dict[str, list[dict[str, Any]]],
    origin: geo.Origin,
    *,
    modes: set[str] | None = None,
    since: float = -math.inf,
) -> dict[str, Any]:
    """The least distance between two boats at the same time, and where and when.

    `modes`: only records in these flight modes (None: every record, the boats as they
    are in the water whatever their mode); `since`: only records from this Unix time.
    """
    by = {
        b: _bins((r for r in recs if r["t"] >= since), origin, modes) for b, recs in truth.items()
    }
    best: dict[str, Any] = {"gap_m": math.inf}
    ids = sorted(by)
    for i, a in enumerate(ids):
        for b in ids[i + 1 :]:
            for k in by[a].keys() & by[b].keys():
                pa, pb = by[a][k], by[b][k]
                d = math.dist(pa[:2], pb[:2])
                if d < best["gap_m"]:
                    best = {
                        "gap_m": d,
                        "t": k * BIN_S,
                        "pair": [a, b],
                        "pos": {a: [round(v, 1) for v in pa[:2]], b: [round(v, 1) for v in pb[:2]]},
                        "mode": {a: pa[2], b: pb[2]},
                    }
    return best


def within(
    truth: dict[str, list[dict[str, Any]]],
    origin: geo.Origin,
    limit_m: float,
    *,
    since: float = -math.inf,
) -> list[dict[str, Any]]:
    """Every time two boats were nearer than `limit_m` (truth, any mode, `BIN_S` bins): when,
    which pair, how far, each one's flight mode and position."""
    by = {b: _bins((r for r in recs if r["t"] >= since), origin, None) for b, recs in truth.items()}
    out: list[dict[str, Any]] = []
    ids = sorted(by)
    for i, a in enumerate(ids):
        for b in ids[i + 1 :]:
            for k in sorted(by[a].keys() & by[b].keys()):
                pa, pb = by[a][k], by[b][k]
                d = math.dist(pa[:2], pb[:2])
                if d < limit_m:
                    out.append(
                        {"t": k * BIN_S, "pair": [a, b], "gap_m": d,
                         "pos": {a: pa[:2], b: pb[:2]}, "mode": {a: pa[2], b: pb[2]}}
                    )  # fmt: skip
    return out


class FlightLog:
    """Samples the supervisor's view and decisions while a flight runs; writes it all."""

    def __init__(self, sup: Supervisor, path: Path, period_s: float = 0.5) -> None:
        self.sup = sup
        self.path = path
        self.period_s = period_s
        self.ticks: list[dict[str, Any]] = []
        self.initial: dict[str, Any] = sup.a.as_dict()

    def sample(self) -> None:
        """One snapshot: each boat as the supervisor knows it and the rule's decision now."""
        sup = self.sup
        now_mono = time.monotonic()
        movers = sup._movers()  # the test reads what the rule is given
        sep = sup.cfg.min_separation_m
        dec = separation.decide(movers, sep) if sep > 0 else None
        boats: dict[str, Any] = {}
        for bid, boat in sup.a.boats.items():
            lv = sup.live[bid]
            piece = boat.current
            mission = (lv.state or {}).get("mission") or {}
            boats[bid] = {
                "status": boat.status,
                "pos": [round(lv.pos[0], 1), round(lv.pos[1], 1)] if lv.pos else None,
                "sog": round(lv.sog, 2),
                "tel_age_s": None if lv.tel_mono is None else round(now_mono - lv.tel_mono, 2),
                "piece": piece.id if piece else None,
                "piece_state": piece.state if piece else None,
                "leg": piece.leg if piece else None,
                "mission": {k: mission.get(k) for k in ("command_id", "state", "leg")},
                "waiting_for": boat.waiting_for,
                "start_held_for": lv.start_held_for,
                "park_id": lv.park_id,
                "failsafe": lv.failsafe,
            }
        self.ticks.append(
            {
                "t": round(time.time(), 2),
                "boats": boats,
                "movers": [
                    {
                        "id": m.id,
                        "moving": m.moving,
                        "yielding": m.yielding,
                        "left_m": round(m.left_m, 1),
                        "path": [[round(p[0], 1), round(p[1], 1)] for p in m.path[:4]],
                    }
                    for m in movers
                ],
                "decision": None
                if dec is None
                else {
                    "wait": dec.wait,
                    "closest_m": {f"{a}-{b}": round(v, 1) for (a, b), v in dec.closest_m.items()},
                },
            }
        )

    @contextlib.asynccontextmanager
    async def running(self) -> AsyncIterator[FlightLog]:
        """Sample every `period_s` while the body runs."""

        async def loop() -> None:
            while True:
                with contextlib.suppress(Exception):
                    self.sample()
                await asyncio.sleep(self.period_s)

        task = asyncio.create_task(loop())
        try:
            yield self
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    def write(self, truth: dict[str, list[dict[str, Any]]], extra: dict[str, Any]) -> Path:
        """Everything, as one JSON file: truth, ticks, events, the assignment before/after."""
        doc = {
            **extra,
            "origin": list(self.sup.a.origin),
            "min_separation_m": self.sup.cfg.min_separation_m,
            "assignment_start": self.initial,
            "assignment_end": self.sup.a.as_dict(),
            "events": self.sup.events,
            "ticks": self.ticks,
            "truth": {
                b: [
                    {k: r.get(k) for k in ("t", "lat", "lon", "heading", "u", "mode", "armed")}
                    for r in recs
                ]
                for b, recs in truth.items()
            },
        }
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text(json.dumps(doc), encoding="utf-8")
        return self.path


def explain(doc: dict[str, Any], window_s: float = 10.0) -> str:
    """The closest approach of a written flight, and the supervisor around it, for a person."""
    origin = geo.Origin(*doc["origin"])
    truth = doc["truth"]
    lines = []
    for label, modes in (("OFFBOARD", {"OFFBOARD"}), ("any mode", None)):
        c = closest_approach(truth, origin, modes=modes, since=doc.get("since", -math.inf))
        lines.append(f"closest ({label}): {json.dumps(c)}")
    c = closest_approach(truth, origin, modes={"OFFBOARD"}, since=doc.get("since", -math.inf))
    if not math.isfinite(c["gap_m"]):
        return "\n".join(lines)
    t0 = c["t"]
    lines.append("events around it:")
    lines += [
        f"  {ev['t'] - t0:+7.1f} s  {ev['kind']:<10} {ev['text']}"
        for ev in doc["events"]
        if abs(ev["t"] - t0) <= 3 * window_s
    ]
    lines.append("supervisor ticks around it (every second):")
    last = -math.inf
    for tick in doc["ticks"]:
        if abs(tick["t"] - t0) <= window_s and tick["t"] - last >= 0.95:
            last = tick["t"]
            lines.append(f"  {tick['t'] - t0:+6.1f} s  decision {tick['decision']}")
            for bid, b in tick["boats"].items():
                lines.append(f"      {bid}: {json.dumps(b)}")
            lines += [f"      mover {json.dumps(m)}" for m in tick["movers"]]
    lines.append("truth of the pair around it (every 1 s):")
    for bid in c["pair"]:
        for r in truth[bid]:
            if abs(r["t"] - t0) <= window_s and round(r["t"] * 10) % 10 == 0:
                n, e = origin.to_ned(r["lat"], r["lon"])
                lines.append(
                    f"  {bid} {r['t'] - t0:+6.1f} s  ({n:6.1f}, {e:6.1f}) hdg {r['heading']:5.1f}"
                    f" u {r['u']:.2f} {r['mode']}"
                )
    return "\n".join(lines)


if __name__ == "__main__":
    print(explain(json.loads(Path(sys.argv[1]).read_text(encoding="utf-8"))))

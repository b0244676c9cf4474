"""The demo's live display: one block redrawn in place, or plain lines when not a terminal."""

from __future__ import annotations

import asyncio
import json
import math
import os
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from companiond import geo
from companiond.analysis.report import survey_legs, survey_track

if TYPE_CHECKING:
    from companiond.analysis.demo import Boat

TTY_PERIOD_S = 1.0
LINE_PERIOD_S = 5.0
BAR = 24


@dataclass
class Progress:
    """How far one boat got, from its truth log."""

    done: float = 0.0  # share of the plan's length
    leg: int | None = None
    xte_m: float | None = None
    wind: tuple[float, float] | None = None  # speed m/s, from °
    current: tuple[float, float] | None = None  # speed m/s, to °
    points: list[tuple[float, float, float]] = field(default_factory=list)
    offset: int = 0


def read_new_rows(path: Any, progress: Progress) -> list[dict[str, Any]]:
    """The complete truth lines written since the last call."""
    try:
        with open(path, "rb") as f:
            f.seek(progress.offset)
            chunk = f.read()
    except OSError:
        return []
    end = chunk.rfind(b"\n") + 1
    progress.offset += end
    rows = []
    for line in chunk[:end].splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


class Display:
    """Per boat: a progress bar with leg, percent and time left, cross-track error, weather."""

    def __init__(
        self,
        waypoints: list[tuple[float, float]],
        origin: tuple[float, float],
        boats: list[Boat],
        speed_m_s: float,
        stream: TextIO,
    ) -> None:
        self.o = geo.Origin(*origin)
        self.legs = survey_legs(waypoints, self.o)
        lengths = [math.dist(a, b) for a, b in self.legs]
        self.before = [sum(lengths[:i]) for i in range(len(lengths))]
        self.total = sum(lengths)
        self.boats = boats
        self.speed = speed_m_s
        self.stream = stream
        self.tty = stream.isatty()
        self.progress = [Progress() for _ in boats]
        self._drawn = 0
        self.t0 = time.monotonic()

    def update(self) -> None:
        """Read what each sim wrote since the last update."""
        for boat, p in zip(self.boats, self.progress, strict=True):
            if boat.truth_path is None:
                continue
            rows = read_new_rows(boat.truth_path, p)
            if not rows:
                continue
            last = rows[-1]
            p.wind = (
                math.hypot(last["wind_n"], last["wind_e"]),
                geo.wind_from_deg(last["wind_n"], last["wind_e"]),
            )
            p.current = (
                math.hypot(last["current_n"], last["current_e"]),
                geo.current_to_deg(last["current_n"], last["current_e"]),
            )
            if boat.started_t is None:
                continue
            n, e = self.o.to_ned_many(
                np.array([r["lat"] for r in rows]), np.array([r["lon"] for r in rows])
            )
            p.points += [
                (float(r["t"]), float(a), float(b))
                for r, a, b in zip(rows, n, e, strict=True)
                if r["t"] >= boat.started_t and r.get("mode") in ("MISSION", "OFFBOARD")
            ]
            track = survey_track(self.legs, (0.0, 0.0), p.points)
            if len(track):
                leg = track.leg[-1]
                a, b = self.legs[leg]
                p.xte_m, along = geo.cross_track(a, b, (track.n[-1], track.e[-1]))
                p.leg = leg
                p.done = min(1.0, (self.before[leg] + max(0.0, along)) / self.total)
            if boat.state == "done":
                p.done = 1.0

    def lines(self) -> list[str]:
        """The block of text, one line per boat."""
        out = []
        for boat, p in zip(self.boats, self.progress, strict=True):
            filled = round(BAR * p.done)
            left = (1 - p.done) * self.total / self.speed
            leg = "-" if p.leg is None else f"{p.leg + 1}/{len(self.legs)}"
            xte = "  -  " if p.xte_m is None else f"{p.xte_m:+.2f}"
            wind = "-" if p.wind is None else f"{p.wind[0]:.1f} m/s from {p.wind[1]:03.0f}°"
            cur = "-" if p.current is None else f"{p.current[0]:.2f} m/s to {p.current[1]:03.0f}°"
            out.append(
                f"{boat.name:>16} [{'#' * filled}{'.' * (BAR - filled)}] {100 * p.done:5.1f}%  "
                f"leg {leg:>5}  left {left:4.0f} s  xte {xte} m  wind {wind}  current {cur}  "
                f"({boat.state})"
            )
        return out

    def draw(self) -> None:
        """Redraw in place on a terminal; print the lines otherwise."""
        try:
            self._write(self.lines())
        except OSError:  # the terminal or pipe went away: the flight goes on regardless
            self.stream = open(os.devnull, "w")  # noqa: SIM115 (kept for the demo's life)
            self.tty = False

    def _write(self, text: list[str]) -> None:
        if self.tty:
            if self._drawn:
                self.stream.write(f"\x1b[{self._drawn}F")
            self.stream.write("".join(f"\x1b[2K{line}\n" for line in text))
            self._drawn = len(text)
        else:
            self.stream.write("".join(f"{line}\n" for line in text))
        self.stream.flush()

    async def run(self) -> None:
        """Update and draw until cancelled."""
        period = TTY_PERIOD_S if self.tty else LINE_PERIOD_S
        while True:
            self.update()
            self.draw()
            await asyncio.sleep(period)

    def final(self) -> None:
        """The last state, once."""
        self.update()
        self.draw()

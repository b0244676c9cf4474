"""Predictive mode: the drift the boat will meet between now and the carrot, from a force map.

Reactive mode corrects for the force the boat felt over the last few seconds (the live
estimate is an exponential average with time constant τ, 5 s by default). Where the
current changes along the leg, that lags. `PredictiveCorrector` asks the force map
(`companiond.maps.forcemap`) for the force at the upcoming positions along the leg,
from the boat's projection to the carrot (``Route``), and averages them: the crab the boat
sets now acts over the distance to the carrot, so that is the force it must cancel.

How the map and the live estimate combine. A map from last week is not today's current:
its *level* may be off (a river higher, a wind stronger), while its *shape* (where the
current bends round a point) changes far less. So where both are good::

    force = live + (map_ahead − map_past)

``map_past`` is the map's value along the boat's own recent track, averaged with the live
filter's own weights ``exp(−age/τ)``: the same average of the same water the live estimate
saw. The live estimate thus keeps the level (any bias of the map cancels in the
difference) and the map brings only the change that lies ahead. With the live estimate
absent (an instrument silent) the map flies alone (``map``) and the note says the bias is
unchecked. The wind is combined the same way when the map holds a good wind field; else
the live wind is used as reactive mode would.

Which source flies, and why (`PredictivePrediction.source` and ``source_reason``):

- ``map+live`` / ``map``: predictive mode flies;
- ``reactive``: no map, a map refused at startup, a leg the map does not reach, the boat
  outside the map, no current field, or the map's standard deviation over
  ``current_std_max_m_s`` ahead: the live estimate alone, as reactive mode;
- ``off``: neither is possible; the drift is None and the loop flies ``off``.

Pure apart from the clock it borrows from the `ReactiveCorrector` it wraps; the call shape
is reactive's (``predict(speed_cmd, now)``) plus the route.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companiond import geo
from companiond.control.forces import ForceEstimate
from companiond.control.params import require_positive
from companiond.control.reactive import Prediction, ReactiveCorrector
from companiond.maps.forcemap import ForceMap, ForceMapError, load_forcemap

log = logging.getLogger(__name__)

Point = tuple[float, float]

MAP_LIVE = "map+live"
MAP_ONLY = "map"
REACTIVE = "reactive"
OFF = "off"
PREDICTIVE_SOURCES: frozenset[str] = frozenset({MAP_LIVE, MAP_ONLY})


@dataclass(frozen=True, slots=True)
class PredictiveParams:
    """Every knob of predictive mode, named, documented and defaulted in one place."""

    # Above this standard deviation of the map's current ahead (per component, m/s) the
    # map is not trusted and reactive mode flies: about the live estimate's own accuracy.
    current_std_max_m_s: float = 0.15
    # The same for the wind field (m/s); over it the live wind is used.
    wind_std_max_m_s: float = 1.5
    # Points along the route (boat's projection → carrot) the map is averaged over.
    route_points: int = 8
    # History of the map along the boat's track, in units of the live filter's τ.
    history_tau: float = 4.0
    # A gap in the calls longer than this restarts the history (s).
    max_gap_s: float = 3.0
    # Points a leg is sampled at to check that the map reaches it.
    leg_samples: int = 25
    # The map flies without the live estimate when it is absent (else reactive → off).
    allow_map_only: bool = True

    def __post_init__(self) -> None:
        require_positive(
            self, ("current_std_max_m_s", "wind_std_max_m_s", "history_tau", "max_gap_s")
        )
        if self.route_points < 1 or self.leg_samples < 2:
            raise ValueError("PredictiveParams: route_points >= 1 and leg_samples >= 2")


@dataclass(frozen=True, slots=True)
class Route:
    """Where the boat is going: the leg A→B in mission NED, the boat, and the carrot distance."""

    origin: geo.Origin  # the mission's origin of a, b and pos
    a: Point
    b: Point
    pos: Point
    ahead_m: float  # the carrot's distance ahead of the boat's projection (the lookahead)

    @property
    def track_rad(self) -> float:
        """The leg's direction (rad from north)."""
        return math.atan2(self.b[1] - self.a[1], self.b[0] - self.a[0])

    def ahead(self, k: int) -> list[Point]:
        """k points between the boat's projection on the leg and the carrot, clamped to B."""
        dn, de = self.b[0] - self.a[0], self.b[1] - self.a[1]
        length = math.hypot(dn, de)
        if length == 0.0 or not math.isfinite(self.ahead_m):
            return [self.pos]
        un, ue = dn / length, de / length
        _, along = geo.cross_track(self.a, self.b, self.pos)
        s0 = min(max(along, 0.0), length)
        s1 = min(s0 + max(self.ahead_m, 0.0), length)
        steps = [s0 + (s1 - s0) * (i + 0.5) / k for i in range(k)]
        return [(self.a[0] + s * un, self.a[1] + s * ue) for s in steps]


@dataclass(frozen=True, slots=True)
class PredictivePrediction(Prediction):
    """A `Prediction` that also says which source flies and why."""

    source: str = OFF  # map+live | map | reactive | off
    source_reason: str | None = None  # why not map+live, None when it flies
    map_current: tuple[float, float] | None = None  # the map's mean current ahead (m/s)
    map_bias: tuple[float, float] | None = None  # live − map over the recent track (m/s)


class PredictiveCorrector:
    """Drift from a force map ahead, blended with the live estimate; see the module doc."""

    def __init__(
        self,
        reactive: ReactiveCorrector,
        forcemap: ForceMap | None,
        *,
        map_error: str | None = None,
        params: PredictiveParams | None = None,
    ) -> None:
        self.reactive = reactive
        self.forcemap = forcemap
        self.map_error = map_error
        self.params = params or PredictiveParams()
        # (t, current n, e, wind n, e) of the map at the boat; NaN where it has no field.
        self._hist: collections.deque[tuple[float, float, float, float, float]] = (
            collections.deque()
        )
        self._legs: dict[tuple[float, ...], str | None] = {}

    @classmethod
    def from_file(
        cls,
        reactive: ReactiveCorrector,
        path: str | Path | None,
        params: PredictiveParams | None = None,
    ) -> PredictiveCorrector:
        """Load the map at `path` (None: no map); a bad map is logged and flies reactive."""
        if path is None:
            return cls(reactive, None, map_error="no force map is configured ([control] forcemap)")
        try:
            return cls(reactive, load_forcemap(path), params=params)
        except ForceMapError as exc:
            # A bad map must not ground the boat: predictive requests fly reactive, loudly.
            log.error("force map refused (%s); predictive mode will fly reactive", exc)  # noqa: TRY400
            return cls(reactive, None, map_error=f"force map refused: {exc}", params=params)

    def set_map(self, forcemap: ForceMap) -> None:
        """Fly this map from now on (`forcemap.set`): what was learnt of the old one goes."""
        self.forcemap, self.map_error = forcemap, None
        self._hist.clear()
        self._legs.clear()

    def estimate(self, now: float | None = None) -> ForceEstimate:
        """The live force estimate (the wrapped reactive corrector's)."""
        return self.reactive.estimate(now)

    def describe(self) -> dict[str, object]:
        """JSON-ready: the map and why it is missing, for the state."""
        if self.forcemap is None:
            return {"loaded": False, "error": self.map_error}
        return {"loaded": True, **self.forcemap.describe()}

    # -- the decision --------------------------------------------------------------------

    def _leg_problem(self, fmap: ForceMap, route: Route) -> str | None:
        """Why the map cannot serve this leg (it does not reach it), or None; cached."""
        key = (route.origin.lat, route.origin.lon, *route.a, *route.b)
        if key in self._legs:
            return self._legs[key]
        k = self.params.leg_samples
        pts = [
            (
                route.a[0] + (route.b[0] - route.a[0]) * i / (k - 1),
                route.a[1] + (route.b[1] - route.a[1]) * i / (k - 1),
            )
            for i in range(k)
        ]
        # One vectorised conversion: scalar ones cost a tick's budget on a Pi.
        lat, lon = route.origin.to_geodetic_many(*np.asarray(pts).T)
        n, e = fmap.to_ned(lat, lon)
        why = None
        if not fmap.extent.inside(n, e).any():
            mid = len(pts) // 2
            far = fmap.distance_to_m(float(lat[mid]), float(lon[mid]))
            why = f"the force map does not reach this leg (its nearest water is {far:.0f} m away)"
        if len(self._legs) > 1000:
            self._legs.clear()
        self._legs[key] = why
        return why

    def _fallback(
        self, speed_cmd: float, now: float | None, why: str, track: float | None = None
    ) -> PredictivePrediction:
        p = self.reactive.predict(speed_cmd, now, track_rad=track)
        if p.drift is None:
            return PredictivePrediction(
                None, p.reason, p.force, p.model, p.note, OFF, f"{why}; reactive: {p.reason}"
            )
        return PredictivePrediction(p.drift, None, p.force, p.model, p.note, REACTIVE, why)

    def _past(self, t: float, col: int) -> float:
        """The map's value along the recent track, weighted as the live filter weights it."""
        tau = self.reactive.estimator.params.tau_s
        num = den = 0.0
        for row in self._hist:
            v = row[col]
            if math.isfinite(v):
                w = math.exp(-(t - row[0]) / tau)
                num += w * v
                den += w
        return num / den if den > 0 else math.nan

    def _remember(self, t: float, values: tuple[float, float, float, float]) -> None:
        h = self._hist
        if h and (t - h[-1][0] > self.params.max_gap_s or t < h[-1][0]):
            h.clear()
        if not h or t - h[-1][0] >= 0.05:
            h.append((t, *values))
        keep = self.params.history_tau * self.reactive.estimator.params.tau_s
        while h and t - h[0][0] > keep:
            h.popleft()

    def predict(
        self, speed_cmd: float, now: float | None = None, *, route: Route | None = None
    ) -> PredictivePrediction:
        """The drift to correct for at `speed_cmd` along `route`, and which source gave it."""
        track = None if route is None else route.track_rad
        fmap = self.forcemap
        if fmap is None:
            return self._fallback(speed_cmd, now, self.map_error or "no force map is loaded", track)
        if route is None:
            return self._fallback(speed_cmd, now, "no route ahead was given", track)
        why = self._leg_problem(fmap, route)
        if why is not None:
            return self._fallback(speed_cmd, now, why, track)
        live = self.reactive.estimate(now)
        pts = [route.pos, *route.ahead(self.params.route_points)]
        try:
            lat, lon = route.origin.to_geodetic_many(*np.asarray(pts).T)
            q = fmap.predict(lat, lon)
        except (ForceMapError, ValueError) as exc:
            return self._fallback(
                speed_cmd, now, f"the force map cannot answer here ({exc})", track
            )
        if not q.inside[0]:
            far = fmap.distance_to_m(float(lat[0]), float(lon[0]))
            return self._fallback(
                speed_cmd, now, f"the boat is {far:.0f} m outside the force map", track
            )
        cur = q.current
        if cur is None:
            return self._fallback(speed_cmd, now, "the force map holds no current", track)
        idx = np.nonzero(q.inside[1:])[0] + 1
        if idx.size == 0:
            idx = np.asarray([0])
        std = float(cur.std_max[idx].max())
        if std > self.params.current_std_max_m_s:
            return self._fallback(
                speed_cmd,
                now,
                f"the map's current is uncertain ahead (std {std:.2f} m/s > "
                f"{self.params.current_std_max_m_s:g})",
                track,
            )
        wind = q.wind
        wind_ok = (
            wind is not None and float(wind.std_max[idx].max()) <= self.params.wind_std_max_m_s
        )
        here = (
            float(cur.north[0]),
            float(cur.east[0]),
            float(wind.north[0]) if wind is not None and wind_ok else math.nan,
            float(wind.east[0]) if wind is not None and wind_ok else math.nan,
        )
        self._remember(live.t, here)
        ahead_c = (float(cur.north[idx].mean()), float(cur.east[idx].mean()))
        past_c = (self._past(live.t, 1), self._past(live.t, 2))
        live_ok = live.current_valid and not live.current_partial and live.current_n is not None
        notes: list[str] = []
        if live_ok and live.current_n is not None and live.current_e is not None:
            bias = (live.current_n - past_c[0], live.current_e - past_c[1])
            cn, ce = ahead_c[0] + bias[0], ahead_c[1] + bias[1]
            source, reason, map_bias = MAP_LIVE, None, bias
        elif self.params.allow_map_only:
            cn, ce = ahead_c
            absent = live.reason or "along-hull current only"
            source, map_bias = MAP_ONLY, None
            reason = f"live current absent ({absent}): the map alone, its bias unchecked"
        else:
            return self._fallback(
                speed_cmd, now, "live current absent and map-only is disabled", track
            )
        wn, we, wind_valid = live.wind_n, live.wind_e, live.wind_valid
        if wind is not None and wind_ok:
            ahead_w = (float(wind.north[idx].mean()), float(wind.east[idx].mean()))
            if live.wind_valid and live.wind_n is not None and live.wind_e is not None:
                wn = live.wind_n + ahead_w[0] - self._past(live.t, 3)
                we = live.wind_e + ahead_w[1] - self._past(live.t, 4)
            else:
                wn, we, wind_valid = ahead_w[0], ahead_w[1], True
                notes.append("wind from the map alone")
        force = dataclasses.replace(
            live,
            current_n=cn,
            current_e=ce,
            current_valid=True,
            current_partial=False,
            wind_n=wn,
            wind_e=we,
            wind_valid=wind_valid,
        )
        p = self.reactive.drift_for(force, speed_cmd, track_rad=track)
        if p.drift is None:
            return self._fallback(
                speed_cmd, now, f"the map's drift was refused ({p.reason})", track
            )
        if p.note:
            notes.append(p.note)
        return PredictivePrediction(
            p.drift,
            None,
            force,
            f"{p.model}+forcemap",
            "; ".join(notes) or None,
            source,
            reason,
            map_current=ahead_c,
            map_bias=map_bias,
        )

"""Training the effect model from the recorder's logs: the usable samples, the drift target
by the reference speed chosen, the runs kept apart, and the fit driven end to end.

Which samples teach the model (control off or shadow, flying a leg, not turning) and why the
drift target may take the hull's water speed instead of the commanded one are in
`companiond.control.effect`'s docstring; this module reads samples (`companiond.samplelog`'s
format) and hands `fit_effect_model` its arrays.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from companiond import geo
from companiond.control.effect import (
    FEATURES,
    TARGETS,
    EffectModelError,
    FitReport,
    FloatArray,
    LinearEffectModel,
    finite_number,
    fit_effect_model,
)


@dataclass(slots=True)
class TrainingSet:
    """Features X (n×5), targets Y (n×2), the run each row came from, and what was skipped."""

    X: FloatArray
    Y: FloatArray
    groups: npt.NDArray[np.int64]
    skipped: dict[str, int] = field(default_factory=dict)
    reference: str = "commanded"  # which speed the drift targets are referenced to

    @property
    def n_samples(self) -> int:
        """Rows kept."""
        return int(self.X.shape[0])


def _pair(v: Any) -> tuple[float, float] | None:
    if not isinstance(v, list | tuple) or len(v) != 2:
        return None
    a, b = finite_number(v[0]), finite_number(v[1])
    return None if a is None or b is None else (a, b)


TRAINING_MODES: frozenset[str] = frozenset({"OFFBOARD", "MISSION"})
# The control modes whose samples show the forces' effect uncorrected: `off` (plain
# waypoints) and `shadow` (PX4 flies its own mission; companiond sends nothing). A sample
# flown with a correction (reactive, predictive) has the correction in its drift, and one
# with no control mode recorded cannot be told apart: both are skipped.
TRAINING_CONTROL_MODES: frozenset[str] = frozenset({"off", "shadow"})
# A water-speed reading older than this does not describe the sample's motion (s).
MAX_WATER_AGE_S = 2.0
# A heading further than this from the leg's bearing is a turn, not a crab (rad): the drift
# of a turning hull is its sway dynamics, not the forces.
MAX_CRAB_RAD = math.radians(35.0)
# `auto` picks the water reference when at least this share of usable samples has one.
AUTO_WATER_SHARE = 0.9

Reference = Literal["commanded", "water", "auto"]


@dataclass(frozen=True, slots=True)
class TrainingRow:
    """One usable sample: features, the drift by both references (water may be absent)."""

    x: tuple[float, float, float, float, float]
    drift_commanded: tuple[float, float]
    drift_water: tuple[float, float] | None


def training_row(sample: Mapping[str, Any], *, min_sog_m_s: float = 0.5) -> TrainingRow | str:
    """One recorder sample as a `TrainingRow`, or the reason it is skipped."""
    mode = sample.get("flight_mode")
    if not isinstance(mode, str) or mode.upper() not in TRAINING_MODES:
        return "not_offboard_or_mission"
    if sample.get("control_mode") not in TRAINING_CONTROL_MODES:
        return "not_control_off"
    force = sample.get("force")
    if not isinstance(force, Mapping):
        return "no_force"
    setpoint = sample.get("setpoint")
    speed = finite_number(setpoint.get("speed_m_s")) if isinstance(setpoint, Mapping) else None
    if speed is None:
        return "no_commanded_speed"
    vn, ve = finite_number(sample.get("vn")), finite_number(sample.get("ve"))
    h = finite_number(sample.get("heading_rad"))
    if vn is None or ve is None or h is None:
        return "no_velocity_or_heading"
    if math.hypot(vn, ve) < min_sog_m_s:
        return "not_moving"
    leg_a, leg_b = _pair(sample.get("leg_a")), _pair(sample.get("leg_b"))
    if leg_a is not None and leg_b is not None:
        dn, de = leg_b[0] - leg_a[0], leg_b[1] - leg_a[1]
        if math.hypot(dn, de) > 0 and abs(geo.wrap_pi(h - math.atan2(de, dn))) > MAX_CRAB_RAD:
            return "turning"
    wn, we = finite_number(force.get("wind_n")), finite_number(force.get("wind_e"))
    cn, ce = finite_number(force.get("current_n")), finite_number(force.get("current_e"))
    if not force.get("wind_valid") or wn is None or we is None:
        return "no_wind"
    if not force.get("current_valid") or force.get("current_partial") or cn is None or ce is None:
        return "no_full_current"
    ch, sh = math.cos(h), math.sin(h)
    water = sample.get("water")
    drift_water = None
    if isinstance(water, Mapping):
        u = finite_number(water.get("longitudinal_m_s"))
        age = finite_number(water.get("age_s"))
        if u is not None and (age is None or age <= MAX_WATER_AGE_S):
            drift_water = (vn - u * ch, ve - u * sh)
    return TrainingRow((wn, we, cn, ce, speed), (vn - speed * ch, ve - speed * sh), drift_water)


class TrainingSetBuilder:
    """Accumulates rows from samples (several files, several runs) into one `TrainingSet`."""

    def __init__(self, *, min_sog_m_s: float = 0.5, group_key: str | None = "mission") -> None:
        self.min_sog_m_s = min_sog_m_s
        self.group_key = group_key
        self.rows: list[TrainingRow] = []
        self.groups: list[int] = []
        self.skipped: dict[str, int] = {}
        self._group_ids: dict[Any, int] = {}

    def add(self, sample: Mapping[str, Any], run: Any = None) -> bool:
        """Add one sample (from run `run`, e.g. its file); return True when it was usable."""
        row = training_row(sample, min_sog_m_s=self.min_sog_m_s)
        if isinstance(row, str):
            self.skipped[row] = self.skipped.get(row, 0) + 1
            return False
        key = (run, sample.get(self.group_key) if self.group_key else None)
        self.rows.append(row)
        self.groups.append(self._group_ids.setdefault(key, len(self._group_ids)))
        return True

    def build(self, reference: Reference = "auto") -> TrainingSet:
        """The feature and target arrays, with targets by `reference` (see the module doc)."""
        n_water = sum(r.drift_water is not None for r in self.rows)
        if reference == "auto":
            enough = self.rows and n_water >= AUTO_WATER_SHARE * len(self.rows)
            reference = "water" if enough else "commanded"
        skipped = dict(self.skipped)
        xs: list[tuple[float, ...]] = []
        ys: list[tuple[float, float]] = []
        groups: list[int] = []
        for row, g in zip(self.rows, self.groups, strict=True):
            y = row.drift_water if reference == "water" else row.drift_commanded
            if y is None:
                skipped["no_water_speed"] = skipped.get("no_water_speed", 0) + 1
                continue
            xs.append(row.x)
            ys.append(y)
            groups.append(g)
        return TrainingSet(
            X=np.asarray(xs, dtype=np.float64).reshape(-1, len(FEATURES)),
            Y=np.asarray(ys, dtype=np.float64).reshape(-1, len(TARGETS)),
            groups=np.asarray(groups, dtype=np.int64),
            skipped=skipped,
            reference=reference,
        )


def training_set_from_samples(
    samples: Iterable[Mapping[str, Any]],
    *,
    min_sog_m_s: float = 0.5,
    group_key: str | None = "mission",
    reference: Reference = "auto",
) -> TrainingSet:
    """Build X/Y from recorder samples, skipping unusable ones (counted by reason).

    Rows are grouped by `group_key` (the recorder's mission id) for grouped cross-validation.
    """
    builder = TrainingSetBuilder(min_sog_m_s=min_sog_m_s, group_key=group_key)
    for sample in samples:
        builder.add(sample)
    return builder.build(reference)


def train_from_logs(
    paths: Sequence[str | Path],
    output: str | Path,
    *,
    min_sog_m_s: float = 0.5,
    ridge_alpha: float = 10.0,
    reference: Reference = "auto",
    progress: Callable[[str], None] | None = None,
) -> tuple[LinearEffectModel, FitReport, TrainingSet]:
    """Read recorder logs, fit the effect model, save it to `output`; report progress."""
    from companiond.samplelog import log_files, read_samples, recording_name

    say = progress or (lambda _msg: None)
    files = log_files(paths)
    if not files:
        raise EffectModelError("no log files found in the given paths")
    builder = TrainingSetBuilder(min_sog_m_s=min_sog_m_s)
    for i, path in enumerate(files, 1):
        kept = dropped = 0
        for sample in read_samples([path]):
            # Runs are kept apart across files even if two logs reuse a mission id.
            if builder.add(sample, run=(str(path.parent), recording_name(path))):
                kept += 1
            else:
                dropped += 1
        say(f"[{i}/{len(files)}] {path}: {kept} samples kept, {dropped} skipped")
    total = builder.build(reference)
    if total.skipped:
        say("skipped: " + ", ".join(f"{k} {v}" for k, v in sorted(total.skipped.items())))
    say(
        f"fitting on {total.n_samples} samples from {len(files)} file(s), "
        f"drift referenced to the {total.reference} speed"
    )
    model, report = fit_effect_model(
        total.X,
        total.Y,
        groups=total.groups,
        ridge_alpha=ridge_alpha,
        source=", ".join(str(f) for f in files),
        reference=total.reference,
    )
    model.save(output)
    say(f"saved {output}")
    return model, report, total

"""Reading PX4 parameters through MAVSDK's Param plugin, bounded in time.

A vehicle that does not answer (an old firmware without the parameter, a lossy radio, a
pymavlink test vehicle) must not hold the daemon up: the reads share one deadline, the
first one that times out ends the reading, and whatever was not read is reported with
the reason. The caller falls back on its configuration for those.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class ParamReading:
    """What the vehicle answered: values by name, and why each other name has none."""

    values: dict[str, float] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {"values": dict(self.values), "errors": dict(self.errors)}


async def read_float_params(
    plugin: Any,
    names: Sequence[str],
    *,
    timeout_s: float,
    run: Callable[[Awaitable[Any]], Awaitable[Any]] | None = None,
) -> ParamReading:
    """Read float parameters `names` with `plugin` (a MAVSDK `ParamAsync`) within `timeout_s`.

    `run` wraps each MAVSDK call (the vehicle's tracker of calls in flight).
    """
    from mavsdk.plugins.param import ParamError, ParamResult

    wrap = run or (lambda aw: aw)
    values: dict[str, float] = {}
    errors: dict[str, str] = {}
    deadline = time.monotonic() + timeout_s
    for i, name in enumerate(names):
        left = deadline - time.monotonic()
        if left <= 0:
            errors[name] = f"not read: the vehicle did not answer within {timeout_s:g} s"
            continue
        try:
            value = await asyncio.wait_for(wrap(plugin.get_param_float(name)), left)
        except TimeoutError:
            silent = f"the vehicle did not answer within {timeout_s:g} s"
        except ParamError as exc:
            if exc.result != ParamResult.TIMEOUT:
                errors[name] = f"refused: {exc.result.name}"
                continue
            silent = "the vehicle did not answer (MAVSDK timed out)"
        except Exception as exc:  # a dropped link mid-read, MAVSDK's own errors
            errors[name] = f"failed: {exc}"
            continue
        else:
            v = float(value)
            if math.isfinite(v):
                values[name] = v
            else:
                errors[name] = f"not a finite number ({v})"
            continue
        # One silence is enough: every other read would wait as long for nothing.
        for rest in names[i:]:
            errors[rest] = silent
        break
    if errors:
        why = "; ".join(f"{k}: {v}" for k, v in errors.items())
        log.warning("PX4 parameters not read: %s", why)
    return ParamReading(values, errors)

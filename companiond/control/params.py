"""Checks the control parameter dataclasses share."""

from __future__ import annotations

import math
from collections.abc import Iterable


def require_positive(params: object, names: Iterable[str]) -> None:
    """ValueError naming the first of `names` on `params` that is not finite and positive."""
    for name in names:
        value = getattr(params, name)
        if not (math.isfinite(value) and value > 0):
            raise ValueError(
                f"{type(params).__name__}.{name} must be finite and positive, got {value}"
            )

"""The force map as a layer for the page: the map's wind and current on a grid, as JSON.

The page cannot read a `.skops` force map, so `companiond dashboard --forcemap FILE` loads
it once and serves `forcemap.json`: a grid over the map's extent (only the cells inside
it), each with the current (where it flows to) and the wind (where the air moves to) in
m/s north and east, and the larger of the two components' standard deviations.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from companiond.maps.forcemap import ForceMap, load_forcemap

MAX_CELLS = 40  # a side: arrows a page can draw and a person can read


def forcemap_layer(fmap: ForceMap, cells: int = MAX_CELLS) -> dict[str, Any]:
    """The JSON the page draws: grid points inside the extent with each field's vector."""
    n_min, n_max, e_min, e_max = fmap.extent.bounds
    step = max(n_max - n_min, e_max - e_min) / cells
    ns = np.arange(n_min + step / 2, n_max, step)
    es = np.arange(e_min + step / 2, e_max, step)
    nn, ee = np.meshgrid(ns, es, indexing="ij")
    n, e = nn.ravel(), ee.ravel()
    q = fmap.predict_ned(n, e)
    lat, lon = fmap.origin.to_geodetic_many(n, e)
    points: list[dict[str, Any]] = []
    for i in np.flatnonzero(q.inside):
        p: dict[str, Any] = {"lat": round(float(lat[i]), 7), "lon": round(float(lon[i]), 7)}
        for name in ("current", "wind"):
            f = q.field(name)
            if f is None:
                continue
            vec = (float(f.north[i]), float(f.east[i]), float(f.std_max[i]))
            if all(math.isfinite(v) for v in vec):
                p[name] = {"n": round(vec[0], 3), "e": round(vec[1], 3), "std": round(vec[2], 3)}
        points.append(p)
    return {
        "origin": [fmap.origin.lat, fmap.origin.lon],
        "cell_m": round(step, 2),
        "fields": sorted(fmap.fields),
        "points": points,
        "describe": fmap.describe(),
    }


def load_layer(path: Path) -> dict[str, Any]:
    """The layer of a force map file; ForceMapError (a ValueError) says what is wrong."""
    return forcemap_layer(load_forcemap(path))

"""Shared by the dashboard's tests: a small force map file."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def forcemap_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small force map of the synthetic fields (tests/support/forcemap.py), saved."""
    from companiond.maps.forcefit import fit_forcemap
    from companiond.maps.forcemap import MapParams
    from tests.support.forcemap import MAP_ORIGIN, field_data

    fmap, _ = fit_forcemap(
        field_data(400, seed=3),
        params=MapParams(hyper_subset=300, block_samples=100),
        origin=MAP_ORIGIN,
        holdout=False,
    )
    return fmap.save(tmp_path_factory.mktemp("fm") / "lake.forcemap.skops")

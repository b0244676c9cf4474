"""The survey's product: soundings, bathymetric grids, holidays and re-fly plans."""

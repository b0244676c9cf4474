"""Maps of the water: Gaussian-process force maps and the instruments' calibration fit."""

"""Tests of the control math: forces, effect model, guidance, missions."""

"""The one error the vehicle link raises."""

from __future__ import annotations


class VehicleError(RuntimeError):
    """The autopilot could not be reached or refused a command; the message says which."""

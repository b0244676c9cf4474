"""The autopilot link on MAVSDK 4.x, one job a module.

- `session`: `Vehicle`, the one place that talks to PX4: connect, link watch, commands
  (arm, offboard, HOLD, RTL, geofence), and `probe`;
- `telemetry`: the latest of each stream, folded into one `VehicleState`;
- `setpoints`: the checks every setpoint passes before it is sent;
- `watchdog`: the thread that stops offboard when the control loop goes quiet;
- `px4_mission`: a survey as a PX4 mission (the autopilot-alone baseline, shadow mode);
- `mavsdk_logs`: MAVSDK's log lines into Python logging.
"""

from companiond.vehicle.errors import VehicleError
from companiond.vehicle.session import ProbeReport, Vehicle, probe
from companiond.vehicle.setpoints import (
    MAX_SETPOINT_RANGE_M,
    MAX_SPEED_M_S,
    Setpoint,
    validate_setpoint,
)
from companiond.vehicle.watchdog import Watchdog

__all__ = [
    "MAX_SETPOINT_RANGE_M",
    "MAX_SPEED_M_S",
    "ProbeReport",
    "Setpoint",
    "Vehicle",
    "VehicleError",
    "Watchdog",
    "probe",
    "validate_setpoint",
]

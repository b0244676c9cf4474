"""A PX4-like simulated boat and its NMEA instruments; never imported by the daemon.

- `physics`: the 3-DOF hull (Fossen style) and its jet, pure functions.
- `environment`: current field, gusty wind, bathymetry (seeded).
- `autopilot`: PX4-like modes, offboard and mission guidance, heading and speed loops.
- `world`: the hull + lake + autopilot + GPS error, stepped together; the ground truth.
- `mavlink`: the MAVLink 2 endpoint (pymavlink) MAVSDK talks to.
- `nmea`: the instruments on a pseudo-terminal.
- `runner`: `SimOptions`, `SimBoat` (in-process) and `companiond sim` (`run_cli`).
"""

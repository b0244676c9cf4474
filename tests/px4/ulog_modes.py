"""What PX4 did with its modes once it took the boat from the daemon, from its own ulog.

PX4 SITL logs `vehicle_status` (the mode flown, the user's intended mode, armed),
`vehicle_command` (every command it got, with its sender) and `offboard_control_mode` (one
sample per offboard setpoint it got). From these, `hands_off` says when PX4 left OFFBOARD
by itself, what it flew after, which commands the daemon (a MAVLink ground station) sent
after that, whether PX4 was ever armed in OFFBOARD again, and when setpoints still came.
Needs pyulog (the dev extra). Run on a log: `python -m tests.px4.ulog_modes LOG.ulg`.
"""

from __future__ import annotations

import argparse
import importlib
from dataclasses import dataclass, field
from typing import Any

# vehicle_status.nav_state and vehicle_command ids (PX4 main, msg/VehicleStatus.msg).
NAV_OFFBOARD = 14
NAV_NAMES = {0: "MANUAL", 2: "POSCTL", 4: "HOLD", 5: "RTL", 14: "OFFBOARD", 18: "LAND"}
ARMED = 2
CMD_DO_SET_MODE = 176
CMD_ARM_DISARM = 400
PX4_MAIN_OFFBOARD = 6  # DO_SET_MODE's param2 (custom main mode)
# MAVLink commands PX4 takes from outside (from_external); its own have the vehicle's id.
GCS_COMPONENT = 190  # MAV_COMP_ID_MISSIONPLANNER: MAVSDK as a ground station


@dataclass
class HandsOff:
    """PX4's modes after it left OFFBOARD by itself (times in seconds of PX4's clock)."""

    left_t: float | None  # PX4 left OFFBOARD without the daemon asking
    modes: list[tuple[float, str, bool]] = field(default_factory=list)  # (t, mode, armed)
    commands: list[tuple[float, int, float, float, float]] = field(default_factory=list)
    setpoints: list[float] = field(default_factory=list)  # offboard setpoints PX4 got
    armed_offboard_s: float = 0.0  # armed in OFFBOARD after left_t
    disarmed_offboard: list[tuple[float, float]] = field(default_factory=list)

    def offboard_asked(self) -> list[tuple[float, int, float, float, float]]:
        """The daemon's commands after `left_t` that ask for OFFBOARD or arm."""
        return [
            c
            for c in self.commands
            if (c[1] == CMD_DO_SET_MODE and round(c[3]) == PX4_MAIN_OFFBOARD)
            or (c[1] == CMD_ARM_DISARM and round(c[2]) == 1)
        ]


def hands_off(path: str) -> HandsOff:
    """Read one SITL run's ulog (see the module's docstring)."""
    ulog = importlib.import_module("pyulog").ULog(path)
    d: dict[str, Any] = {m.name: m.data for m in ulog.data_list if m.multi_id == 0}
    vs = d["vehicle_status"]
    t = vs["timestamp"] / 1e6
    nav, armed = vs["nav_state"], vs["arming_state"]
    vc = d.get("vehicle_command")
    # (t, command, p1, p2, p3, source system, source component, from outside)
    cmds: list[tuple[float, int, float, float, float, int, int, bool]] = []
    if vc is not None:
        cmds = [
            (float(ts) / 1e6, int(c), float(p1), float(p2), float(p3), int(ss), int(sc), bool(x))
            for ts, c, p1, p2, p3, ss, sc, x in zip(
                vc["timestamp"],
                vc["command"],
                vc["param1"],
                vc["param2"],
                vc["param3"],
                vc["source_system"],
                vc["source_component"],
                vc["from_external"],
                strict=True,
            )
        ]
    ours = {c[5] for c in cmds if c[7] and c[6] == GCS_COMPONENT}
    mine = [c for c in cmds if c[5] in ours]
    left = None
    for i in range(1, len(t)):
        left_it = nav[i - 1] == NAV_OFFBOARD and nav[i] != NAV_OFFBOARD and armed[i] == ARMED
        # By itself: no DO_SET_MODE of ours within the half second before.
        if left_it and not any(
            t[i] - 0.5 <= c[0] <= t[i] and c[1] == CMD_DO_SET_MODE for c in mine
        ):
            left = float(t[i])
            break
    out = HandsOff(left)
    if left is None:
        return out
    prev: tuple[str, bool] | None = None
    since: float | None = None
    for i in range(len(t)):
        if t[i] < left:
            continue
        row = (NAV_NAMES.get(int(nav[i]), str(int(nav[i]))), int(armed[i]) == ARMED)
        if row != prev:
            out.modes.append((float(t[i]), *row))
            if since is not None and prev is not None:
                span = (since, float(t[i]))
                if prev[1]:
                    out.armed_offboard_s += span[1] - span[0]
                else:
                    out.disarmed_offboard.append(span)
            since = float(t[i]) if row[0] == "OFFBOARD" else None
            prev = row
    if since is not None and prev is not None:
        span = (since, float(t[-1]))
        if prev[1]:
            out.armed_offboard_s += span[1] - span[0]
        else:
            out.disarmed_offboard.append(span)
    out.commands = [c[:5] for c in mine if c[0] >= left]
    ocm = d.get("offboard_control_mode")
    if ocm is not None:
        out.setpoints = [float(x) / 1e6 for x in ocm["timestamp"] if x / 1e6 >= left]
    return out


def main() -> None:
    """Print what PX4 did after it took the boat."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("ulog")
    h = hands_off(ap.parse_args().ulog)
    if h.left_t is None:
        print("PX4 never left OFFBOARD by itself")
        return
    print(f"PX4 left OFFBOARD by itself at {h.left_t:.2f} s")
    for t, mode, armed in h.modes:
        print(f"  {t - h.left_t:+7.2f} s  {mode}{'' if armed else ' (disarmed)'}")
    for c in h.commands:
        print(f"  {c[0] - h.left_t:+7.2f} s  the daemon's command {c[1]} {c[2:]}")
    last = f", the last {h.setpoints[-1] - h.left_t:+.2f} s" if h.setpoints else ""
    print(f"  offboard setpoints PX4 got after: {len(h.setpoints)}{last}")


if __name__ == "__main__":
    main()

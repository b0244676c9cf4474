"""What PX4 and SIH did on the 80 m leg, from the ulog PX4 SITL writes for each run.

PX4 SITL logs SIH's ground truth beside its own estimate (`vehicle_attitude_groundtruth`,
`vehicle_local_position_groundtruth`), so one run says where the course's wander is: PX4's
heading estimate (its yaw against the truth), its velocity estimate (its course against
the true course and the receiver's, `sensor_gps`), SIH's slip (true course minus true
yaw), or PX4's heading loop (its yaw against the yaw setpoint the daemon's velocity gave,
`trajectory_setpoint`). Not a test: a CLI on a run's log, needing pyulog (the dev
extra). The leg is found as test_px4_sitl.py flies it: 60 to 136 m east of where the
boat first moved.

Run: .venv/bin/python tests/px4/ulog_leg.py ROOTFS/log/DAY/HH_MM_SS.ulg [--rows]
"""

from __future__ import annotations

import argparse
import importlib
import math
from typing import Any

import numpy as np

RUN_IN_M = 60.0
LEG_END_M = 136.0  # short of the leg's 140 m: the boat stops inside the acceptance radius


def _yaw(q: dict[str, Any]) -> Any:
    return np.unwrap(
        np.arctan2(
            2 * (q["q[0]"] * q["q[3]"] + q["q[1]"] * q["q[2]"]),
            1 - 2 * (q["q[2]"] ** 2 + q["q[3]"] ** 2),
        )
    )


def _wrap_deg(a: Any) -> Any:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def leg_rows(path: str) -> dict[str, Any]:
    """The leg at 10 Hz: along-track, xte (PX4's and the truth), yaws, courses (degrees)."""
    ulog = importlib.import_module("pyulog").ULog(path)
    d = {m.name: m.data for m in ulog.data_list if m.multi_id == 0}
    lp, gt = d["vehicle_local_position"], d["vehicle_local_position_groundtruth"]
    tl, tg = lp["timestamp"] / 1e6, gt["timestamp"] / 1e6
    att, att_gt = d["vehicle_attitude"], d["vehicle_attitude_groundtruth"]
    gps, sp = d["sensor_gps"], d["trajectory_setpoint"]
    moving = int(np.argmax(np.hypot(lp["vx"], lp["vy"]) > 0.3))
    x0, y0, t_move = lp["x"][moving], lp["y"][moving], tl[moving]
    gx0 = np.interp(t_move, tg, gt["x"])
    t0 = tl[int(np.argmax(lp["y"] > y0 + RUN_IN_M))]
    t1 = tl[int(np.argmax(lp["y"] > y0 + LEG_END_M))]
    t = np.arange(t0, t1, 0.1)
    tgps, tsp = gps["timestamp"] / 1e6, sp["timestamp"] / 1e6
    i_gps = np.clip(np.searchsorted(tgps, t), 0, len(tgps) - 1)
    i_sp = np.clip(np.searchsorted(tsp, t) - 1, 0, len(tsp) - 1)
    deg = np.degrees
    return {
        "t": t - t0,
        "along": np.interp(t, tl, lp["y"]) - y0 - RUN_IN_M,
        "xte_px4": np.interp(t, tl, lp["x"]) - x0,
        "xte_true": np.interp(t, tg, gt["x"]) - gx0,
        "yaw_px4": _wrap_deg(deg(np.interp(t, att["timestamp"] / 1e6, _yaw(att)))),
        "yaw_true": _wrap_deg(deg(np.interp(t, att_gt["timestamp"] / 1e6, _yaw(att_gt)))),
        "cog_px4": deg(np.arctan2(np.interp(t, tl, lp["vy"]), np.interp(t, tl, lp["vx"]))),
        "cog_true": deg(np.arctan2(np.interp(t, tg, gt["vy"]), np.interp(t, tg, gt["vx"]))),
        "cog_gnss": deg(np.arctan2(gps["vel_e_m_s"][i_gps], gps["vel_n_m_s"][i_gps])),
        "sp_dir": deg(np.arctan2(sp["velocity[1]"][i_sp], sp["velocity[0]"][i_sp])),
    }


def summary(r: dict[str, Any]) -> str:
    """One line: where the wander is."""

    def stat(a: Any) -> str:
        e = _wrap_deg(a)
        return f"mean {np.mean(e):+.1f} sd {np.std(e):.1f} max |{np.max(np.abs(e)):.1f}|"

    return (
        f"max |xte| PX4's {np.max(np.abs(r['xte_px4'])):.2f} m, true "
        f"{np.max(np.abs(r['xte_true'])):.2f} m; "
        f"PX4 yaw - true yaw {stat(r['yaw_px4'] - r['yaw_true'])}; "
        f"PX4 course - true course {stat(r['cog_px4'] - r['cog_true'])}; "
        f"GNSS course - true course {stat(r['cog_gnss'] - r['cog_true'])}; "
        f"SIH slip (true course - true yaw) {stat(r['cog_true'] - r['yaw_true'])}; "
        f"PX4 yaw - yaw setpoint {stat(r['yaw_px4'] - r['sp_dir'])} (degrees)"
    )


def main() -> None:
    """Print the leg's summary (and its rows each second with --rows)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ulog")
    ap.add_argument("--rows", action="store_true", help="a row each second")
    args = ap.parse_args()
    r = leg_rows(args.ulog)
    if args.rows:
        keys = list(r)
        print(" ".join(f"{k:>9}" for k in keys))
        for i in range(0, len(r["t"]), 10):
            print(" ".join(f"{float(r[k][i]):9.2f}" for k in keys))
    print(summary(r))
    if not math.isfinite(float(np.max(np.abs(r["xte_px4"])))):
        raise SystemExit("no leg found in this log")


if __name__ == "__main__":
    main()

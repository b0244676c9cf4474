"""The command line: parsing and wiring only; each subcommand's work lives in its module."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from companiond import __version__

if TYPE_CHECKING:
    from companiond.coverage.command import SurveyRun

Handler = Callable[[argparse.Namespace], int]


def setup_logging(verbose: int) -> None:
    """Log to stderr, readable on a terminal and in journald (which adds its own time)."""
    level = logging.DEBUG if verbose > 0 else logging.INFO
    fmt = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"
    if not sys.stderr.isatty() and _under_journald():
        fmt = "%(levelname)s %(name)s: %(message)s"
    logging.basicConfig(level=level, format=fmt, stream=sys.stderr, force=True)
    from companiond.logthrottle import RepeatFilter

    # A retry loop during an outage must not flood the journal with the same line.
    for handler in logging.getLogger().handlers:
        handler.addFilter(RepeatFilter())


def _under_journald() -> bool:
    import os

    return "JOURNAL_STREAM" in os.environ


def _cmd_config_check(args: argparse.Namespace) -> int:
    from companiond.config import ConfigError, load_settings

    try:
        settings = load_settings(args.file)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    print(
        f"{args.file}: OK ({len(settings.sensors)} sensor port(s), control {settings.control.mode})"
    )
    return 0


def _add_config(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("config", help="work with configuration files")
    csub = p.add_subparsers(dest="config_cmd", required=True)
    check = csub.add_parser("check", help="validate a config file and its env overrides")
    check.add_argument("file", type=Path)
    check.set_defaults(handler=_cmd_config_check)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from companiond.analysis.evaluate import run_command

    return run_command(
        args.logs,
        truth=args.truth,
        plot=args.plot,
        as_json=args.json,
        skip_m=args.skip_m,
        threshold_m=args.threshold_m,
        water=args.water,
        swath_m=args.swath,
    )


def _add_evaluate(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("evaluate", help="cross-track figures of recorded missions")
    p.add_argument("logs", nargs="+", type=Path, help="recorder log files or directories")
    p.add_argument("--truth", type=Path, help="score the sim's ground-truth file instead")
    p.add_argument("--plot", type=Path, help="draw the track against the plan into a PNG")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--skip-m", type=float, default=0.0, help="skip N m after each turn")
    p.add_argument("--threshold-m", type=float, default=1.0, help="the 'off the line' limit")
    p.add_argument("--water", type=Path, help="GeoJSON water polygon: report swept coverage")
    p.add_argument("--swath", type=float, help="sensor swath width for --water, m")
    p.set_defaults(handler=_cmd_evaluate)


def _cmd_train_effect(args: argparse.Namespace) -> int:
    import json

    from companiond.control.effect import EffectModelError
    from companiond.control.effecttraining import train_from_logs
    from companiond.samplelog import RecorderError

    def progress(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    try:
        model, report, _ = train_from_logs(
            args.logs,
            args.output,
            min_sog_m_s=args.min_sog,
            ridge_alpha=args.ridge_alpha,
            reference=args.reference,
            progress=progress,
        )
    except (EffectModelError, RecorderError) as exc:
        print(f"train effect: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"report": report.as_dict(), "model": model.describe()}))
    else:
        grouped = "by run" if report.grouped else "contiguous folds"
        print(
            f"{report.n_samples} samples, {report.n_splits}-fold CV ({grouped}): "
            f"R² {report.cv_r2:.3f}, RMSE {report.cv_rmse_m_s:.3f} m/s "
            f"(train R² {report.train_r2:.3f}; default model RMSE "
            f"{report.default_rmse_m_s:.3f} m/s), drift vs {model.metadata['target_reference']} "
            f"speed -> {args.output}"
        )
    if not report.beats_default:
        print(
            f"train effect: warning: on held-out data the fit (RMSE {report.cv_rmse_m_s:.3f} "
            f"m/s) does not beat the default model ({report.default_rmse_m_s:.3f} m/s); the "
            "logs may not vary the forces enough. The daemon refuses this file and flies the "
            "default model.",
            file=sys.stderr,
        )
    return 0


def _add_train(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("train", help="fit models from recorded runs")
    tsub = p.add_subparsers(dest="train_cmd", required=True)
    eff = tsub.add_parser("effect", help="fit the linear effect model from control-off logs")
    eff.add_argument("logs", nargs="+", type=Path, help="recorder log files or directories")
    eff.add_argument("-o", "--output", type=Path, required=True, help="the .skops file to write")
    eff.add_argument("--min-sog", type=float, default=0.5, help="skip samples slower (m/s)")
    eff.add_argument(
        "--ridge-alpha",
        type=float,
        default=10.0,
        help="ridge penalty towards the default model (samples × (m/s)²); 0 = least squares",
    )
    eff.add_argument(
        "--reference",
        choices=("auto", "commanded", "water"),
        default="auto",
        help="the speed the drift target is taken against (see companiond.control.effecttraining)",
    )
    eff.add_argument("--json", action="store_true", help="machine-readable report")
    eff.set_defaults(handler=_cmd_train_effect)
    _add_train_forcemap(tsub)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from companiond.maps.calibrate import run

    return run(
        args.logs,
        write=args.write,
        wind_port=args.wind_port,
        water_port=args.water_port,
        current_window_s=args.current_window,
        out=lambda text: print(text, end=""),
        err=lambda text: print(text, file=sys.stderr, flush=True),
    )


def _add_calibrate(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "calibrate",
        help="the instruments' corrections from control-off runs (a calibration star)",
        description="Estimate the anemometer's angle offset and speed factor and each paddle "
        "wheel's scale and offset from recorded runs flown with control off (best: "
        "`companiond plan calibration`). Prints [calibration.<port>] TOML lines with each "
        "value's 1σ; what the logs cannot separate is held at identity, and said so.",
    )
    p.add_argument(
        "logs", nargs="+", type=Path, help="recorder logs (files or directories), one run each"
    )
    p.add_argument("--write", type=Path, help="also write the lines to this new file")
    p.add_argument("--wind-port", help="the anemometer's sensor name (default: from the log)")
    p.add_argument("--water-port", help="the paddle wheels' sensor name (default: from the log)")
    p.add_argument(
        "--current-window",
        type=float,
        help="seconds per current and wind estimate (default: one per log)",
    )
    p.set_defaults(handler=_cmd_calibrate)


def _cmd_vehicle(args: argparse.Namespace) -> int:
    import asyncio

    from pydantic import ValidationError

    from companiond.config import ConfigError, VehicleConfig, load_settings
    from companiond.geo import heading_deg
    from companiond.vehicle import VehicleError, probe

    try:
        cfg = load_settings(args.config).vehicle
        if args.connection:
            cfg = VehicleConfig(**{**cfg.model_dump(), "connection": args.connection})
    except (ConfigError, ValidationError) as exc:
        print(exc, file=sys.stderr)
        return 2
    try:
        report = asyncio.run(probe(cfg, health_timeout_s=args.timeout))
    except VehicleError as exc:
        print(f"{cfg.connection}: {exc}", file=sys.stderr)
        return 2
    o, s = report.origin, report.state
    print(f"origin: {f'{o.lat:.7f}, {o.lon:.7f}' if o else 'not reported'}")
    if s is not None:
        print(
            f"state: {s.lat:.7f}, {s.lon:.7f} heading {heading_deg(s.heading_rad):.0f}° "
            f"sog {s.sog_m_s:.1f} m/s mode {s.flight_mode} armed {s.armed} "
            f"battery {'?' if s.battery_remaining is None else f'{s.battery_remaining:.0%}'}"
        )
    print(f"health: {report.unhealthy or 'OK (global position and home)'}")
    return 1 if report.unhealthy else 0


def _add_vehicle(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("vehicle", help="connect to the autopilot once and report its state")
    p.add_argument("--config", type=Path, help="config file (its [vehicle] section is used)")
    p.add_argument("--connection", help="MAVSDK connection URL, overriding the config")
    p.add_argument("--timeout", type=float, default=None, help="seconds to wait for health")
    p.set_defaults(handler=_cmd_vehicle)


def _cmd_sim(args: argparse.Namespace) -> int:
    from companiond.sim.instrument_faults import InstrumentFaults
    from companiond.sim.runner import SimOptions, run_cli

    try:
        errors = InstrumentFaults(
            wheel_long_scale=args.wheel_long_scale,
            wheel_long_offset_m_s=args.wheel_long_offset,
            wheel_trans_scale=args.wheel_trans_scale,
            wheel_trans_offset_m_s=args.wheel_trans_offset,
            wind_angle_offset_deg=args.wind_angle_offset,
            wind_speed_factor=args.wind_speed_factor,
            wheel_fouling_per_hour=args.wheel_fouling_per_hour,
        )
        options = SimOptions(
            mavlink=args.mavlink,
            origin=args.origin,
            heading_deg=args.heading,
            wind_m_s=args.wind,
            wind_from_deg=args.wind_from,
            current_m_s=args.current,
            current_to_deg=args.current_to,
            gusts=not args.no_gusts,
            gust_rel=args.gust,
            uniform_current=args.uniform_current,
            current_variation=args.current_variation,
            current_turn_deg=args.current_turn,
            steady_current=args.steady_current,
            current_scale=args.current_scale,
            seed=args.seed,
            rate_hz=args.rate,
            serial_link=args.serial_link,
            truth=args.truth,
            corrupt_rate=args.corrupt_rate,
            dropout_every_s=args.dropout_every,
            dropout_s=args.dropout_s,
            gps_sigma_m=args.gps_sigma,
            mwv_unit=args.mwv_unit,
            control=args.control,
            battery_drain_pct_per_min=args.battery_drain_pct_per_min,
            shallow=tuple(args.shallow),
            fence_action=args.fence_action,
            offboard_contract=args.offboard_contract,
            drive=args.drive,
            instrument_faults=errors,
        )
    except ValueError as exc:
        print(f"companiond sim: {exc}", file=sys.stderr)
        return 2
    return run_cli(options)


def _lat_lon(text: str) -> tuple[float, float]:
    try:
        lat_s, lon_s = text.split(",")
        return float(lat_s), float(lon_s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON in degrees, got {text!r}") from None


def _shallow(text: str) -> tuple[float, float, float, float]:
    try:
        lat, lon, radius, depth = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected LAT,LON,RADIUS_M,DEPTH_M, got {text!r}"
        ) from None
    return lat, lon, radius, depth


def _add_instrument_faults(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "instrument errors", "what the wheels and the anemometer read, given the truth"
    )
    g.add_argument("--wheel-long-scale", type=float, default=1.0, help="longitudinal wheel ×")
    g.add_argument("--wheel-long-offset", type=float, default=0.0, help="... + offset, m/s")
    g.add_argument("--wheel-trans-scale", type=float, default=1.0, help="transverse wheel ×")
    g.add_argument("--wheel-trans-offset", type=float, default=0.0, help="... + offset, m/s")
    g.add_argument("--wind-angle-offset", type=float, default=0.0, help="MWV angle + this, deg")
    g.add_argument("--wind-speed-factor", type=float, default=1.0, help="MWV speed × this")
    g.add_argument(
        "--wheel-fouling-per-hour",
        type=float,
        default=0.0,
        help="share of both wheels' scale lost per hour (fouling)",
    )


def _add_sim(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "sim",
        help="run the PX4-like simulated boat (MAVLink + NMEA instruments)",
        description="A simulated jet-kayak with a PX4-like autopilot. Prints 'MAVLink: ADDR', "
        "'NMEA serial: PATH' and 'ready'. SIGINT/SIGTERM stop it; SIGUSR1 toggles the "
        "MAVLink link off/on (simulated radio loss).",
    )
    p.add_argument("--mavlink", default="udpout:127.0.0.1:14540", help="pymavlink address")
    p.add_argument("--origin", type=_lat_lon, default=(34.05, -81.21), help="LAT,LON of start")
    p.add_argument("--heading", type=float, default=0.0, help="initial heading, degrees")
    p.add_argument("--wind", type=float, default=0.0, help="mean wind speed, m/s")
    p.add_argument("--wind-from", type=float, default=0.0, help="wind direction (from), deg")
    p.add_argument("--current", type=float, default=0.0, help="mean current speed, m/s")
    p.add_argument("--current-to", type=float, default=0.0, help="current set (to), degrees")
    p.add_argument("--no-gusts", action="store_true", help="a steady wind")
    p.add_argument(
        "--gust", type=float, default=0.15, help="gusts' std of the wind speed, share of mean"
    )
    p.add_argument("--uniform-current", action="store_true", help="no spatial/time variation")
    p.add_argument(
        "--current-variation", type=float, default=0.15, help="current speed variation, ± share"
    )
    p.add_argument("--current-turn", type=float, default=10.0, help="current set variation, ± °")
    p.add_argument("--steady-current", action="store_true", help="spatial variation only")
    p.add_argument(
        "--current-scale", type=float, default=1.0, help="× its wavelengths (80-300 m at 1)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of every random process")
    p.add_argument("--rate", type=float, default=50.0, help="integration rate, Hz (>= 50)")
    p.add_argument("--serial-link", type=Path, help="also make a symlink to the NMEA pty here")
    p.add_argument("--truth", type=Path, help="append ground truth (JSON lines) to this file")
    p.add_argument("--corrupt-rate", type=float, default=0.0, help="fraction of bad NMEA lines")
    p.add_argument("--dropout-every", type=float, default=0.0, help="instrument silence period")
    p.add_argument("--dropout-s", type=float, default=0.0, help="length of each silence, s")
    p.add_argument("--gps-sigma", type=float, default=0.3, help="GPS error (random walk), m")
    p.add_argument("--mwv-unit", choices=("N", "M"), default="N", help="MWV speed: knots or m/s")
    _add_instrument_faults(p)
    p.add_argument("--control", type=Path, help="Unix socket for live fault requests (JSON)")
    p.add_argument(
        "--battery-drain-pct-per-min", type=float, default=0.0, help="battery drain, %%/min"
    )
    p.add_argument(
        "--shallow",
        type=_shallow,
        action="append",
        default=[],
        metavar="LAT,LON,R,D",
        help="a shallow patch: depth D m within R m of LAT,LON (repeatable)",
    )
    p.add_argument(
        "--fence-action", choices=("warn", "hold"), default="warn", help="on a fence breach"
    )
    p.add_argument(
        "--offboard-contract",
        choices=("px4", "feed_forward"),
        default="px4",
        help="how OFFBOARD reads setpoints: as PX4 main's rover (a speed sent with a position "
        "is ignored), or the old reading that flies it (for comparison only)",
    )
    p.add_argument(
        "--drive",
        choices=("ackermann", "differential"),
        default="ackermann",
        help="PX4's rover kind: a differential one also flies yaw and yaw-rate setpoints",
    )
    p.set_defaults(handler=_cmd_sim)


def _cmd_run(args: argparse.Namespace) -> int:
    from companiond.boat.daemon import run
    from companiond.config import ConfigError, load_settings

    try:
        settings = load_settings(args.config)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    return run(settings)


def _add_run(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "run",
        help="run the daemon: fly missions commanded over MQTT (systemd Type=notify)",
        description="Run companiond on the boat: vehicle, instruments, control loop, recorder "
        "and MQTT. SIGTERM/SIGINT leave offboard for HOLD, publish offline, flush and exit 0.",
    )
    p.add_argument("--config", type=Path, required=True, help="the TOML configuration file")
    p.set_defaults(handler=_cmd_run)


def _cmd_demo(args: argparse.Namespace) -> int:
    import asyncio

    from companiond.analysis.demo import DemoOptions, default_out_dir, run_demo

    try:
        opts = DemoOptions(
            out=args.out or default_out_dir(),
            quick=args.quick,
            mode=args.mode,
            wind=args.wind,
            wind_from=args.wind_from,
            current=args.current,
            current_to=args.current_to,
            seed=args.seed,
            forcemap=args.forcemap,
        )
    except ValueError as exc:
        print(f"demo: {exc}", file=sys.stderr)
        return 2
    try:
        log_path = demo_log_to_file(opts.out, verbose=args.verbose)
    except OSError as exc:
        print(f"demo: cannot write its log in {opts.out}: {exc}", file=sys.stderr)
        return 1
    print(f"demo: the whole log goes to {log_path}", flush=True)
    try:
        return asyncio.run(run_demo(opts))
    except KeyboardInterrupt:  # a second Ctrl-C while stopping
        return 130
    except (RuntimeError, OSError) as exc:  # a process that would not start, a full disk
        print(f"demo: {exc}", file=sys.stderr)
        return 1


def demo_log_to_file(out: Path, *, verbose: int) -> Path:
    """Send the whole log to `out/demo.log`; keep only warnings on the terminal (unless -v).

    The daemon and the sims log a line per leg: on the terminal they would break up the
    display that is redrawn in place, and the report links the file instead.
    """
    out.mkdir(parents=True, exist_ok=True)
    path = out / "demo.log"
    root = logging.getLogger()
    file_handler = logging.FileHandler(path, encoding="utf-8")
    file_handler.setFormatter(
        logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    )
    file_handler.setLevel(logging.DEBUG if verbose > 0 else logging.INFO)
    if verbose == 0:
        for handler in root.handlers:
            handler.setLevel(logging.WARNING)
    root.addHandler(file_handler)
    return path


def _add_demo(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "demo",
        help="fly one planned survey twice: the autopilot alone against companiond",
        description="Plan a survey of a pond with an island, start an MQTT broker (mosquitto "
        "if on the PATH, else an embedded one) and two simulated boats in the same weather: "
        "one flies the survey as a PX4 mission, the other through the daemon, sent over MQTT. "
        "Writes a report folder with index.html. With --forcemap a third boat flies predictive "
        "mode. Ctrl-C holds every boat and stops everything.",
    )
    p.add_argument("--out", type=Path, default=None, help="output folder (default out/demo-…)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="a small pond: about 1.5 minutes (the default pond: about 5.5)",
    )
    p.add_argument(
        "--forcemap",
        type=Path,
        default=None,
        help="a force map (`companiond train forcemap`): a third boat flies predictive mode",
    )
    p.add_argument(
        "--mode", choices=["off", "reactive"], default="reactive", help="companiond's boat"
    )
    p.add_argument("--wind", type=float, default=7.0, help="mean wind, m/s")
    p.add_argument("--wind-from", type=float, default=45.0, help="where the wind blows from, °")
    p.add_argument("--current", type=float, default=0.5, help="mean current, m/s")
    p.add_argument("--current-to", type=float, default=90.0, help="where the current flows, °")
    p.add_argument("--seed", type=int, default=1)
    p.set_defaults(handler=_cmd_demo)


def _cmd_fly(args: argparse.Namespace) -> int:
    from companiond.boat.flycmd import run_fly_command

    return run_fly_command(
        args.config,
        args.waypoints,
        mode=args.mode,
        speed_m_s=args.speed,
        timeout_s=args.timeout,
        skip_m=args.skip_m,
    )


def _add_fly(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("fly", help="fly one mission from a waypoint file, then hold")
    p.add_argument("--config", type=Path, required=True, help="the TOML configuration")
    p.add_argument(
        "--waypoints",
        type=Path,
        required=True,
        help='JSON: [[lat, lon], ...], [{"lat":…, "lon":…}, ...] or {"waypoints": […], '
        '"speed_m_s": 3}',
    )
    p.add_argument(
        "--mode", choices=["off", "reactive", "predictive", "shadow"], help="control mode"
    )
    p.add_argument("--speed", type=float, help="cruise speed, m/s (default from config/file)")
    p.add_argument("--timeout", type=float, help="abort (and hold) after this many seconds")
    p.add_argument("--skip-m", type=float, default=0.0, help="skip N m after turns in the report")
    p.set_defaults(handler=_cmd_fly)


def _cmd_nmea_record(args: argparse.Namespace) -> int:
    from companiond.sensors.tool import cmd_record

    return cmd_record(args)


def _cmd_nmea_replay(args: argparse.Namespace) -> int:
    from companiond.sensors.tool import cmd_replay

    return cmd_replay(args)


def _add_nmea(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("nmea", help="record NMEA instruments to a log, or replay a log")
    nsub = p.add_subparsers(dest="nmea_cmd", required=True)
    rec = nsub.add_parser("record", help="record every line of the instrument ports")
    rec.add_argument("--config", type=Path, help="config file (its [[sensors]] are recorded)")
    rec.add_argument("--port", help="a device path or pyserial URL, instead of or besides --config")
    rec.add_argument("--name", default="nmea", help="port name for --port (default: nmea)")
    rec.add_argument("--baudrate", type=int, default=4800, help="baud rate for --port")
    rec.add_argument("--out", type=Path, required=True, help="log file to append to")
    rec.add_argument("--seconds", type=float, default=None, help="stop after this long")
    rec.add_argument("--print", action="store_true", help="also print readings as JSON lines")
    rec.set_defaults(handler=_cmd_nmea_record)
    rep = nsub.add_parser("replay", help="parse a recorded log and print readings as JSON")
    rep.add_argument("log", type=Path)
    rep.add_argument("--speed", type=float, default=1.0, help="× real time (default 1)")
    rep.add_argument("--fast", action="store_true", help="as fast as possible")
    rep.add_argument("--repeat", action="store_true", help="loop forever")
    rep.set_defaults(handler=_cmd_nmea_replay)


# -- force maps (train forcemap, plot forcemap, query forcemap) ---------------------------------


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _cmd_train_forcemap(args: argparse.Namespace) -> int:
    import json

    from companiond.maps.forcefit import train_from_logs
    from companiond.maps.forcemap import ForceMapError, MapParams
    from companiond.samplelog import RecorderError

    try:
        params = MapParams(
            max_inducing=args.max_inducing, reach_m=args.reach_m, hyper_subset=args.hyper_subset
        )
        _, report = train_from_logs(
            args.logs, args.output, params=params, min_sog_m_s=args.min_sog, progress=_progress
        )
    except (ForceMapError, RecorderError, ValueError) as exc:
        print(f"train forcemap: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report.as_dict()))
        return 0
    for name, f in report.fields.items():
        if "absent" in f:
            print(f"{name}: absent ({f['absent']})")
            continue
        rn, re_ = f["holdout_rmse_north_m_s"], f["holdout_rmse_east_m_s"]
        held = "n/a" if rn is None else f"north {rn:.3f}, east {re_:.3f} m/s"
        print(
            f"{name}: {f['n_samples']} samples, length scale {f['length_scale_m']:.0f} m, "
            f"held-out RMSE {held}"
        )
    print(f"{report.n_inducing} inducing points, {report.seconds:.1f} s -> {args.output}")
    return 0


def _add_train_forcemap(tsub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    fm = tsub.add_parser("forcemap", help="fit a wind and current force map from recorded runs")
    fm.add_argument("logs", nargs="+", type=Path, help="recorder log files or directories")
    fm.add_argument("-o", "--output", type=Path, required=True, help="the .skops file to write")
    fm.add_argument("--min-sog", type=float, default=0.5, help="skip samples slower (m/s)")
    fm.add_argument("--reach-m", type=float, default=25.0, help="how far from data the map counts")
    fm.add_argument("--max-inducing", type=int, default=400, help="cap on inducing points")
    fm.add_argument("--hyper-subset", type=int, default=1000, help="samples the kernel is fit on")
    fm.add_argument("--json", action="store_true", help="machine-readable report")
    fm.set_defaults(handler=_cmd_train_forcemap)


def _cmd_plot_forcemap(args: argparse.Namespace) -> int:
    from companiond.boat.flycmd import read_waypoints
    from companiond.control.mission import MissionError
    from companiond.maps.forcemap import ForceMapError, load_forcemap, plot_forcemap

    try:
        fmap = load_forcemap(args.file)
        plan = read_waypoints(args.plan)[0] if args.plan is not None else None
        plot_forcemap(fmap, args.output, plan=plan, show_track=not args.no_track)
    except (ForceMapError, MissionError, OSError) as exc:
        print(f"plot forcemap: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.output}")
    return 0


def _add_plot(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("plot", help="draw models into images")
    psub = p.add_subparsers(dest="plot_cmd", required=True)
    fm = psub.add_parser("forcemap", help="speed, direction and std of a force map")
    fm.add_argument("file", type=Path, help="the .skops force map")
    fm.add_argument("-o", "--output", type=Path, required=True, help="the PNG to write")
    fm.add_argument("--plan", type=Path, help="waypoints JSON (as for `fly`) drawn over it")
    fm.add_argument("--no-track", action="store_true", help="do not draw the training track")
    fm.set_defaults(handler=_cmd_plot_forcemap)


def _cmd_query_forcemap(args: argparse.Namespace) -> int:
    import json

    from companiond.maps.forcemap import ForceMapError, load_forcemap, query_points

    try:
        rows = query_points(load_forcemap(args.file), args.points)
    except ForceMapError as exc:
        print(f"query forcemap: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rows))
        return 0
    print(
        f"{'lat':>11} {'lon':>12} inside {'field':8} {'N m/s':>7} {'E m/s':>7} {'±N':>6} {'±E':>6}"
    )
    for r in rows:
        for name in ("wind", "current"):
            f = r[name]
            if f is None:
                continue
            print(
                f"{r['lat']:11.6f} {r['lon']:12.6f} {('yes' if r['inside'] else 'no'):6} "
                f"{name:8} {f['north_m_s']:7.2f} {f['east_m_s']:7.2f} "
                f"{f['north_std_m_s']:6.2f} {f['east_std_m_s']:6.2f}"
            )
    return 0


def _add_query(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("query", help="ask a model for values")
    qsub = p.add_subparsers(dest="query_cmd", required=True)
    fm = qsub.add_parser("forcemap", help="wind and current (toward, m/s) and std at points")
    fm.add_argument("file", type=Path, help="the .skops force map")
    fm.add_argument("points", nargs="+", type=_lat_lon, metavar="LAT,LON")
    fm.add_argument("--json", action="store_true", help="a JSON list, one object per point")
    fm.set_defaults(handler=_cmd_query_forcemap)


def _survey_run(args: argparse.Namespace) -> SurveyRun:
    from companiond.coverage.command import SurveyRun

    return SurveyRun(
        water=args.water,
        out=args.output,
        spacing=args.spacing,
        margin=args.margin,
        starts=args.start or [],
        speed=args.speed,
        swath=args.swath,
        plot=args.plot,
        as_json=args.json,
    )


def _cmd_plan_lake(args: argparse.Namespace) -> int:
    from companiond.coverage.command import BeamSpacing, run_lake

    beam = None
    if args.beam_deg is not None or args.depth is not None or args.depth_map is not None:
        beam = BeamSpacing(
            beam_deg=25.0 if args.beam_deg is None else args.beam_deg,
            depth_m=args.depth,
            depth_map=args.depth_map,
            full_coverage=args.full_coverage,
            overlap=args.overlap,
        )
    return run_lake(
        _survey_run(args),
        angle=args.angle,
        turn_radius=args.turn_radius,
        boats=args.boats,
        split=args.split,
        config=args.config,
        beam=beam,
        overshoot=args.overshoot,
    )


def _cmd_plan_river(args: argparse.Namespace) -> int:
    from companiond.coverage.command import run_river

    return run_river(
        _survey_run(args),
        centreline=args.centreline,
        banks=args.banks,
        pattern=args.pattern,
        zigzag_step=args.zigzag_step,
        current_to=args.current_to,
        current=args.current,
        turn_radius=args.turn_radius,
        config=args.config,
        overshoot=args.overshoot,
    )


def _cmd_plan_calibration(args: argparse.Namespace) -> int:
    from companiond.coverage.command import run_calibration

    return run_calibration(
        at=args.at,
        leg_m=args.leg,
        force_from=args.force_from,
        speed=args.speed,
        out=args.output,
        as_json=args.json,
    )


def _angle(text: str) -> float | None:
    if text.strip().lower() == "auto":
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected degrees or 'auto', got {text!r}") from None


def _plan_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("water", type=Path, help="GeoJSON (lon/lat) Polygon/MultiPolygon of the water")
    p.add_argument("--spacing", type=float, help="lane spacing, m (swath - overlap)")
    p.add_argument("--margin", type=float, default=0.0, help="keep this far from shore, m")
    p.add_argument("--start", type=_lat_lon, action="append", help="LAT,LON (once, or per boat)")
    p.add_argument("--speed", type=float, default=3.0, help="boat speed for the times, m/s")
    p.add_argument("--swath", type=float, help="sensor swath for the coverage figure, m")
    p.add_argument("-o", "--output", type=Path, required=True, help="OUT.plan|.geojson|.json")
    p.add_argument("--plot", type=Path, help="draw the plan into a PNG")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")


def _plan_turns(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--turn-radius", type=float, default=None, help="boat's turning radius, m (default: 0)"
    )
    p.add_argument(
        "--config",
        type=Path,
        help="daemon config: the turn radius is --speed over its [autopilot] yaw rate limit",
    )
    p.add_argument(
        "--overshoot",
        type=float,
        default=None,
        help="how far the boat runs on past a sharp corner before it turns, m (default: "
        "--speed times the config's [autopilot] turn_lag_s, 1.5 s without --config)",
    )


def _add_plan(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("plan", help="plan coverage surveys (lake, river) and calibration legs")
    psub = p.add_subparsers(dest="plan_cmd", required=True)
    lake = psub.add_parser("lake", help="boustrophedon coverage of a lake with islands")
    _plan_common(lake)
    lake.add_argument("--angle", type=_angle, default=None, help="lane heading, deg, or auto")
    _plan_turns(lake)
    lake.add_argument("--boats", type=int, default=1, help="split the survey across K boats")
    lake.add_argument("--split", choices=("path", "area"), default="path", help="how to split")
    lake.add_argument("--beam-deg", type=float, help="sonar beam width, deg (default 25)")
    depth = lake.add_mutually_exclusive_group()
    depth.add_argument("--depth", type=float, help="the depth the spacing is chosen for, m")
    depth.add_argument("--depth-map", type=Path, help="a `survey grid` GeoTIFF of this water")
    lake.add_argument(
        "--full-coverage",
        action="store_true",
        help="lanes the footprint's width apart (default: IHO S-44's 3 x mean depth, <= 25 m)",
    )
    lake.add_argument("--overlap", type=float, default=0.1, help="full coverage: lane overlap")
    lake.set_defaults(handler=_cmd_plan_lake)
    river = psub.add_parser("river", help="river patterns: L (along), T (across), Z (zig-zag)")
    _plan_common(river)
    _plan_turns(river)  # a turn radius flies the route for its figures (the route is as without)
    line = river.add_mutually_exclusive_group(required=True)
    line.add_argument("--centreline", type=Path, help="GeoJSON LineString along the river")
    line.add_argument("--banks", type=Path, help="GeoJSON with the two bank LineStrings")
    river.add_argument("--pattern", choices=("L", "T", "Z"), required=True)
    river.add_argument("--zigzag-step", type=float, help="Z: distance between bank hits, m")
    river.add_argument("--current-to", type=float, help="where the current flows, degrees")
    river.add_argument("--current", type=float, default=0.0, help="current speed, m/s")
    river.set_defaults(handler=_cmd_plan_river)
    cal = psub.add_parser("calibration", help="legs at 45° steps to the force, for training")
    cal.add_argument("--at", type=_lat_lon, required=True, help="LAT,LON of the centre")
    cal.add_argument("--leg", type=float, required=True, help="length of each leg, m")
    cal.add_argument("--force-from", type=float, required=True, help="force from, degrees")
    cal.add_argument("--speed", type=float, default=3.0, help="boat speed, m/s")
    cal.add_argument("-o", "--output", type=Path, required=True, help="OUT.plan|.geojson|.json")
    cal.add_argument("--json", action="store_true", help="print the figures as JSON")
    cal.set_defaults(handler=_cmd_plan_calibration)


def _cmd_dashboard(args: argparse.Namespace) -> int:
    from companiond.dashboard.server import DashboardError, DashboardServer

    try:
        server = DashboardServer(args.host, args.port, args.broker, args.topic_root, args.forcemap)
    except DashboardError as exc:
        print(exc, file=sys.stderr)
        return 2
    broker = args.broker or "ws://<this host>:9001"
    print(f"dashboard: {server.url} (broker {broker}); Ctrl-C stops", flush=True)
    try:
        server.serve_forever()
    finally:
        server.close()
    return 0


def _add_dashboard(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("dashboard", help="serve the live shore page (MQTT over WebSockets)")
    p.add_argument(
        "--broker",
        help="the broker's WebSocket URL, ws://HOST:PORT (default: the page's host, 9001)",
    )
    p.add_argument("--port", type=int, default=8080, help="HTTP port of the page (default 8080)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    p.add_argument(
        "--topic-root", default="companiond", help="MQTT topic root (default companiond)"
    )
    p.add_argument("--forcemap", type=Path, help="a .skops force map to draw as a layer")
    p.set_defaults(handler=_cmd_dashboard)


def _survey_inputs(args: argparse.Namespace) -> Any:
    from dataclasses import replace

    from companiond.config import ConfigError, SurveyConfig, load_settings
    from companiond.survey.soundings import params_from_config

    cfg = SurveyConfig()
    if args.config is not None:
        try:
            cfg = load_settings(args.config).survey
        except ConfigError as exc:
            print(f"survey: --config {args.config}: {exc}", file=sys.stderr)
            raise SystemExit(2) from None
    params = params_from_config(cfg)
    changes = {
        k: v
        for k, v in (
            ("draft_m", args.draft),
            ("latency_s", args.latency),
            ("water_level_m", args.water_level),
            ("water_level_csv", args.water_level_csv),
        )
        if v is not None
    }
    from companiond.survey.command import Inputs
    from companiond.survey.footprint import check_beam
    from companiond.survey.soundings import SurveyError

    beam = args.beam_deg if args.beam_deg is not None else cfg.beam_deg
    try:
        check_beam(beam)
        params = replace(params, **changes)
    except (SurveyError, ValueError) as exc:
        print(f"survey: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    return Inputs(
        logs=args.logs,
        params=params,
        beam_deg=beam,
        water=args.water,
        min_holiday_m2=cfg.min_holiday_m2,
    )


def _cmd_survey_grid(args: argparse.Namespace) -> int:
    from companiond.survey.command import run_grid

    return run_grid(
        _survey_inputs(args),
        cell=args.cell,
        out=args.output,
        contours=args.contours,
        xyz=args.xyz,
        png=args.png,
        as_json=args.json,
        sentences=args.sentences,
    )


def _cmd_survey_gaps(args: argparse.Namespace) -> int:
    from companiond.survey.command import run_gaps

    return run_gaps(
        _survey_inputs(args),
        out=args.output,
        holidays_out=args.holidays,
        flown_plan=args.plan,
        cell=args.cell,
        min_area=args.min_area,
        min_count=args.min_count,
        margin=args.margin,
        turn_radius=args.turn_radius,
        speed=args.speed,
        start=args.start,
        as_json=args.json,
    )


def _survey_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG", help="sample log files or dirs")
    p.add_argument("--config", type=Path, help="daemon config: its [survey] section")
    p.add_argument("--beam-deg", type=float, help="sonar beam width, deg (default [survey] 25)")
    p.add_argument("--draft", type=float, help="transducer draft where DPT gives none, m")
    p.add_argument("--latency", type=float, help="sonar latency, s")
    p.add_argument("--water-level", type=float, help="water surface above the datum, m")
    p.add_argument("--water-level-csv", type=Path, help="gauge series: unix time, level m")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def _add_survey(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("survey", help="the survey's product: bathymetric grid, holidays, re-fly")
    ssub = p.add_subparsers(dest="survey_cmd", required=True)
    g = ssub.add_parser("grid", help="a bathymetric GeoTIFF (depth, std, count, TVU)")
    _survey_common(g)
    g.add_argument("--cell", type=float, default=1.0, help="grid cell, m (default 1)")
    g.add_argument("-o", "--output", type=Path, required=True, help="OUT.tif")
    g.add_argument("--water", type=Path, help="GeoJSON of the water: coverage, shore on the map")
    g.add_argument("--contours", type=float, help="isobaths every STEP m, to OUT.contours.geojson")
    g.add_argument("--xyz", type=Path, help="the accepted soundings as CSV")
    g.add_argument("--png", type=Path, help="a map of the grid")
    g.add_argument("--sentences", type=Path, help="the other sentences (MTW …) as CSV")
    g.set_defaults(handler=_cmd_survey_grid)
    h = ssub.add_parser("gaps", help="holidays and a re-fly plan that covers them")
    _survey_common(h)
    h.add_argument("--water", type=Path, required=True, help="GeoJSON of the water")
    h.add_argument("--plan", type=Path, help="the flown .plan (checked against the water)")
    h.add_argument("-o", "--output", type=Path, required=True, help="REFLY.plan|.geojson|.json")
    h.add_argument("--holidays", type=Path, help="the holidays as GeoJSON polygons")
    h.add_argument("--cell", type=float, default=0.5, help="coverage raster cell, m")
    h.add_argument(
        "--min-area", type=float, help="smaller holidays: listed, m² (default [survey] 2)"
    )
    h.add_argument(
        "--min-count", type=int, default=1, help="soundings a cell needs to count as swept"
    )
    h.add_argument("--margin", type=float, default=0.0, help="keep this far from shore, m")
    h.add_argument("--turn-radius", type=float, default=0.0, help="boat's turning radius, m")
    h.add_argument("--speed", type=float, default=3.0, help="re-fly speed, m/s")
    h.add_argument("--start", type=_lat_lon, help="LAT,LON to start from (default: the last fix)")
    h.set_defaults(handler=_cmd_survey_gaps)


def _cmd_fleet_run(args: argparse.Namespace) -> int:
    from companiond.fleet.command import FleetRun, run_command

    return run_command(
        FleetRun(
            boats=args.boats.split(","),
            water=args.water,
            plan=args.plan,
            config=args.config,
            survey=args.survey,
            split=args.split,
            spacing=args.spacing,
            margin=args.margin,
            angle=args.angle,
            turn_radius=args.turn_radius,
            starts=args.start or (),
            speed=args.speed,
            swath=args.swath,
            summary=args.summary,
            view=not args.no_view,
            forcemap_out=args.forcemap_out,
            logs=args.logs or (),
            send_forcemap=args.send_forcemap,
            forcemap=args.forcemap,
        )
    )


def _cmd_fleet_forcemap(args: argparse.Namespace) -> int:
    import asyncio
    import json

    from companiond.config import ConfigError, load_settings
    from companiond.fleet.forcemap import send_forcemap, train_shared
    from companiond.fleet.model import FleetError

    def say(msg: str) -> None:
        print(f"fleet forcemap: {msg}", file=sys.stderr, flush=True)

    try:
        settings = load_settings(args.config)
        report = train_shared(args.logs, args.output, progress=say)
        if args.send:
            boats = [b for b in (args.send or "").split(",") if b]
            report["sent"] = asyncio.run(
                send_forcemap(args.output, boats, settings.mqtt, settings.fleet)
            )
    except (ConfigError, FleetError) as exc:
        print(f"fleet forcemap: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report, default=str))
    sent = report.get("sent", {})
    return 0 if all(r.get("ok") for r in sent.values()) else 1


def _add_fleet(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("fleet", help="the shore supervisor of several boats (docs/fleet.md)")
    fsub = p.add_subparsers(dest="fleet_cmd", required=True)
    run = fsub.add_parser(
        "run",
        help="split a survey across boats, dispatch, follow and re-plan it over MQTT",
        description="Split the survey (as `plan lake` does) or read a split plan, send each "
        "boat its piece with mission.start, follow them, move a failed boat's lanes to the "
        "others, keep them apart, and end when every lane is done.",
    )
    run.add_argument("water", type=Path, nargs="?", help="GeoJSON (lon/lat) of the water")
    run.add_argument("--boats", required=True, help="the boats' vehicle ids: ID,ID,...")
    run.add_argument("--plan", type=Path, help="a split plan (plan lake -o OUT.geojson) instead")
    run.add_argument("--config", type=Path, help="shore config: [mqtt] broker, [fleet] limits")
    run.add_argument("--survey", help="the survey's name in its topics (default: the file's)")
    run.add_argument("--split", choices=("path", "area"), default="path", help="how to split")
    run.add_argument("--spacing", type=float, help="lane spacing, m")
    run.add_argument("--margin", type=float, default=0.0, help="keep this far from shore, m")
    run.add_argument("--angle", type=_angle, default=None, help="lane heading, deg, or auto")
    run.add_argument("--turn-radius", type=float, default=0.0, help="the boats' turn radius, m")
    run.add_argument("--start", type=_lat_lon, action="append", help="LAT,LON (once, or per boat)")
    run.add_argument("--speed", type=float, default=3.0, help="survey speed, m/s")
    run.add_argument("--swath", type=float, help="sensor swath for the coverage figure, m")
    run.add_argument("--summary", type=Path, help="where the summary JSON goes")
    run.add_argument("--no-view", action="store_true", help="no live view, only events")
    run.add_argument("--forcemap-out", type=Path, help="at the end, train a shared force map")
    run.add_argument("--logs", type=Path, action="append", help="the boats' recorder logs")
    run.add_argument("--send-forcemap", action="store_true", help="send it (forcemap.set)")
    run.add_argument(
        "--forcemap", type=Path, help="a force map: re-plans balance against its current"
    )
    run.set_defaults(handler=_cmd_fleet_run)
    fm = fsub.add_parser(
        "forcemap", help="train one force map from every boat's logs; send it (forcemap.set)"
    )
    fm.add_argument("logs", nargs="+", type=Path, help="the boats' recorder logs (files or dirs)")
    fm.add_argument("-o", "--output", type=Path, required=True, help="the .skops file to write")
    fm.add_argument("--send", metavar="ID,ID,...", help="send it to these boats")
    fm.add_argument("--config", type=Path, help="shore config: [mqtt] broker")
    fm.set_defaults(handler=_cmd_fleet_forcemap)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="companiond",
        description="Companion-computer daemon that corrects a small boat's path for wind "
        "and current.",
    )
    parser.add_argument("--version", action="version", version=f"companiond {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_config(sub)
    _add_evaluate(sub)
    _add_fly(sub)
    _add_train(sub)
    _add_vehicle(sub)
    _add_calibrate(sub)
    _add_fleet(sub)
    _add_sim(sub)
    _add_run(sub)
    _add_demo(sub)
    _add_nmea(sub)
    _add_plot(sub)
    _add_query(sub)
    _add_plan(sub)
    _add_dashboard(sub)
    _add_survey(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `companiond` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    handler: Handler = args.handler
    try:
        return handler(args)
    except KeyboardInterrupt:
        return 130

"""The daemon's configuration: one TOML file, overridable by COMPANIOND_<SECTION>__<KEY>."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

ControlMode = Literal["off", "reactive", "predictive", "shadow"]
CONTROL_MODES: tuple[ControlMode, ...] = ("off", "reactive", "predictive", "shadow")
# What the failsafe policy may do about a condition (see docs/failsafe.md).
FailsafeAction = Literal["continue", "station_keep", "hold", "rtl"]
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class ConfigError(ValueError):
    """A configuration file or override that cannot be used; the message names each key."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class VehicleConfig(_Section):
    """The autopilot link."""

    connection: str = "udpin://127.0.0.1:14540"
    connect_timeout_s: PositiveFloat = 10.0
    health_timeout_s: PositiveFloat = 15.0
    # How late the control loop may be before the daemon stops offboard itself,
    # since MAVSDK's own 20 Hz resend hides a stalled loop from PX4's failsafe.
    watchdog_margin_s: PositiveFloat = 0.5
    heartbeat_timeout_s: PositiveFloat = 3.0

    @field_validator("connection")
    @classmethod
    def _known_scheme(cls, v: str) -> str:
        schemes = (
            "udpin://",
            "udpout://",
            "udp://",
            "tcpin://",
            "tcpout://",
            "tcp://",
            "serial://",
        )
        if not v.startswith(schemes):
            raise ValueError(f"expected a MAVSDK connection URL starting with one of {schemes}")
        if v.startswith("udpin://:"):
            raise ValueError("udpin:// needs a host, for example udpin://0.0.0.0:14540")
        return v


class SensorConfig(_Section):
    """One serial port carrying NMEA 0183."""

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    port: str = Field(min_length=1, description="a device path or a pyserial URL")
    baudrate: int = Field(default=4800, gt=0)
    # A reading older than this counts as absent.
    max_age_s: PositiveFloat = 3.0
    reconnect_min_s: PositiveFloat = 0.5
    reconnect_max_s: PositiveFloat = 10.0


class CalibrationConfig(_Section):
    """Known corrections of one port's instruments, applied to its raw readings.

    corrected apparent wind angle = raw + wind_angle_offset_deg (clockwise, degrees)
    corrected apparent wind speed = raw × wind_speed_factor
    corrected water speed (each axis) = raw × scale + offset (m/s)
    The defaults change nothing. `companiond calibrate LOG…` estimates them.
    """

    wind_angle_offset_deg: float = Field(default=0.0, ge=-180.0, le=180.0, allow_inf_nan=False)
    wind_speed_factor: float = Field(default=1.0, ge=0.2, le=5.0, allow_inf_nan=False)
    water_longitudinal_scale: float = Field(default=1.0, ge=0.2, le=5.0, allow_inf_nan=False)
    water_longitudinal_offset_m_s: float = Field(default=0.0, ge=-2.0, le=2.0, allow_inf_nan=False)
    water_transverse_scale: float = Field(default=1.0, ge=0.2, le=5.0, allow_inf_nan=False)
    water_transverse_offset_m_s: float = Field(default=0.0, ge=-2.0, le=2.0, allow_inf_nan=False)


class TlsConfig(_Section):
    """TLS for the broker connection."""

    ca_certs: Path | None = None
    certfile: Path | None = None
    keyfile: Path | None = None
    insecure: bool = False


class MqttConfig(_Section):
    """The broker, the topics and the telemetry rate."""

    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = Field(default=1883, gt=0, lt=65536)
    vehicle_id: str = Field(default="jetyak1", min_length=1, pattern=r"^[^/#+\s]+$")
    topic_root: str = Field(default="companiond", min_length=1, pattern=r"^[^#+\s]+$")
    username: str | None = None
    # SecretStr keeps the password out of reprs and logs.
    password: SecretStr | None = None
    tls: TlsConfig | None = None
    protocol: Literal["3.1.1", "5"] = "5"
    keepalive_s: int = Field(default=15, gt=0)
    telemetry_hz: float = Field(default=5.0, ge=0.1, le=50, allow_inf_nan=False)
    max_payload_bytes: int = Field(default=256 * 1024, gt=0)
    # A result's JSON at most (its long texts and lists are cut first, each cut marked);
    # the broker's maximum packet size, when it says one, is kept as well.
    max_result_bytes: int = Field(default=64 * 1024, ge=1024)
    reconnect_min_s: PositiveFloat = 0.5
    reconnect_max_s: PositiveFloat = 30.0
    # Admission of ordinary commands (all but abort, pause, hold): a token bucket per sender
    # (the topic level after `cmd/by/`; one bucket for everything on `cmd` itself) refilled
    # at this rate, holding at most `command_burst`; beyond it a command is answered
    # `rate_limited` at once. All senders together pass a ceiling bucket as well.
    command_rate_hz: float = Field(default=20.0, gt=0, le=10_000, allow_inf_nan=False)
    command_burst: int = Field(default=40, ge=1, le=10_000)
    command_total_rate_hz: float = Field(default=60.0, gt=0, le=10_000, allow_inf_nan=False)
    command_total_burst: int = Field(default=120, ge=1, le=10_000)
    homeassistant_discovery: bool = False
    homeassistant_prefix: str = "homeassistant"

    @model_validator(mode="after")
    def _ceiling_above_one_sender(self) -> MqttConfig:
        # A ceiling one sender can reach would let that sender limit every other one.
        if self.command_total_rate_hz <= self.command_rate_hz:
            raise ValueError(
                f"command_total_rate_hz ({self.command_total_rate_hz:g}) must be above "
                f"command_rate_hz ({self.command_rate_hz:g}): one sender must not fill the "
                "ceiling that all share"
            )
        if self.command_total_burst < self.command_burst:
            raise ValueError(
                f"command_total_burst ({self.command_total_burst}) must be at least "
                f"command_burst ({self.command_burst})"
            )
        return self

    @property
    def prefix(self) -> str:
        """The topic prefix `<root>/<vehicle_id>`."""
        return f"{self.topic_root}/{self.vehicle_id}"


class ControlConfig(_Section):
    """The fixed-rate loop and the feed-forward correction."""

    mode: ControlMode = "reactive"
    # Below 1 Hz the loop could not correct anything in time (and 1e-9 would never tick).
    rate_hz: float = Field(default=10.0, ge=1, le=50, allow_inf_nan=False)
    effect_model: Path | None = None
    forcemap: Path | None = None
    # Time constants of the force estimate's low-pass filters (s): the current's, and the
    # wind's (gusts change the leeway within seconds). Tuned on bench/hull.py's hard weather
    # (1 m/s current varying ±30 % across the water, 10 m/s wind, gust factor 1.5): 2 s and
    # 1 s took its max cross-track error from 2.0 to 1.7 × the reactive calm floor (5 seeds)
    # against 5 s for both; 1.5 s for the current (session 6, 16 seeds) took it from 1.28
    # to 1.23 ×, halved the path over 1 m (1.1 → 0.6 %), and left the paper's weather and
    # the miscalibrated case as they were (1.0 s: 1.24 ×). The sim's wheels have no wave
    # noise: a 3 s swell's orbital velocity passes 30 % through 1.5 s, 23 % through 2 s.
    force_tau_s: PositiveFloat = 1.5
    wind_tau_s: PositiveFloat = 1.0
    # What the instruments' true wind (MWV T, VWT, MWD) is relative to: "water" (computed
    # from a paddle wheel, most instruments) or "ground" (from GNSS). Used only where no
    # apparent wind comes in; see companiond/control/forces.py.
    true_wind_reference: Literal["water", "ground"] = "water"
    # The default effect model's leeway, used until a model is trained (`train effect`):
    # drift per m/s of true wind without a leg direction, and per (m/s)² of apparent wind
    # across the hull along a leg (s/m; see companiond/control/effect.py). 0.0025 was fitted
    # to the simulated hull's sway: a real hull's differs with its windage and draft, and the
    # online adaptation ([adaptive]) or a trained model takes over what it gets wrong.
    leeway_coeff: float = Field(default=0.03, ge=0, lt=1, allow_inf_nan=False)
    apparent_leeway_s_m: float = Field(default=0.0025, ge=0, lt=0.1, allow_inf_nan=False)
    cruise_speed_m_s: PositiveFloat = 3.0
    min_speed_m_s: PositiveFloat = 0.5
    max_speed_m_s: PositiveFloat = 5.0
    max_offset_m: PositiveFloat = 15.0
    lookahead_m: PositiveFloat = 10.0
    acceptance_radius_m: PositiveFloat = 3.0
    # Control off follows the leg's line (the plain carrot, less the crab measured between
    # the GNSS course and the heading: docs/tracking.md, session 8). False: it aims at the
    # leg's end with no loop, as PX4 flies a waypoint alone (the paper's baseline).
    off_follows_line: bool = True
    # Ask PX4 for the speed along the bow where the bow swings off its track (PX4's speed
    # loop holds the ground speed's norm): docs/tracking.md, session 8. False: the speed
    # law's own, over ground.
    speed_along_bow: bool = True

    @model_validator(mode="after")
    def _speeds_ordered(self) -> ControlConfig:
        if not self.min_speed_m_s <= self.cruise_speed_m_s <= self.max_speed_m_s:
            raise ValueError("expected min_speed_m_s <= cruise_speed_m_s <= max_speed_m_s")
        return self


class AdaptiveConfig(_Section):
    """Online adaptation of the effect model (companiond/control/adaptive.py).

    A bounded correction on top of the trained (or default) model, learnt from the drift
    across the heading the boat shows on steady legs; it flies only while it predicts
    better than the model it corrects.
    """

    enabled: bool = True
    # Memory of the estimate, in accepted one-window observations.
    memory_windows: float = Field(default=120.0, ge=2, le=100_000, allow_inf_nan=False)
    window_s: float = Field(default=1.0, gt=0, le=30, allow_inf_nan=False)
    # How many windows' worth of evidence the prior (no correction) weighs.
    prior_windows: PositiveFloat = 30.0
    # The trust region around the base model: a drift bias (m/s), a gain on the current,
    # and a change of the leeway coefficient (× wind).
    max_bias_m_s: float = Field(default=0.3, gt=0, le=2.0, allow_inf_nan=False)
    max_current_gain: float = Field(default=0.3, gt=0, le=1.0, allow_inf_nan=False)
    max_leeway: float = Field(default=0.03, gt=0, le=0.2, allow_inf_nan=False)
    # Innovation gates: robust sigmas, an absolute ceiling (m/s), the sigma's floor.
    gate_k: PositiveFloat = 4.0
    max_innovation_m_s: PositiveFloat = 0.5
    sigma_floor_m_s: PositiveFloat = 0.03
    # Consecutive refused windows after which the correction is reset to none.
    reset_after: int = Field(default=15, ge=1)
    # A steady window: yaw rate below (rad/s), speed over ground above (m/s), and the
    # current estimate moving less than this over the window (m/s).
    max_yaw_rate_rad_s: PositiveFloat = 0.05
    min_speed_m_s: PositiveFloat = 0.8
    max_force_change_m_s: PositiveFloat = 0.05
    # Accepted windows before the correction may fly; by how much (a fraction) its running
    # squared error over the last `compare_windows` must be below the base model's for it
    # to start flying; it stops when it is worse over the last `stop_windows`.
    min_updates: int = Field(default=40, ge=0)
    compare_windows: float = Field(default=30.0, ge=1, le=10_000, allow_inf_nan=False)
    stop_windows: float = Field(default=5.0, ge=1, le=10_000, allow_inf_nan=False)
    use_margin: float = Field(default=0.2, ge=0.0, lt=1.0, allow_inf_nan=False)


class WheelScaleConfig(_Section):
    """The paddle wheel's scale learnt on the water (companiond/control/wheelscale.py).

    What `[calibration.<port>]` still leaves of the longitudinal wheel's scale, from the
    current being the same on every heading; flown once one turn has made it sure enough,
    within the bounds.
    """

    enabled: bool = True
    # The prior 1σ of the factor around the configured correction.
    prior_std: float = Field(default=0.1, gt=0, le=0.5, allow_inf_nan=False)
    # How fast the current may change under the filter (m/s per √s).
    current_walk_m_s: float = Field(default=0.02, gt=0, le=1.0, allow_inf_nan=False)
    # The factor flies once its 1σ is below this, within [min_scale, max_scale].
    max_std: float = Field(default=0.09, gt=0, le=0.5, allow_inf_nan=False)
    min_scale: float = Field(default=0.8, gt=0.2, lt=1.0, allow_inf_nan=False)
    max_scale: float = Field(default=1.25, gt=1.0, le=3.0, allow_inf_nan=False)


class AutopilotConfig(_Section):
    """What guidance assumes of the autopilot's own tuning (companiond/control/tuning.py).

    Where PX4 has a parameter for it, the value is read from the vehicle on connect and
    flies; these are the fallback when it does not answer, and a difference beyond
    `mismatch_tolerance` is reported in the log and the state.
    """

    read_params: bool = True
    param_timeout_s: float = Field(default=5.0, gt=0, le=60, allow_inf_nan=False)
    # RO_DECEL_LIM: the deceleration PX4 plans towards a position target (m/s²).
    decel_m_s2: PositiveFloat = 0.4
    # RO_YAW_RATE_LIM (deg/s): the turn radius guidance anticipates is cruise speed over it.
    yaw_rate_max_deg_s: float = Field(default=28.65, gt=0, le=720, allow_inf_nan=False)
    # No PX4 parameter: added to the braking distance (m), and the helm's lag in a turn (s).
    brake_margin_m: NonNegFloat = 1.5
    turn_lag_s: NonNegFloat = 1.5
    # A relative difference between this file and the vehicle above which it is reported.
    mismatch_tolerance: float = Field(default=0.1, gt=0, le=10, allow_inf_nan=False)


class MissionConfig(_Section):
    """What a mission may be."""

    max_waypoints: int = Field(default=500, ge=2)
    min_leg_m: PositiveFloat = 0.5
    # Sense checks before arming: the longest leg, the longest mission, and how far the
    # first waypoint may be from the boat (a typo in a coordinate is kilometres off).
    max_leg_m: float = Field(default=5_000.0, gt=0, allow_inf_nan=False)
    max_total_m: float = Field(default=50_000.0, gt=0, allow_inf_nan=False)
    max_start_distance_m: float = Field(default=1_000.0, gt=0, allow_inf_nan=False)
    # Refuse a mission whose corners ask for a tighter turn than this (m), before arming;
    # 0: off (the daemon slows for sharp corners). A survey planned with `companiond plan
    # --turn-radius R` passes at 0.9 R (its arcs are sampled).
    min_turn_radius_m: NonNegFloat = 0.0
    # A leg's end passed (not reached within the acceptance radius) completes the leg only
    # this close to it; farther off, the boat turns back for it.
    pass_distance_m: float = Field(default=10.0, gt=0, allow_inf_nan=False)
    # Whether `mission.start` may arm a disarmed boat; off, a person arms it at the boat.
    allow_remote_arm: bool = True
    # Where a mission in progress is kept, so a restarted daemon can report and resume it.
    # Empty: beside the recorder's logs (`<recorder.dir>/mission-state.json`).
    state_file: Path | None = None
    # Polygon of [lat, lon] vertices; missions must stay inside. Empty means no fence.
    geofence: list[tuple[float, float]] = Field(default_factory=list)

    @field_validator("geofence")
    @classmethod
    def _fence_ok(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if v and len(v) < 3:
            raise ValueError("a geofence needs at least 3 [lat, lon] vertices")
        for lat, lon in v:
            if not (math.isfinite(lat) and math.isfinite(lon)):
                raise ValueError("geofence vertices must be finite")
            if not (-90 <= lat <= 90 and -180 <= lon <= 180):
                raise ValueError(f"geofence vertex [{lat}, {lon}] is out of range")
        if v:
            from companiond.fence import Fence, FenceError

            try:
                Fence(v)
            except FenceError as exc:
                raise ValueError(str(exc)) from exc
        return v


class FailsafeConfig(_Section):
    """The failsafe policy's thresholds and actions (the table in docs/failsafe.md)."""

    # A position older than this (or not changing while the boat moves) is stale: HOLD.
    max_position_age_s: PositiveFloat = 1.5
    # GNSS horizontal accuracy (PX4's eph, GPS_RAW_INT h_acc) worse than this, or no 3D
    # fix at all, is position_unhealthy at once: HOLD (PX4's own EKF2_REQ_EPH is 3 m).
    max_eph_m: PositiveFloat = 3.0
    # How long a condition must be gone before its action lifts (hysteresis).
    clear_s: NonNegFloat = 2.0
    # Station-keeping: after a pause, at the end of a mission, and on `hold`; then HOLD.
    station_keep_s: NonNegFloat = 120.0
    on_mission_end: Literal["station_keep", "hold"] = "station_keep"
    station_keep_gain: PositiveFloat = 0.15  # 1/s: ground speed asked per metre off
    station_keep_max_speed_m_s: PositiveFloat = 1.0
    station_keep_lead_m: PositiveFloat = 8.0  # how far ahead the carrot is put
    drift_alarm_m: PositiveFloat = 10.0  # drift since holding that raises an alarm
    # The fence: setpoints are clipped this far inside; a boat outside triggers the action.
    fence_margin_m: NonNegFloat = 2.0
    fence_action: FailsafeAction = "hold"
    upload_fence: bool = True  # also give the fence (and a plan's zones) to PX4, its own line
    # The operator (MQTT commands, including ping) silent this long during a mission;
    # 0 turns the check off.
    operator_timeout_s: NonNegFloat = 0.0
    operator_action: FailsafeAction = "station_keep"
    # Battery below this fraction (0..1); 0 turns the check off.
    battery_reserve: float = Field(default=0.15, ge=0.0, lt=1.0, allow_inf_nan=False)
    battery_action: FailsafeAction = "rtl"
    battery_delay_s: NonNegFloat = 5.0  # a voltage sag under load is not an empty battery
    # Water shallower than this under the sonar; 0 turns the check off.
    min_depth_m: NonNegFloat = 0.0
    depth_action: FailsafeAction = "hold"
    depth_delay_s: NonNegFloat = 1.0


class SurveyConfig(_Section):
    """The survey's product: soundings, their flags and the footprint (docs/survey.md)."""

    enabled: bool = True  # record every depth reading as a sounding, keep live coverage
    beam_deg: float = Field(default=25.0, gt=0, lt=180, allow_inf_nan=False)
    draft_m: NonNegFloat = 0.0  # transducer below the waterline where DPT gives no offset
    latency_s: NonNegFloat = 0.0  # the sonar's reading is of this long before its receipt
    max_fix_gap_s: PositiveFloat = 1.0
    max_yaw_rate_deg_s: PositiveFloat = 30.0
    max_xte_m: PositiveFloat = 3.0
    min_speed_m_s: NonNegFloat = 0.3
    max_speed_m_s: PositiveFloat = 5.0
    min_range_m: NonNegFloat = 0.3
    max_range_m: PositiveFloat = 100.0
    water_level_m: float = Field(default=0.0, allow_inf_nan=False)
    water_level_csv: Path | None = None
    # Other sentences recorded with the soundings (three letters, any talker), e.g. MTW.
    sentences: list[str] = Field(default_factory=list)
    coverage_cell_m: PositiveFloat = 1.0  # the live coverage raster
    publish_interval_s: PositiveFloat = 5.0  # the retained `soundings` summary
    min_holiday_m2: NonNegFloat = 2.0

    @field_validator("sentences")
    @classmethod
    def _three_letters(cls, v: list[str]) -> list[str]:
        for name in v:
            if len(name) != 3 or not name.isalpha() or not name.isupper():
                raise ValueError(f"sentence {name!r}: expected three capital letters, e.g. MTW")
        return v


class RecorderConfig(_Section):
    """The sample log."""

    enabled: bool = True
    dir: Path = Path("/var/lib/companiond/logs")
    rotate_bytes: int = Field(default=64 * 1024 * 1024, gt=1024)
    flush_interval_s: float = Field(default=1.0, gt=0, le=1.0)


class FleetConfig(_Section):
    """The shore supervisor of several boats (`companiond fleet run`; docs/fleet.md)."""

    # Two boats closer than this (now, or on their predicted next 25 s): one keeps station.
    min_separation_m: float = Field(default=15.0, ge=0, allow_inf_nan=False)
    # A failed boat's hull (stopped or drifting, not steered) is kept this clear of, beyond
    # where it may be: the passing boat's tracking error (1.5 m), both hulls' half lengths
    # (2 × 1.75 m) and the error of the hull's last fix (1 m). Lanes and transits round it
    # start 5 m beyond (a turn's overshoot, a boat circling its station). docs/fleet.md.
    # 0: failed boats are not kept clear of.
    hull_clearance_m: float = Field(default=6.0, ge=0, allow_inf_nan=False)
    # How fast the water where a failed boat may be grows once it is no longer seen, m/s:
    # its drift with the current and the wind (HOLD does not hold a boat's position). With
    # a force map, its predicted current at the hull when that is faster.
    hull_drift_m_s: float = Field(default=0.1, ge=0, allow_inf_nan=False)
    # How far a boat whose companion died runs on, in seconds of its speed: PX4 flies the
    # last setpoint for COM_OF_LOSS_T (1 s), then HOLDs, and a jet hull with no thrust
    # glides (150 kg kayak from 3 m/s: 18.8 m; 24.6-24.7 m in all, measured). Its braking
    # figures, if longer, win.
    hull_coast_s: float = Field(default=9.0, ge=0, allow_inf_nan=False)
    # The most one boat may be given to fly (its fuel), m; a longer piece is refused.
    max_piece_m: float = Field(default=20_000.0, gt=0, allow_inf_nan=False)
    # A boat held by its failsafe longer than this, or with no progress this long, has
    # failed: its remaining lanes go to the others.
    held_limit_s: PositiveFloat = 60.0
    stuck_s: PositiveFloat = 90.0
    # How long to wait for the boats' retained status and state at the start.
    discover_s: PositiveFloat = 3.0
    # MQTT 5 message expiry of every command (a command queued past it never runs), and
    # how long a mission.start waits for its result before it is sent again (same id).
    command_expiry_s: int = Field(default=20, ge=1)
    answer_s: PositiveFloat = 30.0
    # How often separation and the failure limits are checked, and the view redrawn.
    tick_hz: float = Field(default=2.0, gt=0, le=20, allow_inf_nan=False)
    # The boats' telemetry on an MQTT 3.1.1 connection of its own, read in batches on a
    # thread (companiond/fleet/telemetry.py: a third of the CPU aiomqtt takes). With an
    # [mqtt] username it needs an account of its own (the broker makes a client id its
    # account's name: a second connection of one account takes the first one's over);
    # with a username and no telemetry_username, telemetry comes on the MQTT 5 connection.
    telemetry_connection: bool = True
    telemetry_username: str | None = None
    telemetry_password: SecretStr | None = None


class Settings(BaseSettings):
    """Every section of the configuration."""

    model_config = SettingsConfigDict(
        env_prefix="COMPANIOND_",
        env_nested_delimiter="__",
        extra="forbid",
        frozen=True,
    )

    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    sensors: list[SensorConfig] = Field(default_factory=list)
    mqtt: MqttConfig = Field(default_factory=MqttConfig)
    control: ControlConfig = Field(default_factory=ControlConfig)
    mission: MissionConfig = Field(default_factory=MissionConfig)
    recorder: RecorderConfig = Field(default_factory=RecorderConfig)
    survey: SurveyConfig = Field(default_factory=SurveyConfig)
    failsafe: FailsafeConfig = Field(default_factory=FailsafeConfig)
    adaptive: AdaptiveConfig = Field(default_factory=AdaptiveConfig)
    wheel_scale: WheelScaleConfig = Field(default_factory=WheelScaleConfig)
    autopilot: AutopilotConfig = Field(default_factory=AutopilotConfig)
    fleet: FleetConfig = Field(default_factory=FleetConfig)
    # Instrument corrections by sensor port name: [calibration.<name>] (default: none).
    calibration: dict[str, CalibrationConfig] = Field(default_factory=dict)

    @property
    def mission_state_file(self) -> Path:
        """Where the mission in progress is kept across restarts."""
        if self.mission.state_file is not None:
            return self.mission.state_file
        return self.recorder.dir / "mission-state.json"

    @field_validator("sensors")
    @classmethod
    def _unique_names(cls, v: list[SensorConfig]) -> list[SensorConfig]:
        names = [s.name for s in v]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"sensor names must be unique; repeated: {', '.join(dupes)}")
        return v

    @model_validator(mode="after")
    def _calibrated_ports_exist(self) -> Settings:
        names = {s.name for s in self.sensors}
        stray = sorted(set(self.calibration) - names)
        if stray:
            raise ValueError(
                f"calibration.{stray[0]}: no [[sensors]] entry is named {stray[0]!r} "
                f"(sensor names: {', '.join(sorted(names)) or 'none'})"
            )
        return self

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # The environment wins over the file, which arrives as init kwargs.
        return (env_settings, init_settings)


def _format_errors(err: ValidationError, source: str) -> str:
    lines = [f"{source}: {err.error_count()} problem(s) in the configuration:"]
    for e in err.errors():
        path = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key (check its spelling and its section)"
        lines.append(f"  {path}: {msg}")
    return "\n".join(lines)


def load_settings(path: Path | None = None, **overrides: Any) -> Settings:
    """Read the TOML file (if any), apply env overrides, validate; raise ConfigError."""
    data: dict[str, Any] = {}
    source = str(path) if path is not None else "built-in defaults"
    if path is not None:
        try:
            data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except FileNotFoundError as exc:
            raise ConfigError(f"{path}: no such file") from exc
        except IsADirectoryError as exc:
            raise ConfigError(f"{path}: a directory, not a configuration file") from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(
                f"{path}: not UTF-8 text (byte {exc.start}); save the file as UTF-8"
            ) from exc
        except OSError as exc:
            raise ConfigError(f"{path}: cannot be read: {exc.strerror or exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    data.update(overrides)
    try:
        return Settings(**data)
    except ValidationError as exc:
        raise ConfigError(_format_errors(exc, source)) from exc

"""Parameters: the platform, the gains, the friction models, with the paper's §6 values.

Every value is SI. A TOML file (``--config FILE``) overrides any of them; the
validation error names the key (``controller.K_d``) and what is wrong with it.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Annotated, Literal, get_args

from pydantic import ConfigDict, Field, TypeAdapter, ValidationError
from pydantic.dataclasses import dataclass

from ssmp_ctrl.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

Positive = Annotated[float, Field(gt=0, strict=True, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, strict=True, allow_inf_nan=False)]
PositiveOrInf = Annotated[float, Field(gt=0, strict=True)]  # inf = no limit
_STRICT = ConfigDict(extra="forbid")

# The names a user picks from: each list is defined here once, as the Literal type that
# validates the config; the tuples feed argparse's choices; the factories
# (core.friction.FRICTION_MODELS, core.laws.LAW_CLASSES, core.trajectory.TRAJECTORY_CLASSES,
# runtime.session.make_driver) are checked against them by tests/test_lists.py.
FrictionModel = Literal["coulomb", "paper", "none"]
LawName = Literal["paper", "slip-aware", "baseline"]
DriverName = Literal["generic", "cia402", "odrive"]
FrameSetName = Literal["classic", "packed", "fd"]  # the generic driver's (dbc/ssmp*.dbc)
TrajectoryName = Literal["circle", "square", "smooth-square", "figure8", "line"]
FRICTION_MODEL_NAMES: tuple[str, ...] = get_args(FrictionModel)
LAWS: tuple[str, ...] = get_args(LawName)
DRIVERS: tuple[str, ...] = get_args(DriverName)
FRAME_SETS: tuple[str, ...] = get_args(FrameSetName)
TRAJECTORIES: tuple[str, ...] = get_args(TrajectoryName)


@dataclass(frozen=True, config=_STRICT)
class Platform:
    """Inertial and geometric parameters of §2.1 / §6 (the wheel mass enters only via I_xx)."""

    m_t: Positive = 30.0  # total mass, kg
    I_p: Positive = 11.3335  # platform yaw inertia about Z_p, kg·m²
    I_xx: Positive = 0.0968  # wheel spin inertia, kg·m² (printed value = 2·m_k·r²)
    a: Positive = 0.8  # mass centre to front/rear axle, m
    b: Positive = 0.3  # half track width, m
    r: Positive = 0.127  # wheel radius, m
    g: Positive = 9.81  # gravity, m/s²


@dataclass(frozen=True, config=_STRICT)
class Friction:
    """Ground friction F*: which model, its coefficients and the width of its smooth sign."""

    model: FrictionModel = "coulomb"
    mu: NonNegative = 1.0  # lateral Coulomb coefficient, -
    f_r: NonNegative = 1.0  # rolling-resistance coefficient, -
    sign_width_mps: Positive = 0.01  # sgn(v) ≈ tanh(v / sign_width_mps)


@dataclass(frozen=True, config=_STRICT)
class Baseline:
    """`law = "baseline"` (ssmp_ctrl.core.baseline): law (9) → wheel speeds → per-wheel PI → torque.

    Tuned on the paper's platform (docs/comparison.md, `ssmp_ctrl.reports.tuning.tune`)."""

    kp_Nm_s_per_rad: Positive = 10.0  # wheel-speed PI, proportional: N·m per rad/s
    ki_Nm_per_rad: NonNegative = 800.0  # wheel-speed PI, integral: N·m per rad
    wheel_separation_multiplier: Positive = 1.0  # as diff_drive_controller: track = this·2b


@dataclass(frozen=True, config=_STRICT)
class SlipAware:
    """`law = "slip-aware"` (ssmp_ctrl.core.slip_aware): law (9) in a frame turned by a crab angle.

    The crab angle δ = asin(x̂·ω_d/v_d) is fed forward from the trajectory (read ahead by
    2/filter_rad_s, the filter's lag) through a critically damped second-order filter; x̂,
    the distance from the mass centre to the point that does not slide sideways
    (v_lat = x̂·ω), is estimated from the measured lateral slip by normalised LMS."""

    filter_rad_s: Positive = 5.0  # natural frequency of the δ filter, rad/s
    adapt_time_s: Positive = 10.0  # time constant of the x̂ estimate while turning, s
    icr_prior_m: Annotated[float, Field(strict=True, allow_inf_nan=False)] = 0.0  # x̂(0), m
    min_turn_rate_rad_s: Positive = 0.02  # NLMS normalisation: x̂ barely moves below it
    min_speed_mps: Positive = 0.1  # δ uses max(v_d, this)
    max_slip_angle_rad: Annotated[float, Field(gt=0, lt=1.5, strict=True)] = 0.5  # |δ| clip


@dataclass(frozen=True, config=_STRICT)
class TimeScaling:
    """Optional: the reference slows down along its path while the law asks for more
    torque than the limit allows (ssmp_ctrl.core.time_scaling); off by default, so the
    paper's law runs unchanged. Acts only with a finite `torque_limit_Nm`."""

    enabled: bool = False
    demand_ratio: Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False)] = 0.9  # σ*
    gain_per_s: Positive = 2.0  # k_r: ṙ = k_r·(σ* − σ), 1/s
    max_rate_change_per_s: Positive = 0.5  # |ṙ| bound, 1/s
    min_rate: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.0  # r_min


@dataclass(frozen=True, config=_STRICT)
class Controller:
    """Gains of eq. (9) and (10), the controller's own friction model, the torque limit.

    `law` picks the tracking law (ssmp_ctrl.core.laws.make_controller): ``paper`` (the default,
    eq. (9) + (10) + (14) unchanged), ``slip-aware`` or ``baseline``; their own gains are
    in `slip_aware` and `baseline`."""

    k1: Positive = 1.0  # heading gain of eq. (9), 1/s
    k2: Positive = 1.0  # lateral gain of eq. (9), 1/m²
    K_d: Positive = 50.0  # velocity-error gain of eq. (10), K_d·I₃
    friction: Friction = Friction()
    torque_limit_Nm: PositiveOrInf = math.inf  # per wheel; inf = no saturation
    rate_hz: Annotated[float, Field(ge=1, le=10_000, strict=True)] = 500.0  # Hz
    law: LawName = "paper"
    slip_aware: SlipAware = SlipAware()
    baseline: Baseline = Baseline()
    time_scaling: TimeScaling = TimeScaling()


@dataclass(frozen=True, config=_STRICT)
class Plant:
    """The simulated platform: its friction and its integrator's largest step."""

    friction: Friction = Friction()
    max_step_s: Positive = 0.001  # RK4 sub-step bound within one control period


CanId = Annotated[int, Field(ge=0, le=0x7FF, strict=True)]
NodeId = Annotated[int, Field(ge=1, le=127, strict=True)]


@dataclass(frozen=True, config=_STRICT)
class Bus:
    """python-can's options; `bus` is a shorthand: auto, virtual, udp, vcan0, can0."""

    bus: str | None = None
    interface: str | None = None
    channel: str | None = None
    bitrate: Annotated[int, Field(ge=1000, le=10_000_000, strict=True)] | None = None
    fd: bool = False
    port: Annotated[int, Field(gt=0, lt=65536, strict=True)] | None = None  # udp_multicast only
    # `run`/`sil`: the interface drops every ID the loop does not read (set_filters: in the
    # kernel on SocketCAN, in python-can on virtual/udp); `check` never filters
    filter_ids: bool = True


@dataclass(frozen=True, config=_STRICT)
class Frames:
    """CAN IDs of dbc/ssmp.dbc; wheel frames are a base plus the wheel's node ID."""

    torque_cmd_base: CanId = 0x100
    feedback_base: CanId = 0x180
    loc_pose: CanId = 0x200
    loc_velocity: CanId = 0x280
    sync: CanId = 0x011
    sim_step: CanId = 0x012
    heartbeat: CanId = 0x300
    estop: CanId = 0x010


PositiveInt = Annotated[int, Field(gt=0, strict=True)]
Millis = Annotated[int, Field(ge=0, le=65535, strict=True)]  # a 16-bit time in ms, 0 = off


@dataclass(frozen=True, config=_STRICT)
class Cia402:
    """`driver = "cia402"` (drivers.cia402): CANopen CiA 402 drives, cyclic synchronous torque.

    Target and actual torque are per mille of the motor's rated torque (0x6076), position
    in encoder increments and velocity in drive units, all at the motor: the gear ratio
    (`Drives.gear_ratio`) and these resolutions map them to wheel N·m, rad and rad/s."""

    eds: str | None = None  # the drives' EDS; None = the SIL drive's (drivers/eds/)
    rated_torque_Nm: Positive | None = None  # written to 0x6076; None = read from the drive
    max_torque_permille: Annotated[int, Field(ge=0, le=65535, strict=True)] | None = None
    # ↑ written to 0x6072 (per mille of rated torque); None = keep the drive's own
    counts_per_motor_rev: PositiveInt = 4096  # 0x6064 increments per motor revolution
    velocity_units_per_rev_s: Positive | None = None  # 0x606C per motor rev/s; None = inc/s
    producer_heartbeat_ms: Millis | None = None  # written to 0x1017; None = keep the drive's
    heartbeat_timeout_s: Positive = 0.3  # consumer: no heartbeat for this long → FAULT
    sdo_timeout_s: Positive = 0.3  # one SDO answer (set-up only)
    setup_timeout_s: Positive = 5.0  # boot-up wait + SDO set-up of all four drives
    transition_timeout_s: Positive = 0.5  # ENABLING: a state held this long → start-up fault
    rpdo_timeout_ms: Millis = 50  # 0x1401:5, the drive's RPDO deadline monitoring (0 = off)
    # Loss of the controller (CiA 301 heartbeat, CiA 402 0x6007): the controller produces
    # an NMT heartbeat (COB-ID 0x700 + master_node_id) every master_heartbeat_ms from its
    # cycle; each drive's consumer 0x1016 watches it for consumer_heartbeat_ms (0 = off).
    master_node_id: Annotated[int, Field(ge=1, le=127, strict=True)] = 127
    master_heartbeat_ms: Annotated[int, Field(ge=1, le=65535, strict=True)] = 10
    consumer_heartbeat_ms: Millis = 50  # written to 0x1016:1 with master_node_id
    # ↓ 0x6007 abort connection option code: 0 none, 1 fault, 2 disable voltage, 3 quick
    # stop (negative: the manufacturer's); None = keep the drive's own
    abort_connection_option: Annotated[int, Field(ge=-32768, le=3, strict=True)] | None = 1
    # ↓ refuse drives that monitor neither the heartbeat (0x1016) nor the RPDO (0x1401:5)
    require_master_monitoring: bool = True

    def __post_init__(self) -> None:
        hb, consumer = self.master_heartbeat_ms, self.consumer_heartbeat_ms
        if consumer and consumer <= hb:
            raise ValueError(
                f"consumer_heartbeat_ms = {consumer} must exceed master_heartbeat_ms = {hb}"
            )
        if self.require_master_monitoring and not (consumer or self.rpdo_timeout_ms):
            raise ValueError(
                "require_master_monitoring = true, but consumer_heartbeat_ms and "
                "rpdo_timeout_ms are both 0"
            )


@dataclass(frozen=True, config=_STRICT)
class ODrive:
    """`driver = "odrive"` (drivers.odrive): ODrive CAN Simple (firmware 0.6.x) axes.

    Torque (N·m), position (rev) and velocity (rev/s) are at the motor; `Drives.gear_ratio`
    maps them to the wheel. The message rates and the watchdog are the axes' own settings
    (odrivetool: axis.config.can.*_msg_rate_ms, axis.config.enable_watchdog and
    axis.config.watchdog_timeout): the SIL emulation uses these values; set the same on
    real axes. `ssmp run` refuses a watchdog_timeout_s of 0 (the watchdog stops the axes
    when the controller dies; CAN Simple cannot set it)."""

    heartbeat_timeout_s: Positive = 0.3  # no Heartbeat for this long → FAULT
    transition_timeout_s: Positive = 0.5  # ENABLING: not CLOSED_LOOP_CONTROL by then → fault
    request_retry_s: Positive = 0.3  # a state request not followed by then is sent again
    heartbeat_msg_rate_ms: PositiveInt = 100  # ODrive default
    encoder_msg_rate_ms: PositiveInt = 10  # ODrive default: Get_Encoder_Estimates
    torques_msg_rate_ms: Millis = 0  # ODrive default: Get_Torques off
    watchdog_timeout_s: NonNegative = 0.0  # 0 = disabled (ODrive default; `run` refuses it)


@dataclass(frozen=True, config=_STRICT)
class Drives:
    """The four wheel drivers: protocol, node IDs (wheels 1–4), encoder, time-outs.

    `driver` picks the protocol (ssmp_ctrl.runtime.session.make_driver) and, in the SIL plant,
    the drives it emulates: ``generic`` (dbc/ssmp.dbc), ``cia402``, ``odrive``.

    `frame_set` picks the generic protocol's frames (ssmp_ctrl.protocol.framesets):
    ``classic`` (dbc/ssmp.dbc, a frame per wheel at the node IDs), ``packed``
    (dbc/ssmp-packed.dbc: one command frame, two dual-axis drives; classic CAN at 1 kHz)
    or ``fd`` (dbc/ssmp-fd.dbc: CAN FD, needs an FD bus, `bus.fd`); the last two ignore
    `node_ids`."""

    driver: DriverName = "generic"
    frame_set: FrameSetName = "classic"
    node_ids: tuple[NodeId, NodeId, NodeId, NodeId] = (1, 2, 3, 4)
    encoder_counts_per_rev: Annotated[int, Field(gt=0, strict=True)] = 4096
    enable_timeout_s: Positive = 2.0  # ENABLING → all drives ENABLED, else FAULT
    feedback_timeout_s: Positive = 0.02  # older feedback → FAULT (10 cycles at 500 Hz)
    # Stopping on a failing bus: the stop frames are retried, one attempt per control
    # period, for this long. 1 s outlasts the outages a bus recovers from by itself (a
    # full transmit queue, a SocketCAN bus-off restart of 100–500 ms, a stray error
    # burst) by a margin, and is still short beside the drives' own command watchdogs
    # (cia402.rpdo_timeout_ms, odrive.watchdog_timeout_s), which must cover the rest.
    stop_retry_s: Annotated[float, Field(gt=0, le=10, strict=True)] = 1.0
    gear_ratio: Positive = 1.0  # motor revolutions per wheel revolution (cia402, odrive)
    cia402: Cia402 = Cia402()
    odrive: ODrive = ODrive()

    def __post_init__(self) -> None:
        if self.frame_set != "classic" and self.driver != "generic":
            raise ValueError(
                f"frame_set = {self.frame_set!r} is a frame set of the generic protocol, "
                f"not of driver = {self.driver!r} (use frame_set = 'classic')"
            )


@dataclass(frozen=True, config=_STRICT)
class Safety:
    """When the controller stops on bad input (each a FAULT with zero torque, drives disabled)."""

    max_stale_frames: Annotated[int, Field(ge=1, strict=True)] = 3  # same counter in a row
    max_bad_frames: Annotated[int, Field(ge=1, strict=True)] = 5  # failed checks in a row
    max_wheel_speed_rad_s: Positive = 30.0  # feedback beyond this is implausible: discarded
    localization_timeout_s: Positive = 0.5  # on odometry alone after a pose source was seen
    max_pose_jump_m: Positive = 0.5  # a localization sample this far from the estimate…
    max_heading_jump_rad: Positive = 0.3  # …or turned this far from it is discarded
    # Following-error window (CiA 402's idea, at the platform): a RUNNING cycle whose
    # tracking error exceeds the error of the first RUNNING cycle by more than this is a
    # FAULT (FOLLOWING_ERROR). inf disables a check.
    following_error_m: PositiveOrInf = 1.0  # position, beyond the initial position error
    following_error_rad: PositiveOrInf = 2.0  # heading |e_φ| (the paper's square steps π/2)


@dataclass(frozen=True, config=_STRICT)
class LiveReference:
    """`--reference SOURCE` (ssmp_ctrl.core.live): how streamed paths and twists are followed."""

    blend_s: Positive = 0.5  # a new path takes over from the current desired state in this time
    stop_s: Positive = 2.0  # a silent path stream: deceleration along the path to rest
    path_timeout_s: Positive = 1.0  # no path update for this long: decelerate to a stop
    cmd_timeout_s: Positive = 0.5  # no twist for this long: zero command (diff_drive_controller)
    twist_time_constant_s: Positive = 0.25  # 1/ω_n of the critically damped twist filters


@dataclass(frozen=True, config=_STRICT)
class Sil:
    """The software-in-the-loop plant: motor model and what it sends, at which rates."""

    motor_torque_limit_Nm: Positive = 327.67  # the torque signal's range in dbc/ssmp.dbc
    torque_lag_s: NonNegative = 0.001  # first-order lag of the current loop; 0 = none
    feedback_rate_hz: Positive | None = None  # real-time; None = control rate; lockstep: each SYNC
    localization_rate_hz: Positive | None = None  # LocPose + LocVelocity, likewise
    # The emulated generic drives' command timeout (dbc/ssmp.dbc, SSMP_TorqueCmd): ENABLED
    # and no torque command for this long → zero torque, FAULT COMMAND_TIMEOUT; 0 = off.
    # 50 ms = 25 periods at 500 Hz: this shared machine stalls the controller for 10–20 ms
    # under load; a robot's drive, with the controller at --rt-priority, takes 3–5 periods.
    command_timeout_s: NonNegative = 0.05


@dataclass(frozen=True, config=_STRICT)
class Config:
    """Everything a run needs; the defaults reproduce §6 of the paper."""

    platform: Platform = Platform()
    controller: Controller = Controller()
    plant: Plant = Plant()
    bus: Bus = Bus()
    frames: Frames = Frames()
    drives: Drives = Drives()
    safety: Safety = Safety()
    sil: Sil = Sil()
    reference: LiveReference = LiveReference()
    i_have_estop: bool = False  # `ssmp run` refuses to start without a hardware E-stop


_ADAPTER = TypeAdapter(Config)


def ranged(
    kind: type = float,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    unit: str = "",
):
    """An argparse type: `kind` (float or int) within [low, high] (`low_open`: > low),
    finite; its error names the range, in one line (the parser prints it)."""
    import argparse

    def parse(text: str):
        try:
            value = kind(text)
        except (TypeError, ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"expected a {_KIND[kind]}, got {text!r}") from None
        ok = math.isfinite(value)
        ok = ok and (low is None or (value > low if low_open else value >= low))
        ok = ok and (high is None or value <= high)
        if not ok:
            lo = "" if low is None else f"{'>' if low_open else '≥'} {low:g}"
            hi = "" if high is None else f"≤ {high:g}"
            rng = " and ".join(x for x in (lo, hi) if x) or "finite"
            raise argparse.ArgumentTypeError(f"must be {rng}{unit} (got {text})")
        return value

    parse.__name__ = _KIND[kind]  # argparse names the type in "invalid … value"
    return parse


_KIND = {float: "number", int: "whole number"}


def config_from_dict(data: dict, source: str = "config") -> Config:
    """Validate a nested mapping (as read from TOML) into a `Config`."""
    try:
        return _ADAPTER.validate_python(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        key = ".".join(str(p) for p in err["loc"])
        msg = "unknown key" if err["type"] == "unexpected_keyword_argument" else err["msg"]
        raise ConfigError(f"{source}: {key}: {msg} (got {err['input']!r})") from None


def load_config(path: str | Path | None) -> Config:
    """Read a TOML file into a `Config`; `None` gives the paper's defaults."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not UTF-8 text (TOML is): {exc.reason} at byte {exc.start}"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return config_from_dict(data, str(path))

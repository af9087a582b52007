"""Options shared by the commands, and the config they resolve to."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
from pathlib import Path

from pydantic import ValidationError

from ssmp_ctrl.errors import ConfigError
from ssmp_ctrl.output import ensure_out_dir, existing_file, out_dir
from ssmp_ctrl.params import (
    DRIVERS,
    FRAME_SETS,
    FRICTION_MODEL_NAMES,
    LAWS,
    TRAJECTORIES,
    Config,
    load_config,
    ranged,
)

__all__ = ["ensure_out_dir", "existing_file", "out_dir"]  # (the path types, re-exported)

Pose = tuple[float, float, float]


# What a run of a robot can mean: the bounds of the command-line values.
MAX_DURATION_S = 3600.0  # one hour: longer is several runs (the time series is kept)
MAX_POSITION_M = 1e4  # |x|, |y| of a start pose: 10 km from the origin
MAX_HEADING_RAD = 100.0  # |φ| of a start pose (any heading, some turns of it)
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 10_000.0  # = controller.rate_hz in params.py
MAX_TORQUE_NM = 10_000.0  # --torque-limit (or inf: no limit)

seconds = ranged(float, 0.0, MAX_DURATION_S, low_open=True, unit=" s")
rate_hz = ranged(float, MIN_RATE_HZ, MAX_RATE_HZ, unit=" Hz")


def torque_limit(text: str) -> float:
    if text.strip().lower() in ("inf", "+inf", "infinity"):
        return math.inf
    return ranged(float, 0.0, MAX_TORQUE_NM, low_open=True, unit=" N·m (or inf)")(text)


def triple(text: str) -> Pose:
    try:
        x, y, phi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,PHI (m, m, rad), got {text!r}") from None
    if not all(math.isfinite(v) for v in (x, y, phi)):
        raise argparse.ArgumentTypeError(f"X,Y,PHI must be finite, got {text!r}")
    if max(abs(x), abs(y)) > MAX_POSITION_M or abs(phi) > MAX_HEADING_RAD:
        raise argparse.ArgumentTypeError(
            f"X,Y within ±{MAX_POSITION_M:g} m and PHI within ±{MAX_HEADING_RAD:g} rad, "
            f"got {text!r}"
        )
    return x, y, phi


class EstopNotConfirmedError(ConfigError):
    """Frames that enable real drives, without a confirmed hardware E-stop."""

    def __init__(self, what: str = "drive real motors"):
        super().__init__(
            f"refusing to {what} without a hardware E-stop: confirm one is in reach with "
            "--i-have-estop (or i_have_estop = true in the config). This software's stop "
            "paths are no substitute for it."
        )


def add_estop_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--i-have-estop", action="store_true", help="a hardware E-stop is in reach")


def add_run_options(p: argparse.ArgumentParser, *, plant: bool = True) -> None:
    """Options shared by every command that runs the controller; `plant`: the simulated
    plant's own options too (not on a robot: plant friction; and the start pose is the
    robot's, the trajectory anchored to it by default)."""
    p.add_argument(
        "--config", type=existing_file, help="TOML file of parameters (see examples/robot.toml)"
    )
    p.add_argument("--trajectory", default="circle", choices=TRAJECTORIES)
    p.add_argument("--trajectory-file", type=existing_file, help="CSV with columns t,x,y (s, m, m)")
    p.add_argument(
        "--duration",
        type=seconds,
        help=f"seconds, ≤ {MAX_DURATION_S:g} (default: the trajectory's)",
    )
    p.add_argument("--rate", type=rate_hz, help="control rate in Hz, 1–10000 (default 500)")
    if plant:
        p.add_argument("--plant-friction", choices=FRICTION_MODEL_NAMES)
    p.add_argument("--controller-friction", choices=FRICTION_MODEL_NAMES)
    p.add_argument(
        "--torque-limit", type=torque_limit, help="per-wheel torque limit in N·m (or inf)"
    )
    p.add_argument(
        "--law",
        choices=LAWS,
        help="tracking law (default: paper, the article's, unchanged)",
    )
    p.add_argument(
        "--time-scaling",
        action="store_true",
        default=None,
        help="slow the reference along its path while the torque limit is reached",
    )
    if plant:
        p.add_argument(
            "--initial",
            type=triple,
            help="start pose X,Y,PHI (default: trajectory start + (0.5, -0.5, 0.2))",
        )
    else:
        p.add_argument(
            "--initial",
            type=triple,
            help="assert the start pose X,Y,PHI (m, m, rad): dead reckoning starts there and "
            "the first localization sample must agree (default: the first localization "
            "sample, else the dead-reckoning origin 0,0,0)",
        )
    p.add_argument("--out", type=Path, default=Path("out"), help="output directory")


def add_anchor_option(p: argparse.ArgumentParser, default: str) -> None:
    p.add_argument(
        "--anchor",
        choices=("robot", "world"),
        default=default,
        help="robot: the trajectory (figure or CSV path) starts at the robot's pose, "
        "translated and rotated there; world: as given, in world coordinates "
        f"(default: {default})",
    )


def add_driver_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--driver",
        choices=DRIVERS,
        help="motor-driver protocol (default: drives.driver of the config, generic)",
    )
    p.add_argument(
        "--frame-set",
        choices=FRAME_SETS,
        help="the generic driver's frames: classic (dbc/ssmp.dbc), packed (ssmp-packed.dbc, "
        "1 kHz on classic CAN), fd (ssmp-fd.dbc, CAN FD: with --fd) "
        "(default: drives.frame_set of the config, classic)",
    )


def add_log_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--log",
        type=existing_file,
        help="frame log, format by suffix: .log (candump, default DIR/frames.log), .asc, .blf",
    )


def add_mcap_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mcap",
        type=Path,
        metavar="FILE",
        help="also write the run as MCAP after it ends (as `ssmp export`; the `mcap` extra)",
    )


def add_run_info_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--run-info", type=existing_file, help="run.json of the run (default: beside the log)"
    )


def add_realtime_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("real-time (robot computer)")
    g.add_argument("--rt-priority", type=ranged(int, 1, 99), help="SCHED_FIFO priority 1-99")
    g.add_argument(
        "--cpu", type=ranged(int, 0, (os.cpu_count() or 1) - 1), help="pin the process to this CPU"
    )
    g.add_argument("--lock-memory", action="store_true", help="mlockall the process")


def with_driver(cfg: Config, args: argparse.Namespace) -> Config:
    """`--driver` and `--frame-set` on top of the config (validated together)."""
    changes = {k: v for k in ("driver", "frame_set") if (v := getattr(args, k, None)) is not None}
    if not changes:
        return cfg
    try:
        return dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, **changes))
    except ValidationError as exc:
        raise ConfigError(f"command line: {exc.errors()[0]['msg']}") from None


def resolve_config(args: argparse.Namespace) -> Config:
    """The config file with the command-line flags applied on top."""
    cfg = load_config(args.config)
    ctl, plant = cfg.controller, cfg.plant
    try:  # pydantic validates each replaced value
        if args.rate is not None:
            ctl = dataclasses.replace(ctl, rate_hz=args.rate)
        if args.torque_limit is not None:
            ctl = dataclasses.replace(ctl, torque_limit_Nm=args.torque_limit)
        if args.law is not None:
            ctl = dataclasses.replace(ctl, law=args.law)
        if getattr(args, "time_scaling", None):
            scaling = dataclasses.replace(ctl.time_scaling, enabled=True)
            ctl = dataclasses.replace(ctl, time_scaling=scaling)
        if args.controller_friction:
            friction = dataclasses.replace(ctl.friction, model=args.controller_friction)
            ctl = dataclasses.replace(ctl, friction=friction)
        if getattr(args, "plant_friction", None):
            friction = dataclasses.replace(plant.friction, model=args.plant_friction)
            plant = dataclasses.replace(plant, friction=friction)
        return with_driver(dataclasses.replace(cfg, controller=ctl, plant=plant), args)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise ConfigError(f"command line: {err['msg']} (got {err['input']!r})") from None


def initial_pose(args: argparse.Namespace, trajectory) -> Pose:
    from ssmp_ctrl.core.trajectory import offset_start

    return args.initial if args.initial is not None else offset_start(trajectory)


def print_summary(s: dict) -> None:
    if s["diverged"]:
        print(f"DIVERGED: {s['reason']}")
    for key in (
        "rms_position_error_m",
        "final_position_error_m",
        "max_position_error_m",
        "final_abs_heading_error_rad",
        "max_abs_torque_Nm",
        "max_abs_lateral_slip_mps",
    ):
        v = s.get(key)
        print(f"  {key:30s} {v:.4g}" if v is not None else f"  {key:30s} n/a")

"""`ssmp run`: the controller against real drives."""

from __future__ import annotations

import argparse

from ssmp_ctrl.cli.controller import add_observer_options, add_reference_option
from ssmp_ctrl.cli.options import (
    EstopNotConfirmedError,
    add_anchor_option,
    add_driver_option,
    add_estop_option,
    add_log_option,
    add_mcap_option,
    add_realtime_options,
    add_run_options,
    resolve_config,
)
from ssmp_ctrl.runtime.bus import add_bus_options, bus_from_args


def add_arguments(name: str, p: argparse.ArgumentParser) -> None:
    add_run_options(p, plant=False)
    add_anchor_option(p, "robot")
    add_reference_option(p)
    add_bus_options(p)
    add_driver_option(p)
    add_log_option(p)
    add_mcap_option(p)
    add_observer_options(p)
    add_realtime_options(p)
    add_estop_option(p)


def run(name: str, args: argparse.Namespace) -> int:
    from ssmp_ctrl.cli.controller import controller_run

    cfg = resolve_config(args)
    if not (args.i_have_estop or cfg.i_have_estop):
        raise EstopNotConfirmedError()
    from ssmp_ctrl.runtime.idplan import check_id_plan

    check_id_plan(cfg)  # first: a colliding config is refused whatever else it lacks
    if cfg.drives.driver == "odrive":
        from drivers.odrive import require_axis_watchdog

        require_axis_watchdog(cfg)  # DriveStartupError: one line, exit 2
    bus_cfg = bus_from_args(cfg.bus, args)
    return controller_run(args, cfg, bus_cfg, False, figures=False, robot=True)

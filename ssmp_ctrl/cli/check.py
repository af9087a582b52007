"""`ssmp check`: the pre-flight check of the bus and the drives; enables nothing."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from ssmp_ctrl.cli.options import add_driver_option, with_driver
from ssmp_ctrl.params import load_config
from ssmp_ctrl.runtime.bus import add_bus_options, bus_from_args, check_fd, open_bus, resolve

EXIT_READY, EXIT_NOT_READY = 0, 1


def add_arguments(name: str, p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path)
    add_bus_options(p)
    add_driver_option(p)
    p.add_argument(
        "--listen", type=float, default=1.0, help="seconds to listen (default 1; ≥ 2 heartbeats)"
    )


def run(name: str, args: argparse.Namespace) -> int:
    from ssmp_ctrl.runtime.preflight import preflight

    cfg = with_driver(load_config(args.config), args)
    bus_cfg = bus_from_args(cfg.bus, args)
    cfg = dataclasses.replace(cfg, bus=bus_cfg)
    check_fd(cfg.drives.frame_set, bus_cfg)
    bus = open_bus(bus_cfg)
    try:
        report = preflight(cfg, bus, max(args.listen, 0.0))
    finally:
        bus.shutdown()
    print(f"ssmp check on {resolve(bus_cfg) or 'python-can configuration'}")
    for line in report.lines():
        print(line)
    if report.ready:
        print("READY: `ssmp run` can start")
        return EXIT_READY
    print("NOT READY:")
    for p in report.problems:
        print(f"  {p}")
    return EXIT_NOT_READY

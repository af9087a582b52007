"""`ssmp replay` (a log onto a bus, or --check it offline) and `ssmp plot`."""

from __future__ import annotations

import argparse
from pathlib import Path

from ssmp_ctrl.cli.options import (
    EstopNotConfirmedError,
    add_estop_option,
    add_run_info_option,
    ensure_out_dir,
    existing_file,
    out_dir,
)
from ssmp_ctrl.params import load_config, ranged
from ssmp_ctrl.runtime.bus import add_bus_options, bus_from_args, is_simulated, open_bus, resolve


def add_arguments(name: str, p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=existing_file)
    if name == "plot":
        p.add_argument("--out", type=out_dir, default=Path("out/plot"))
        p.add_argument(
            "--config", type=existing_file, help="for the frame IDs of a log without run.json"
        )
        add_run_info_option(p)
        return
    p.add_argument("--check", action="store_true", help="recompute torques from the log")
    p.add_argument(
        "--speed",
        type=ranged(float, 1e-3, 1e3),
        default=1.0,
        help="time scale, 0.001–1000 (2 = twice as fast)",
    )
    p.add_argument("--config", type=existing_file)
    add_run_info_option(p)
    add_bus_options(p)
    add_estop_option(p)


def run(name: str, args: argparse.Namespace) -> int:
    return cmd_plot(args) if name == "plot" else cmd_replay(args)


def cmd_replay(args: argparse.Namespace) -> int:
    from ssmp_ctrl.runtime.replay import (
        check,
        enabling_frames,
        load_run_info,
        load_summary,
        play,
        stop_drives,
    )

    if args.check:
        info = args.run_info or args.file.parent / "run.json"
        cfg, spec = load_run_info(info)
        res = check(args.file, cfg, spec, load_summary(info.parent / "summary.json"))
        if res.cycles == 0:
            print(f"{args.file}: no RUNNING cycles found")
            return 1
        print(
            f"{res.cycles} cycles recomputed; largest torque difference {res.max_diff_Nm:.4g} N·m"
            + (
                f", first at cycle {res.first_diff_cycle}"
                if res.first_diff_cycle is not None
                else ""
            )
        )
        for text in res.problems:
            print(f"  {text}")
        if res.problems_total > len(res.problems):
            print(f"  ... {res.problems_total - len(res.problems)} more")
        return 0 if res.exact else 1
    # The log's own protocol (its run.json) unless --config says otherwise.
    info = args.run_info or args.file.parent / "run.json"
    if args.config is None and info.exists():
        cfg, _ = load_run_info(info)
    else:
        cfg = load_config(args.config)
    bus_cfg = bus_from_args(cfg.bus, args)
    enabling = enabling_frames(args.file, cfg)
    confirmed = args.i_have_estop or cfg.i_have_estop
    if enabling and not is_simulated(resolve(bus_cfg)) and not confirmed:
        raise EstopNotConfirmedError(
            f"replay {enabling} frames that enable drives onto a bus that may reach them"
        )
    bus = open_bus(bus_cfg)
    try:
        n = play(args.file, bus, args.speed)
    finally:  # however the playback ends (Ctrl-C too): the drives disabled
        stopped = stop_drives(cfg, bus) if enabling else None
        bus.shutdown()
    ending = {None: "", True: "; then the stop frames", False: "; the stop frames FAILED"}
    print(f"replayed {n} frames from {args.file}{ending[stopped]}")
    return 0 if stopped is not False else 1


def cmd_plot(args: argparse.Namespace) -> int:
    from ssmp_ctrl.reports.figures import write_figures
    from ssmp_ctrl.reports.signals import plot_signals
    from ssmp_ctrl.runtime.replay import check, load_run_info

    ensure_out_dir(args.out)
    run_info = args.run_info or args.file.parent / "run.json"
    if run_info.exists():
        cfg, spec = load_run_info(run_info)
        res = check(args.file, cfg, spec)
        assert res.series is not None
        paths = write_figures(res.series, args.out, f"({args.file.name})")
    else:
        paths = plot_signals(args.file, load_config(args.config), args.out)
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0

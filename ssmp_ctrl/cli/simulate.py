"""`ssmp simulate`: the offline closed loop, no CAN."""

from __future__ import annotations

import argparse

from ssmp_ctrl.cli.options import (
    add_run_options,
    ensure_out_dir,
    initial_pose,
    print_summary,
    resolve_config,
)


def add_arguments(name: str, p: argparse.ArgumentParser) -> None:
    add_run_options(p)


def run(name: str, args: argparse.Namespace) -> int:
    from ssmp_ctrl.core.trajectory import make_trajectory
    from ssmp_ctrl.output import write_json
    from ssmp_ctrl.reports.figures import write_figures
    from ssmp_ctrl.sim.closed_loop import simulate

    cfg = resolve_config(args)
    traj = make_trajectory(args.trajectory, args.trajectory_file)
    ensure_out_dir(args.out)
    duration = args.duration if args.duration is not None else traj.default_duration_s
    initial = initial_pose(args, traj)
    res = simulate(cfg, traj, duration, initial)
    res.series.write_csv(args.out / "timeseries.csv")
    summary = {
        **res.summary,
        "trajectory": str(args.trajectory_file or args.trajectory),
        "initial_pose": list(initial),
        "rate_hz": cfg.controller.rate_hz,
        "plant_friction": cfg.plant.friction.model,
        "controller_friction": cfg.controller.friction.model,
        "law": cfg.controller.law,
    }
    write_json(args.out / "summary.json", summary)
    write_figures(res.series, args.out, f"({summary['trajectory']})")
    print_summary(summary)
    return 0

"""The controller's run on a bus, shared by `ssmp run` (real drives) and `ssmp sil`."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses

from ssmp_ctrl.cli.options import ensure_out_dir, initial_pose, print_summary
from ssmp_ctrl.params import Config
from ssmp_ctrl.runtime.bus import bus_channel, check_fd, open_bus, resolve
from ssmp_ctrl.runtime.session import RunSpec


def spec_of(args: argparse.Namespace, traj, lockstep: bool, robot: bool = False) -> RunSpec:
    """`robot`: the start pose is the robot's unless `--initial` asserts one; else the
    SIL plant's (`--initial`, default the trajectory's start + offset)."""
    duration = args.duration if args.duration is not None else traj.default_duration_s
    reference = getattr(args, "reference", None)
    return RunSpec(
        trajectory="live" if reference else args.trajectory,
        trajectory_file=str(args.trajectory_file) if args.trajectory_file else None,
        duration_s=duration,
        initial_pose=args.initial if robot else initial_pose(args, traj),
        lockstep=lockstep,
        anchor=args.anchor,
        reference=reference,
    )


def add_reference_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--reference",
        metavar="SOURCE",
        help="follow paths and twists streamed to udp:PORT, udp:HOST:PORT or unix:PATH "
        "(from `ssmp send-path`, `ssmp teleop`, the ROS 2 bridge) instead of --trajectory; "
        "starts at rest at --initial (default 0,0,0), which --anchor robot moves to the "
        "robot's first pose with the whole stream; runs until --duration or Ctrl-C",
    )


def add_observer_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("observers (processes of their own, fed without blocking the loop)")
    g.add_argument(
        "--ros2",
        action="store_true",
        help="ROS 2 bridge over DDS (the `ros2` extra): rt/odom, rt/joint_states, "
        "rt/diagnostics, rt/tf, rt/desired_path; cmd_vel and plan go to --reference",
    )
    g.add_argument(
        "--ros-domain-id", type=int, help="DDS domain of --ros2 (default $ROS_DOMAIN_ID, else 0)"
    )
    g.add_argument(
        "--live",
        nargs="?",
        const=8765,
        type=int,
        metavar="PORT",
        help="Foxglove WebSocket server on 127.0.0.1:PORT (default 8765; the `live` extra)",
    )


def start_observers(args: argparse.Namespace, stack: contextlib.ExitStack):
    """The telemetry ring and the observer processes reading it (None without any)."""
    ros2, live = getattr(args, "ros2", False), getattr(args, "live", None)
    if not ros2 and live is None:
        return None
    import subprocess
    import sys

    from ssmp_ctrl.runtime.telemetry import TelemetryWriter

    writer = TelemetryWriter()
    children: list[subprocess.Popen] = []

    def stop() -> None:
        writer.close()  # the observers see the ring closed and end by themselves
        for child in children:
            try:
                child.wait(timeout=30)  # a child still importing needs a while
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
        writer.remove()

    stack.callback(stop)
    base = [sys.executable, "-m", "ssmp_ctrl.cli"]
    if ros2:
        cmd = [*base, "ros2-bridge", "--telemetry", str(writer.path)]
        if args.reference:
            cmd += ["--reference", args.reference]
        if args.ros_domain_id is not None:
            cmd += ["--domain-id", str(args.ros_domain_id)]
        children.append(subprocess.Popen(cmd))
    if live is not None:
        cmd = [*base, "live-view", "--telemetry", str(writer.path), "--port", str(live)]
        children.append(subprocess.Popen(cmd))
    return writer


def live_setup(
    args: argparse.Namespace, cfg: Config, stack: contextlib.ExitStack, robot: bool = False
):
    """(trajectory, feed) of a run with --reference; the source's socket is bound here.
    `robot` (`ssmp run`): the start pose stays the robot's unless --initial asserts one."""
    from ssmp_ctrl.core.live import prepare
    from ssmp_ctrl.runtime.live_source import LiveFeed, SocketSource, parse_address
    from ssmp_ctrl.runtime.session import live_trajectory

    address = parse_address(args.reference)
    if cfg.controller.time_scaling.enabled:
        from ssmp_ctrl.errors import ConfigError

        raise ConfigError(
            "--reference cannot be time-scaled (--time-scaling): a live reference is "
            "followed on the loop's own clock"
        )
    prepare()
    if args.initial is None and not robot:  # the SIL plant starts there too
        args.initial = (0.0, 0.0, 0.0)
    # The stream's frame: at rest at its first pose, --initial or the origin. Anchored to
    # the robot (`--anchor robot`), that pose is moved to the robot's first pose, and the
    # whole stream with it; `--anchor world` takes the stream in world coordinates.
    traj = live_trajectory(cfg, args.initial or (0.0, 0.0, 0.0))
    source = SocketSource(address)
    stack.callback(source.close)
    print(f"reference: listening on {address}", flush=True)
    return traj, LiveFeed(source, traj)


def apply_realtime(args: argparse.Namespace) -> None:
    from ssmp_ctrl.runtime.realtime import lock_memory, set_cpu, set_fifo_priority

    if args.cpu is not None:
        set_cpu(args.cpu)
    if args.lock_memory:
        lock_memory()
    if args.rt_priority is not None:
        set_fifo_priority(args.rt_priority)


def controller_run(
    args: argparse.Namespace,
    cfg: Config,
    bus_cfg,
    lockstep: bool,
    start_plant=None,
    wrap_bus=None,
    figures: bool = True,
    robot: bool = False,
    bus_factory=None,
) -> int:
    """Open the bus, start the plant if any, run the loop, write DIR; the exit code.

    `start_plant(cfg, bus kwargs, spec, exit stack)` starts a SIL plant beside the
    controller; `wrap_bus(bus)` wraps the controller's own bus (fault injection);
    `bus_factory()` opens the controller's bus instead of `open_bus` (lockstep SIL's
    in-process bus)."""
    from ssmp_ctrl.core.trajectory import make_trajectory
    from ssmp_ctrl.runtime.framelog import check_log_path
    from ssmp_ctrl.runtime.idplan import check_id_plan
    from ssmp_ctrl.runtime.session import exit_code, run_controller

    check_id_plan(cfg)  # before any plant starts or frame is sent
    if bus_cfg.filter_ids != cfg.bus.filter_ids:  # --no-id-filter
        cfg = dataclasses.replace(
            cfg, bus=dataclasses.replace(cfg.bus, filter_ids=bus_cfg.filter_ids)
        )
    check_fd(cfg.drives.frame_set, bus_cfg)
    if args.log is not None:
        check_log_path(args.log)
    if getattr(args, "mcap", None) is not None:  # before the run, not after it
        from ssmp_ctrl.runtime.mcap_export import import_extras

        import_extras()
    traj = make_trajectory(args.trajectory, args.trajectory_file)
    spec = spec_of(args, traj, lockstep, robot)
    kwargs = resolve(bus_cfg)
    with contextlib.ExitStack() as stack:
        feed = None
        if getattr(args, "reference", None):
            traj, feed = live_setup(args, cfg, stack, robot)
        else:
            traj = make_trajectory(args.trajectory, args.trajectory_file)
        spec = spec_of(args, traj, lockstep, robot)
        telemetry = start_observers(args, stack)
        apply_realtime(args)
        bus = open_bus(bus_cfg) if bus_factory is None else bus_factory()
        stack.callback(bus.shutdown)
        ensure_out_dir(args.out)  # once the bus is there, before the plant
        if wrap_bus is not None:
            bus = wrap_bus(bus)
        if start_plant is not None:
            start_plant(cfg, kwargs, spec, stack)
        result, summary = run_controller(
            cfg, bus, traj, spec, args.out, args.log, bus_channel(kwargs),
            feed=feed, telemetry=telemetry,
        )  # fmt: skip
    if figures and len(result.series):
        from ssmp_ctrl.reports.figures import write_figures

        write_figures(result.series, args.out, f"({summary['trajectory']})")
    print(f"{result.state.name}: {result.message}")
    print_summary(summary)
    if "reference" in summary:
        r = summary["reference"]
        print(
            f"  reference: {r['received']} messages ({r['malformed']} malformed), "
            f"{r['paths']} paths, {r['twists']} twists, {r['stops']} stops applied, "
            f"{r['rejected']} rejected, {r['timeouts']} time-outs; ends in {r['final_mode']}"
        )
    loop = summary["loop"]
    lat, comp = loop["lateness_us"], loop["compute_us"]
    print(
        f"  loop: {loop['cycles']} cycles, {loop['overruns']} overruns, "
        f"frames in {loop['frames_in']} out {loop['frames_out']} rejected "
        f"{loop['frames_rejected']}; lateness p50/p99/max {_us(lat)} µs; "
        f"compute p50/p99/max {_us(comp)} µs"
    )
    log = args.log or args.out / "frames.log"
    drawn = "figures" if figures else f"figures: ssmp plot {log}"
    print(f"  wrote {args.out}/ (timeseries.csv, summary.json, run.json; {drawn}) and {log}")
    if getattr(args, "mcap", None) is not None:
        from ssmp_ctrl.cli.export import write_mcap

        write_mcap(args.out, args.mcap, args.log)
    return exit_code(result)


def _us(d: dict) -> str:
    return "/".join("-" if d[k] is None else f"{d[k]:.0f}" for k in ("p50", "p99", "max"))

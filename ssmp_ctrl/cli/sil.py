"""`ssmp sil` (controller + SIL plant on a bus) and `ssmp plant` (the plant alone)."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import signal
import sys

from ssmp_ctrl.cli.controller import add_observer_options, add_reference_option
from ssmp_ctrl.cli.options import (
    add_anchor_option,
    add_driver_option,
    add_log_option,
    add_mcap_option,
    add_realtime_options,
    add_run_options,
    existing_file,
    rate_hz,
    resolve_config,
    triple,
    with_driver,
)
from ssmp_ctrl.errors import BusError
from ssmp_ctrl.params import Config, load_config
from ssmp_ctrl.runtime.bus import add_bus_options, bus_from_args, check_fd, open_bus, resolve

PLANT_START_TIMEOUT_S = 300.0  # a child interpreter under emulation takes a minute to import


def add_arguments(name: str, p: argparse.ArgumentParser) -> None:
    if name == "plant":
        p.add_argument("--config", type=existing_file)
        add_bus_options(p)
        p.add_argument("--lockstep", action="store_true")
        add_driver_option(p)
        p.add_argument("--rate", type=rate_hz, help="control rate in Hz (lockstep step = 1/rate)")
        p.add_argument("--initial", type=triple, help="start pose X,Y,PHI (default 0,0,0)")
        return
    add_run_options(p)
    add_anchor_option(p, "world")
    add_reference_option(p)
    add_bus_options(p)
    p.add_argument("--lockstep", action="store_true", help="one plant step per SYNC")
    p.add_argument(
        "--plant-thread",
        action="store_true",
        help="lockstep on virtual: the plant in a thread on the virtual channel (as in real "
        "time) instead of stepped by the controller's sends on an in-process bus",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="inject a fault, KIND[:ARGS]@START[+DURATION] (repeatable; docs/faults.md)",
    )
    add_driver_option(p)
    add_log_option(p)
    add_mcap_option(p)
    add_observer_options(p)
    add_realtime_options(p)


def run(name: str, args: argparse.Namespace) -> int:
    return cmd_plant(args) if name == "plant" else cmd_sil(args)


def _auto(bus_cfg):
    if bus_cfg.bus is None and not bus_cfg.interface:
        return dataclasses.replace(bus_cfg, bus="auto")
    return bus_cfg


def cmd_sil(args: argparse.Namespace) -> int:
    import can

    from hil_sim.faults import parse_faults, wrap_controller_bus
    from hil_sim.node import spawn_plant, start_plant_thread
    from ssmp_ctrl.cli.controller import controller_run
    from ssmp_ctrl.runtime.session import RunSpec

    faults = parse_faults(args.fault)
    cfg = resolve_config(args)
    bus_cfg = _auto(bus_from_args(cfg.bus, args))
    kwargs = resolve(bus_cfg)
    # lockstep on virtual: one thread, the plant served in the controller's (unless
    # another node is on the channel already: it would see nothing, and reach nothing)
    in_process = (
        args.lockstep
        and kwargs.get("interface") == "virtual"
        and not args.plant_thread
        and not _virtual_channel_in_use(kwargs.get("channel"))
    )
    sync_bus = None

    def open_sync_bus():
        nonlocal sync_bus
        from hil_sim.inprocess import LockstepBus

        sync_bus = LockstepBus(str(kwargs.get("channel", "lockstep")))
        return sync_bus

    def start_plant(cfg: Config, kwargs: dict, spec: RunSpec, stack: contextlib.ExitStack):
        """The plant beside the controller; the stack stops it and prints its summary."""
        if sync_bus is not None:
            from hil_sim.inprocess import attach_plant

            plant = attach_plant(cfg, sync_bus, spec.initial_pose, faults=faults)
            stack.callback(_stop_plant, plant)
            print(f"plant: in this thread, on the in-process lockstep bus ({sync_bus.channel_id})")
            return
        if kwargs.get("interface") == "virtual":
            if not spec.lockstep:  # two real-time threads share the GIL: switch more often
                sys.setswitchinterval(5e-4)
            plant_bus = can.Bus(**kwargs)
            stack.callback(plant_bus.shutdown)
            plant = start_plant_thread(
                cfg, plant_bus, spec.initial_pose, spec.lockstep, idle_timeout_s=None, faults=faults
            )
        else:
            with _signals_deferred():  # a SIGTERM now: after the stop below is in place
                plant = spawn_plant(
                    cfg, kwargs, spec.initial_pose, spec.lockstep, idle_timeout_s=None,
                    faults=faults,
                )  # fmt: skip
                stack.callback(_stop_plant, plant)  # before the wait: a signal in it stops it
            if not plant.wait_ready(PLANT_START_TIMEOUT_S):
                raise BusError(f"the plant process did not start: {plant.error or 'no answer'}")
            return
        stack.callback(_stop_plant, plant)

    def wrap_bus(bus):  # the ctrl-* kinds act on the controller's own bus
        return wrap_controller_bus(bus, faults, cfg, args.lockstep) if faults else bus

    return controller_run(
        args, cfg, bus_cfg, args.lockstep, start_plant, wrap_bus,
        bus_factory=open_sync_bus if in_process else None,
    )  # fmt: skip


def _virtual_channel_in_use(channel) -> bool:
    """A python-can `virtual` bus of this process is open on `channel` (python-can's
    registry of its channels)."""
    from can.interfaces import virtual

    with virtual.channels_lock:
        return bool(virtual.channels.get(channel))


@contextlib.contextmanager
def _signals_deferred():
    """SIGINT and SIGTERM held back (delivered on exit), where an interrupt would leave a
    child process that nothing stops. (The plant child unblocks them for itself.)"""
    sigs = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _stop_plant(plant) -> None:
    """Stop the SIL plant and print its one-line summary (or why it has none)."""
    try:
        stats = plant.stop()
    except Exception as exc:  # the plant thread's own failure: report it, do not raise
        print(f"plant: failed: {type(exc).__name__}: {exc}")
        return
    print(
        stats.summary() if stats else f"plant: {getattr(plant, 'error', None) or 'no statistics'}"
    )


def cmd_plant(args: argparse.Namespace) -> int:
    from hil_sim.node import serve
    from ssmp_ctrl.runtime.idplan import check_id_plan

    cfg = with_driver(load_config(args.config), args)
    check_id_plan(cfg)
    bus_cfg = _auto(bus_from_args(cfg.bus, args))
    check_fd(cfg.drives.frame_set, bus_cfg)
    if args.rate is not None:
        cfg = dataclasses.replace(
            cfg, controller=dataclasses.replace(cfg.controller, rate_hz=args.rate)
        )
    bus = open_bus(bus_cfg)
    print(f"plant: serving on {resolve(bus_cfg)} ({'lockstep' if args.lockstep else 'real-time'})")
    try:
        stats = serve(cfg, bus, args.initial or (0.0, 0.0, 0.0), args.lockstep, idle_timeout_s=None)
    finally:
        bus.shutdown()
    print(stats.summary())
    return 0

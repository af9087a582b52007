"""`ssmp frames`: the frame table of the configured frame set (dbc/ssmp.dbc, or
`--frame-set` packed / fd) at the configured IDs, and its bus load, as markdown; with
`--driver`, the configuration's full ID map beside the driver's address space."""

from __future__ import annotations

import argparse
from pathlib import Path

from ssmp_ctrl.cli.options import add_driver_option, with_driver
from ssmp_ctrl.params import load_config


def add_arguments(name: str, p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path)
    add_driver_option(p)


def run(name: str, args: argparse.Namespace) -> int:
    from ssmp_ctrl.protocol.frames import protocol_for

    cfg = with_driver(load_config(args.config), args)
    protocol = protocol_for(cfg)
    print(f"frame set: {protocol.frame_set} (dbc/{protocol.layout.dbc})")
    print()
    print("| ID | frame | DLC | sender | signals (unit, resolution) |")
    print("|---|---|---|---|---|")
    for c in sorted(protocol.codecs, key=lambda c: c.frame_id):
        m = c.message
        sigs = ", ".join(
            f"{s.name} ({s.unit + ', ' if s.unit else ''}{s.scale:g})" for s in m.signals
        )
        dlc = f"{m.length} FD" if c.is_fd else str(m.length)
        print(f"| 0x{c.frame_id:03X} | {m.name} | {dlc} | {', '.join(m.senders)} | {sigs} |")
    _bus_load(protocol, cfg.controller.rate_hz)
    if args.driver:
        return _id_map(cfg)
    return 0


def _bus_load(protocol, rate_hz: float) -> None:
    """The set's worst-case bus load at the configured rate and at 1 kHz."""
    from ssmp_ctrl.protocol.busload import bus_load

    rates = [(1e6, None), (5e5, None)]
    if protocol.is_fd:
        rates = [(1e6, 5e6), (1e6, 2e6), (5e5, 2e6)]
    names = [f"{a / 1e6:g}" + (f" / {d / 1e6:g}" if d else "") + " Mbit/s" for a, d in rates]
    print()
    print(
        "Bus load, worst-case bit stuffing, drives and pose source answering every cycle, "
        "heartbeat at 10 Hz" + (" (FD: arbitration / data bit rate, BRS)" if protocol.is_fd else "")
    )
    print()
    print(f"| control rate | {' | '.join(names)} |")
    print("|---|" + "---|" * len(rates))
    for hz in sorted({rate_hz, 1000.0}):
        loads = [f"{100 * bus_load(protocol, hz, a, d):.1f} %" for a, d in rates]
        print(f"| {hz:g} Hz | {' | '.join(loads)} |")


def _id_map(cfg) -> int:
    """The ID map: exit 2 when an ssmp frame collides with the driver's IDs."""
    from ssmp_ctrl.runtime.idplan import collisions, id_map

    d = cfg.drives
    print()
    print(f"ID map: drives.driver = {d.driver}, node_ids = {list(d.node_ids)}")
    print()
    print("| ID | used by | what |")
    print("|---|---|---|")
    for e in id_map(cfg):
        what = (
            e.name if e.collides_with is None else f"{e.name} **COLLIDES** with {e.collides_with}"
        )
        print(f"| 0x{e.frame_id:03X} | {e.owner} | {what} |")
    bad = collisions(cfg)
    for line in bad:
        print(f"collision: {line}")
    return 2 if bad else 0

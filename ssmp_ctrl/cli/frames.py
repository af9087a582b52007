"""`ssmp frames`: the frame table of dbc/ssmp.dbc at the configured IDs, as markdown;
with `--driver`, the configuration's full ID map beside the driver's address space."""

from __future__ import annotations

import argparse
from pathlib import Path

from ssmp_ctrl.cli.options import add_driver_option, with_driver
from ssmp_ctrl.params import load_config


def add_arguments(name: str, p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path)
    add_driver_option(p)


def run(name: str, args: argparse.Namespace) -> int:
    from ssmp_ctrl.protocol.frames import SsmpProtocol

    cfg = with_driver(load_config(args.config), args)
    protocol = SsmpProtocol(cfg.frames, cfg.drives.node_ids)
    print("| ID | frame | DLC | sender | signals (unit, resolution) |")
    print("|---|---|---|---|---|")
    for c in sorted(protocol.codecs, key=lambda c: c.frame_id):
        m = c.message
        sigs = ", ".join(
            f"{s.name} ({s.unit + ', ' if s.unit else ''}{s.scale:g})" for s in m.signals
        )
        print(f"| 0x{c.frame_id:03X} | {m.name} | {m.length} | {', '.join(m.senders)} | {sigs} |")
    if args.driver:
        return _id_map(cfg)
    return 0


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

"""The report commands: `ssmp reproduce`, `comparison`, `sweep` and `faults`."""

from __future__ import annotations

import argparse
from pathlib import Path

from ssmp_ctrl.output import ensure_out_dir, out_dir


def add_arguments(name: str, p: argparse.ArgumentParser) -> None:
    if name == "comparison":
        from ssmp_ctrl.reports.comparison import add_comparison_arguments

        add_comparison_arguments(p)
    elif name == "sweep":
        from ssmp_ctrl.reports.sweep import add_sweep_arguments

        add_sweep_arguments(p)
    else:
        p.add_argument("--out", type=out_dir, default=Path("docs"))


def run(name: str, args: argparse.Namespace) -> int:
    if name == "comparison":
        from ssmp_ctrl.reports.comparison import cmd_comparison

        return cmd_comparison(args)
    if name == "sweep":
        from ssmp_ctrl.reports.sweep import cmd_sweep

        return cmd_sweep(args)
    if name in ("faults", "reproduce"):
        ensure_out_dir(args.out)
    if name == "faults":
        from ssmp_ctrl.reports.fault_matrix import write_fault_matrix

        print(f"wrote {write_fault_matrix(args.out)}")
        return 0
    from ssmp_ctrl.reports.reproduce import reproduce

    print(f"wrote {reproduce(args.out)}")
    return 0

"""`ssmp export RUN_DIR --mcap FILE`: a run's frames and signals as ROS 2 messages in MCAP."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(name: str, p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", type=Path, help="the --out DIR of a `sil` or `run` (run.json in it)")
    p.add_argument("--mcap", type=Path, required=True, help="the MCAP file to write")
    p.add_argument("--log", type=Path, help="the frame log (default RUN_DIR/frames.log)")


def run(name: str, args: argparse.Namespace) -> int:
    write_mcap(args.run_dir, args.mcap, args.log)
    return 0


def write_mcap(run_dir: Path, out: Path, log: Path | None = None) -> None:
    from ssmp_ctrl.runtime.mcap_export import export_mcap

    counts = export_mcap(run_dir, out, log)
    listed = ", ".join(f"{topic} {n}" for topic, n in sorted(counts.items()))
    print(f"wrote {out}: {sum(counts.values())} messages ({listed})")

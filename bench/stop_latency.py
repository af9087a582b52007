"""Drive stop latency after the controller dies: ``python bench/stop_latency.py [--json F]``.

For each driver of `ssmp_ctrl.reports.controller_death.MEASURED`, SIGKILL and SIGSTOP of
`ssmp run` mid-run in real time over udp_multicast (plant in its own process), timed by
a third node on the bus (see that module). Prints one row per driver and signal: the
worst drive's latency, each wheel's, and how many runs it took to get one to the kill.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

from ssmp_ctrl.reports.controller_death import MEASURED, measure_all


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--driver", action="append", choices=MEASURED, help="default: all")
    ap.add_argument("--json", type=Path, help="also write the measurements to this file")
    args = ap.parse_args(argv)
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    rows = measure_all(tuple(args.driver) if args.driver else None)
    print("| driver | signal | stop latency (worst drive) | per wheel | runs |")
    print("|---|---|---|---|---|")
    for m in rows:
        worst = "never" if m.latency_s is None else f"{m.latency_s * 1e3:.1f} ms"
        wheels = ", ".join("—" if p is None else f"{p * 1e3:.1f}" for p in m.per_wheel_s)
        print(f"| {m.driver} | {m.kill} | {worst} | {wheels} ms | {m.attempts} |")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    if args.json:
        data = [{k: v for k, v in dataclasses.asdict(m).items() if k != "seen"} for m in rows]
        args.json.write_text(json.dumps(data, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

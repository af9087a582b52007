"""Benchmarks: controller, plant, offline loop and CAN system: ``python bench/run.py``.

Options: ``--quick`` (fewer samples, shorter runs) and ``--json FILE`` (the same rows as
JSON, with the interpreter and machine). Every number is measured (or, for the bus load,
computed from dbc/ssmp.dbc) in this run; the machine's load average is printed first and
last, since other work on the machine shows in every timing.

Each benchmark is a function of the `Settings` returning rows (name, value, unit, note),
in a module of bench/ by subject (`core`, `can_cycle`, `sil`, `busload`, `sweep`,
`motor_drivers`; shared pieces in `common`); add a row by appending a function to
`BENCHMARKS`. Per-call times are single calls timed
with ``time.perf_counter_ns`` after a warm-up, the garbage collector left on (as in a
control loop); they include the timer's own overhead of some tens of ns. Inputs are the
measurements of a short closed-loop run of the paper's circle, replayed in order.

CAN system: the controller's cycle on `virtual` and on `udp` (udp_multicast on loopback,
own port) against an in-thread peer, real-time `ssmp sil` runs over udp with the plant
in another process, and the bus load of the frame set (`ssmp_ctrl.protocol.busload`).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from busload import bench_bus_load, bench_frame_set_load
from can_cycle import bench_can_cycle, bench_cycle_floor
from common import Row, Settings, bench_load_average, format_table, settings, write_json
from core import (
    bench_controller_step,
    bench_offline_sim,
    bench_offline_vs_scipy,
    bench_plant_advance,
)
from motor_drivers import bench_drivers
from sil import bench_lockstep_sil, bench_sil_realtime
from sweep import bench_sweep_throughput

BENCHMARKS: list[Callable[[Settings], list[Row]]] = [
    bench_load_average,
    bench_controller_step,
    bench_plant_advance,
    bench_offline_sim,
    bench_can_cycle,
    bench_cycle_floor,
    bench_offline_vs_scipy,
    bench_lockstep_sil,
    bench_sil_realtime,
    bench_bus_load,
    bench_frame_set_load,
    bench_sweep_throughput,
    bench_drivers,
    bench_load_average,
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--quick", action="store_true", help="fewer samples, a 10 s simulation, 5 s sil runs"
    )
    ap.add_argument("--json", type=Path, help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    s = settings(args.quick)
    rows: list[Row] = []
    for bench in BENCHMARKS:
        rows.extend(bench(s))
    print(format_table(rows))
    if args.json:
        write_json(args.json, rows, quick=s.quick)
    return 0


if __name__ == "__main__":
    sys.exit(main())

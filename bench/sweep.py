"""Throughput of `ssmp_ctrl.reports.sweep.run_sweep`: one process, local pool, local Dask."""

from __future__ import annotations

import math
import os
import time

from common import Row, Settings


def bench_sweep_throughput(s: Settings) -> list[Row]:
    """`ssmp_ctrl.reports.sweep.run_sweep`: simulated s per wall s, per core, in one process, on
    the local cores (ProcessPoolExecutor) and on a local Dask cluster (one worker process
    per core, started before the clock). The three laws on the circle, random scenarios
    (mismatch, noise, delay); the wall time includes the pool's start and the transfers."""
    from ssmp_ctrl.reports.sweep import csv_text, random_scenarios, run_sweep

    cores = os.cpu_count() or 1
    samples, dur = (2, 5.0) if s.quick else (4, 15.0)
    scs = random_scenarios(samples, 0, trajectories=("circle",), duration_s=dur)
    what = f"{len(scs)} runs × {dur:g} s, circle, 3 laws"

    def timed(**kw) -> tuple[float, float, str]:
        t0 = time.perf_counter()
        rows = run_sweep(scs, progress=False, **kw)
        wall = time.perf_counter() - t0
        return sum(r["diverged_at_s"] or r["duration_s"] for r in rows) / wall, wall, csv_text(rows)

    one, wall1, table = timed(workers=1)
    local, wall_l, table_l = timed(workers=cores)
    rows: list[Row] = [
        ("sweep, 1 process: sim s / wall s", one, "x", f"{what}; wall {wall1:.1f} s"),
        ("sweep, local pool: sim s / wall s per core", local / cores, "x",
         f"{cores} processes; wall {wall_l:.1f} s; same table as 1 process: "
         f"{'yes' if table_l == table else 'NO'}"),
    ]  # fmt: skip
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:
        return [*rows, ("sweep, local Dask: sim s / wall s per core", math.nan, "x", str(exc))]
    with (
        LocalCluster(n_workers=cores, threads_per_worker=1, processes=True,
                     dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):  # fmt: skip
        dask, wall_d, table_d = timed(dask=client)
    rows.append(
        ("sweep, local Dask: sim s / wall s per core", dask / cores, "x",
         f"LocalCluster {cores} workers × 1 thread; wall {wall_d:.1f} s; same table: "
         f"{'yes' if table_d == table else 'NO'}")
    )  # fmt: skip
    return rows

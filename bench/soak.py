"""The soak benchmark: ``python bench/soak.py [--seconds 600] [--rt-priority N] [--json F]``.

Ten minutes of real time at 500 Hz with faults switching on and off, kept out of
run.py's quick/full table for its length: overruns, and memory (RSS, tracemalloc) after
the first 30 s and at the end, controller and plant.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import can
from common import Row, Settings, format_table, settings, write_json

from ssmp_ctrl.core.trajectory import Circle, offset_start
from ssmp_ctrl.params import Config
from ssmp_ctrl.runtime.bus import UDP_GROUP


def bench_soak(
    s: Settings, duration_s: float = 600.0, lockstep_s: float = 20.0, rt_priority: int | None = None
) -> list[Row]:
    """Soak: `duration_s` of real time at 500 Hz with faults switching on and off.

    Not in run.py's BENCHMARKS (10 minutes). The controller runs
    in this process (run_controller with its frame log, as `ssmp sil`), the plant in a
    child process over udp_multicast (own port 45510) with `hil_sim.faults` that never
    stop a run: ten windows, each with one fault on for its middle third. Overruns come
    from the loop and, per window, from the SYNC indices of the frame log (a skipped
    deadline is a gap). Memory after the first 30 s and at the end: RSS of controller and
    plant (/proc), and sys.getallocatedblocks() (also once the run's time series is
    released). tracemalloc is not on in that run (it makes the cycle several times
    slower, too slow for 500 Hz): it traces a lockstep run of `lockstep_s` simulated
    seconds with the same schedule (plant thread and injector in this process, traced
    too), from just before the loop starts to its end and once the result is released,
    by file. `rt_priority`: SCHED_FIFO for controller (this priority) and plant (one
    more: drives are hardware of their own), for a machine busy with other work."""
    import gc
    import itertools
    import threading
    import tracemalloc

    from hil_sim.faults import parse_faults
    from hil_sim.node import spawn_plant, start_plant_thread
    from ssmp_ctrl.runtime.session import RunSpec, run_controller

    cfg = Config()
    dt = 1.0 / cfg.controller.rate_hz
    kinds = [
        "drop:0.01", "delay:4", "duplicate", "flood:1", "reorder", "corrupt:1,p=0.01",
        "dlc:p=0.01", "bus-error:0.01", "delay:2,w1", "drop:0.01,seed=1",
    ]  # fmt: skip

    def schedule(total_s: float) -> list[str]:
        w = total_s / len(kinds)
        return [f"{k}@{i * w + w / 3:.3f}+{w / 3:.3f}" for i, k in enumerate(kinds)]

    def rss_mb(pid: int | str = "self") -> float:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        return math.nan

    traj = Circle()
    specs = schedule(duration_s)
    spec = RunSpec("circle", None, duration_s, offset_start(traj), False)
    kwargs = {"interface": "udp_multicast", "channel": UDP_GROUP, "port": 45510}
    load0 = os.getloadavg()[0]
    mem: dict[str, tuple[float, float, int]] = {}  # when → (rss, plant rss, blocks)
    done = threading.Event()
    with tempfile.TemporaryDirectory(prefix="ssmp-soak-") as tmp:
        plant = spawn_plant(cfg, kwargs, spec.initial_pose, False, idle_timeout_s=None,
                            grace_s=30.0, faults=parse_faults(specs))  # fmt: skip
        try:
            if not plant.wait_ready(30.0):
                why = plant.error or "no answer"
                return [("soak: overruns per 10,000 cycles", math.nan, "", f"no plant: {why}")]
            pid = plant.process.pid
            if rt_priority is not None:
                os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(rt_priority + 1))
                old_policy = os.sched_getscheduler(0), os.sched_getparam(0)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))

            def sample(label: str) -> None:
                mem[label] = (rss_mb(), rss_mb(pid), sys.getallocatedblocks())

            def sampler() -> None:
                if not done.wait(30.0):
                    sample("30 s")

            gc_pauses: dict[int, list[float]] = {0: [], 1: [], 2: []}
            gc_start = [0.0]
            gen2_at: list[float] = []  # when (s into the run) each gen2 collection began

            def on_gc(phase: str, info: dict) -> None:
                if phase == "start":
                    gc_start[0] = time.perf_counter()
                    if info["generation"] == 2:
                        gen2_at.append(gc_start[0] - t0)
                else:
                    gc_pauses[info["generation"]].append(time.perf_counter() - gc_start[0])

            bus = can.Bus(**kwargs)
            try:
                sample("0 s")
                threading.Thread(target=sampler, daemon=True).start()
                t0 = time.perf_counter()
                gc.callbacks.append(on_gc)
                try:
                    result, summary = run_controller(cfg, bus, traj, spec, Path(tmp))
                finally:
                    gc.callbacks.remove(on_gc)
                wall = time.perf_counter() - t0
                done.set()
                sample("end")
                n_rows = len(result.series)
                del result
                gc.collect()
                sample("released")
            finally:
                bus.shutdown()
                if rt_priority is not None:
                    os.sched_setscheduler(0, *old_policy)
        finally:
            plant.stop()
        syncs = []  # the cycle index of every SYNC the controller sent
        with open(Path(tmp) / "frames.log") as fh:
            k = None
            for line in fh:
                if " 020#" in line and line.endswith(" T\n"):
                    c = int.from_bytes(bytes.fromhex(line.split("#")[1][:4]), "little")
                    k = c if k is None else k + ((c - k) & 0xFFFF)
                    syncs.append(k)
        log_mb = (Path(tmp) / "frames.log").stat().st_size / 2**20
    lp = summary["loop"]
    window = duration_s / len(kinds)
    on = off = on_cycles = off_cycles = 0
    for prev, k in itertools.pairwise(syncs):
        phase = (prev * dt) % window
        missed = max(0, k - prev - 1)
        if window / 3 <= phase < 2 * window / 3:
            on, on_cycles = on + missed, on_cycles + 1
        else:
            off, off_cycles = off + missed, off_cycles + 1
    slots = lp["cycles"] + lp["overruns"]
    state = f"{summary['final_state']}/{summary['stop_reason']}"
    if summary["stop_reason"] != "NONE":
        state += f" ({summary['stop_message']})"
    a, z = mem.get("30 s", mem["0 s"]), mem["end"]
    start = "30 s" if "30 s" in mem else "0 s (the run ended before 30 s)"
    minute = round(60.0 / dt)
    first = sum(max(0, k - p - 1) for p, k in itertools.pairwise(syncs[:minute]))
    last = sum(max(0, k - p - 1) for p, k in itertools.pairwise(syncs[-minute:]))

    # tracemalloc: the same schedule in lockstep, everything in this process
    ls_specs = schedule(lockstep_s)
    ls_spec = RunSpec("circle", None, lockstep_s, offset_start(traj), True)
    channel = f"ssmp-soak-{os.getpid()}"
    ctrl_bus = can.Bus(interface="virtual", channel=channel)
    plant_bus = can.Bus(interface="virtual", channel=channel)
    traced: dict[str, float] = {}
    stop_trace = threading.Event()
    with tempfile.TemporaryDirectory(prefix="ssmp-soak-ls-") as tmp:
        tracemalloc.start()
        try:
            snap0 = tracemalloc.take_snapshot()
            traced["0 s"] = tracemalloc.get_traced_memory()[0] / 2**20
            ls_faults = parse_faults(ls_specs)
            node = start_plant_thread(
                cfg, plant_bus, ls_spec.initial_pose, True, faults=ls_faults, idle_timeout_s=None
            )

            def trace_sampler() -> None:
                if not stop_trace.wait(10.0):
                    traced["10 s"] = tracemalloc.get_traced_memory()[0] / 2**20

            threading.Thread(target=trace_sampler, daemon=True).start()
            t0 = time.perf_counter()
            try:
                ls_result, ls_summary = run_controller(cfg, ctrl_bus, traj, ls_spec, Path(tmp))
            finally:
                stop_trace.set()
                node.stop(5.0)
            ls_wall = time.perf_counter() - t0
            traced["end"] = tracemalloc.get_traced_memory()[0] / 2**20
            ls_rows = len(ls_result.series)
            del ls_result, node
            gc.collect()
            traced["released"] = tracemalloc.get_traced_memory()[0] / 2**20
            snap1 = tracemalloc.take_snapshot()
        finally:
            tracemalloc.stop()
            ctrl_bus.shutdown()
            plant_bus.shutdown()
    growth = snap1.compare_to(snap0, "filename")  # what stays once the result is released
    top = "; ".join(
        f"{Path(g.traceback[0].filename).name} {g.size_diff / 2**10:+.1f} kB" for g in growth[:4]
    )
    series_mb = traced["end"] - traced["released"]
    ls_state = f"{ls_summary['final_state']}/{ls_summary['stop_reason']}"

    def us(d: dict, key: str) -> float:
        return math.nan if d[key] is None else float(d[key])

    lat, comp = lp["lateness_us"], lp["compute_us"]
    note = (
        f"{wall:.0f} s wall, {lp['cycles']} cycles, {lp['overruns']} overruns; {state}; "
        f"load avg {load0:.2f} → {os.getloadavg()[0]:.2f}"
    )
    if rt_priority is not None:
        note += f"; SCHED_FIFO {rt_priority} (plant {rt_priority + 1})"
    return [
        ("soak: overruns per 10,000 cycles", lp["overruns"] / slots * 1e4 if slots else math.nan,
         "", note),
        ("soak: overruns, first 60 s", first, "", f"last 60 s: {last}"),
        ("soak: overruns, faults on", on, "", f"{on_cycles} cycles in the windows: "
         + ", ".join(specs)),
        ("soak: overruns, faults off", off, "", f"{off_cycles} cycles outside them"),
        ("soak: lateness p99", us(lat, "p99"), "µs",
         f"p50 {us(lat, 'p50'):.0f}, max {us(lat, 'max'):.0f} µs"),
        ("soak: compute p99", us(comp, "p99"), "µs",
         f"p50 {us(comp, 'p50'):.0f}, max {us(comp, 'max'):.0f} µs; frame log {log_mb:.0f} MB"),
        ("soak: controller RSS at start", a[0], "MB",
         f"at {start}; before the loop {mem['0 s'][0]:.1f} MB"),
        ("soak: controller RSS at the end", z[0], "MB", f"growth {z[0] - a[0]:+.1f} MB over "
         f"{n_rows} time-series rows kept; {mem['released'][0]:.1f} MB once released"),
        ("soak: allocated blocks growth", z[2] - a[2], "",
         f"sys.getallocatedblocks {a[2]} at {start} → {z[2]} at the end (with the series)"),
        ("soak: allocated blocks growth, series released", mem["released"][2] - mem["0 s"][2],
         "", f"{mem['0 s'][2]} before the loop → {mem['released'][2]} once the result is "
         "released and collected"),
        ("soak: gc gen2 pause max", max(gc_pauses[2], default=0.0) * 1e3, "ms",
         f"{len(gc_pauses[2])} gen2 collections during the run, at "
         f"{', '.join(f'{t:.0f}' for t in gen2_at) or '-'} s of {wall:.0f} s "
         f"(gen1 {len(gc_pauses[1])}, max "
         f"{max(gc_pauses[1], default=0.0) * 1e3:.1f} ms; gen0 {len(gc_pauses[0])}, max "
         f"{max(gc_pauses[0], default=0.0) * 1e3:.1f} ms)"),
        ("soak: plant RSS at start", a[1], "MB", f"child process with the injector, at {start}"),
        ("soak: plant RSS at the end", z[1], "MB", f"growth {z[1] - a[1]:+.1f} MB"),
        ("soak lockstep: tracemalloc at start", traced.get("10 s", math.nan), "MB",
         f"10 s wall into a {lockstep_s:g} s lockstep run ({ls_state}, {ls_wall:.0f} s wall); "
         f"before the loop {traced['0 s']:.2f} MB"),
        ("soak lockstep: tracemalloc at the end", traced["end"], "MB",
         f"{series_mb / max(1, ls_rows) * 2**20:.0f} B per cycle ({ls_rows} cycles) are the "
         f"result's time series and timings ({series_mb:.2f} MB)"),
        ("soak lockstep: tracemalloc, result released", traced["released"], "MB",
         f"growth {traced['released'] - traced['0 s']:+.3f} MB from before the loop; {top}"),
    ]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0, help="real time (default 600)")
    ap.add_argument(
        "--lockstep-seconds", type=float, default=20.0, help="the traced lockstep run (default 20)"
    )
    ap.add_argument(
        "--rt-priority", type=int, help="SCHED_FIFO priority of the controller (plant: one less)"
    )
    ap.add_argument("--json", type=Path, help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    rows = bench_soak(settings(False), args.seconds, args.lockstep_seconds, args.rt_priority)
    print(format_table(rows))
    if args.json:
        write_json(args.json, rows, seconds=args.seconds, rt_priority=args.rt_priority)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""What every benchmark module shares: settings, rows, the per-call timer, the closed-loop
inputs they replay, the table and the JSON writer."""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from ssmp_ctrl.core.controller import ControlOutput, Measurement
from ssmp_ctrl.core.model import side_torques
from ssmp_ctrl.core.trajectory import Circle
from ssmp_ctrl.params import Config
from ssmp_ctrl.sim.closed_loop import run_closed_loop
from ssmp_ctrl.sim.plant import PlantState

Row = tuple[str, float, str, str]  # name, value, unit, note


INITIAL = (0.5, -0.5, 0.2)  # the CLI's default start on the circle


@dataclass(frozen=True)
class Settings:
    """How much to measure."""

    quick: bool
    samples: int  # timed calls per function
    warmup: int  # untimed calls first
    block: int  # calls per block when two functions are interleaved
    sim_s: float  # simulated seconds of the offline run
    sim_repeats: int
    rt_s: float  # duration of each real-time `ssmp sil` run


def settings(quick: bool) -> Settings:
    if quick:
        return Settings(
            True, samples=2_000, warmup=200, block=250, sim_s=10.0, sim_repeats=1, rt_s=5.0
        )
    return Settings(
        False, samples=20_000, warmup=2_000, block=500, sim_s=60.0, sim_repeats=3, rt_s=20.0
    )


@dataclass(frozen=True)
class Inputs:
    """A replayable sequence: measurement k at time t_k, and the torques that followed it."""

    dt: float
    times: list[float]
    measurements: list[Measurement]
    states: list[PlantState]
    sides: list[tuple[float, float]]


def closed_loop_inputs(cfg: Config, n: int) -> Inputs:
    """The first n cycles of the paper's circle from the CLI's default start, recorded
    from the offline closed loop (`run_closed_loop`'s `on_cycle` hook)."""
    dt = 1.0 / cfg.controller.rate_hz
    times, ms, states, sides = [], [], [], []

    def record(k: int, t: float, state: PlantState, m: Measurement, out: ControlOutput) -> None:
        times.append(t)
        ms.append(m)
        states.append(state)
        sides.append(side_torques(out.tau))

    run_closed_loop(cfg, Circle(), n * dt, INITIAL, keep_series=False, on_cycle=record)
    if len(times) != n:
        raise RuntimeError(f"the circle diverged after {len(times)} of {n} cycles")
    return Inputs(dt, times, ms, states, sides)


def time_calls(fns: list[Callable[[int], object]], s: Settings, n_inputs: int) -> list[np.ndarray]:
    """Per-call ns of each fn(i), i cycling over the inputs; fns interleaved block by block."""
    for fn in fns:
        for i in range(s.warmup):
            fn(i % n_inputs)
    out = [np.empty(s.samples) for _ in fns]
    clock = time.perf_counter_ns
    for start in range(0, s.samples, s.block):
        stop = min(start + s.block, s.samples)
        for fn, arr in zip(fns, out):
            for j in range(start, stop):
                i = j % n_inputs
                t0 = clock()
                fn(i)
                arr[j] = clock() - t0
    return out


def median_p99_us(ns: np.ndarray) -> tuple[float, float]:
    return float(np.median(ns)) / 1e3, float(np.percentile(ns, 99)) / 1e3


def bench_load_average(s: Settings) -> list[Row]:
    """os.getloadavg(): how busy the machine was (this benchmark's own work included)."""
    one, five, fifteen = os.getloadavg()
    note = f"1 min; 5 min {five:.2f}, 15 min {fifteen:.2f}; {os.cpu_count()} CPUs"
    return [("machine load average", one, "", note)]


def format_table(rows: list[Row]) -> str:
    w = max(len(r[0]) for r in rows)
    lines = [f"{'benchmark':<{w}}  {'value':>10}  {'unit':<4}  note", "-" * (w + 30)]
    for name, value, unit, note in rows:
        lines.append(f"{name:<{w}}  {value:>10.4g}  {unit:<4}  {note}")
    return "\n".join(lines)


def machine() -> dict:
    return {
        "python": sys.version.split()[0],
        "implementation": platform.python_implementation(),
        "machine": platform.machine(),
        "processor": platform.processor() or None,
        "system": platform.system(),
        "numpy": np.__version__,
        "python-can": can.__version__,
        "cpus": os.cpu_count(),
        "loadavg": os.getloadavg(),
    }


def write_json(path: Path, rows: list[Row], **about: object) -> None:
    """The rows as JSON, with `about` and the machine they were measured on."""
    data = {
        **about,
        "machine": machine(),
        "rows": [
            {"name": n, "value": v if math.isfinite(v) else None, "unit": u, "note": note}
            for n, v, u, note in rows
        ],
    }
    path.write_text(json.dumps(data, indent=2, ensure_ascii=False) + "\n")

"""`ssmp sil` in real time (over udp, the plant in its own process: 500 Hz and 1 kHz;
on virtual, the plant in a thread: 1 kHz), and lockstep SIL on virtual."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
from common import INITIAL, Row, Settings

from ssmp_ctrl.core.trajectory import Circle
from ssmp_ctrl.params import Config

OVERRUN_TARGET_PER_10K = 10.0  # issue "CAN system": at 1 kHz, real-time over udp
LOCKSTEP_TARGET = 15.0  # issue 14: lockstep SIL on virtual, × real time


SIL_UDP_PORT = 45501  # the `ssmp sil` runs' own port (other runs use the default 43113)


# `ssmp sil` itself (ssmp_ctrl.cli.main) with the udp shorthand's port moved off the
# default, so that other runs on this machine neither see nor disturb these frames.
SIL_MAIN = (
    "import sys; import ssmp_ctrl.runtime.bus as b; b.UDP_PORT = int(sys.argv[1]); "
    "from ssmp_ctrl.cli import main; sys.exit(main(sys.argv[2:]))"
)


def _sil_run(rate_hz: float, s: Settings, bus: str = "udp", extra: tuple = ()) -> list[Row]:
    """`ssmp sil` in real time: over udp the plant in a child process; on virtual in a
    thread of the controller's process. `extra`: more `ssmp sil` options."""
    label = f"sil {bus} {rate_hz:g} Hz" + "".join(f" {a}" for a in extra)
    load1 = os.getloadavg()[0]
    where = (
        ["--bus", "udp"] if bus == "udp" else ["--bus", bus, "--channel", f"bench-{os.getpid()}"]
    )
    with tempfile.TemporaryDirectory(prefix="ssmp-bench-sil-") as tmp:
        cmd = [
            sys.executable, "-c", SIL_MAIN, str(SIL_UDP_PORT), "sil", *where, *extra,
            "--duration", f"{s.rt_s:g}", "--rate", f"{rate_hz:g}", "--out", tmp,
        ]  # fmt: skip
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=s.rt_s + 300)
        except subprocess.TimeoutExpired:
            why = f"no end within {s.rt_s + 300:g} s"
            return [(f"{label}: overruns per 10,000 cycles", math.nan, "", why)]
        summary_path = Path(tmp) / "summary.json"
        if not summary_path.exists():
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
            why = f"exit {proc.returncode}: {tail[0]}"
            return [(f"{label}: overruns per 10,000 cycles", math.nan, "", why)]
        summary = json.loads(summary_path.read_text())
    lp = summary["loop"]
    slots = lp["cycles"] + lp["overruns"]  # deadlines: run, or skipped after an overrun
    per_10k = lp["overruns"] / slots * 1e4 if slots else math.nan
    plant = re.search(r"dropped steps (\d+)", proc.stdout)
    state = f"{summary['final_state']}/{summary['stop_reason']}"
    if summary["stop_reason"] != "NONE":
        state += f" ({summary['stop_message']})"
    discarded = [e for e in summary.get("events") or [] if e["kind"] == "discarded"]
    if discarded:
        first = discarded[0]
        state += f"; {len(discarded)} frames discarded, first wheel {first['wheel']}: "
        state += first["reason"]
    note = (
        f"{s.rt_s:g} s: {lp['cycles']} cycles, {lp['overruns']} overruns; {state}; "
        f"plant dropped steps {plant.group(1) if plant else '?'}; load avg {load1:.2f} before"
    )
    met = "met" if per_10k < OVERRUN_TARGET_PER_10K else "missed"
    note = f"target < {OVERRUN_TARGET_PER_10K:g}: {met}; " + note

    def us(d: dict, k: str) -> float:
        return math.nan if d[k] is None else float(d[k])

    lat, comp = lp["lateness_us"], lp["compute_us"]
    rms = summary.get("rms_position_error_m")
    rms_note = f"rms position error {rms:.4g} m" if rms is not None else ""
    return [
        (f"{label}: overruns per 10,000 cycles", per_10k, "", note),
        (f"{label}: lateness p50", us(lat, "p50"), "µs", "cycle start − deadline"),
        (f"{label}: lateness p99", us(lat, "p99"), "µs", ""),
        (f"{label}: lateness max", us(lat, "max"), "µs", ""),
        (f"{label}: compute p50", us(comp, "p50"), "µs", "cycle start → after SYNC/heartbeat"),
        (f"{label}: compute p99", us(comp, "p99"), "µs", rms_note),
        (
            f"{label}: GC pauses while running",
            float(lp["gc"]["pauses"]),
            "",
            f"longest {lp['gc']['max_pause_us']} µs; generation-2 collections "
            f"{lp['gc']['gen2_collections']} (summary.json loop.gc)",
        ),
    ]


def bench_sil_realtime(s: Settings) -> list[Row]:
    """`ssmp sil` in real time: over udp (plant in its own process) at 500 Hz and 1 kHz,
    and on virtual (plant in a thread) at 1 kHz, with the classic and the packed frame set
    (issue 14: < 10 overruns per 10,000 cycles at 1 kHz on virtual with the packed set)."""
    return (
        _sil_run(500.0, s)
        + _sil_run(1000.0, s)
        + _sil_run(1000.0, s, "virtual")
        + _sil_run(1000.0, s, "virtual", ("--frame-set", "packed"))
    )


def _lockstep_run(cfg: Config, duration: float, in_process: bool) -> tuple[float, dict]:
    """One lockstep circle as `ssmp sil --bus virtual --lockstep` runs it: on the
    in-process bus (the plant stepped by the controller's sends), or with
    `--plant-thread` (the plant in a thread on a virtual channel). Wall s, summary."""
    from hil_sim.inprocess import LockstepBus, attach_plant
    from hil_sim.node import start_plant_thread
    from ssmp_ctrl.runtime.session import RunSpec, run_controller

    spec = RunSpec("circle", None, duration, INITIAL, True)
    if in_process:
        bus = LockstepBus("bench")
        plant = attach_plant(cfg, bus, INITIAL)
        buses = [bus]
    else:
        channel = f"bench-lockstep-{os.getpid()}"
        bus, pbus = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
        plant = start_plant_thread(cfg, pbus, INITIAL, True, idle_timeout_s=None, grace_s=0.05)
        buses = [bus, pbus]
    try:
        with tempfile.TemporaryDirectory(prefix="ssmp-bench-ls-") as tmp:
            t0 = time.perf_counter()
            _, summary = run_controller(cfg, bus, Circle(), spec, Path(tmp))
            wall = time.perf_counter() - t0
    finally:
        plant.stop(5.0)
        for b in buses:
            b.shutdown()
    return wall, summary


def _lockstep_split(cfg: Config, duration: float) -> tuple[float, dict[str, float]]:
    """One more in-process lockstep run with three of its parts timed per call (with the
    timers' overhead, so its cycle is slower than the untimed runs'): the plant's serving
    of the controller's frames (`SyncPlant.serve`: decode, RK4 step, answer), the frame
    log's formatting (`FrameLog.write_cycle`) and the time-series rows' formatting
    (`StreamedSeries.slack`). Wall µs a cycle, and each part's µs a cycle."""
    from hil_sim.inprocess import SyncPlant
    from ssmp_ctrl.runtime.framelog import FrameLog
    from ssmp_ctrl.runtime.series import StreamedSeries

    parts = {
        "plant": (SyncPlant, "serve"),
        "frame log": (FrameLog, "write_cycle"),
        "series": (StreamedSeries, "slack"),
    }
    spent = dict.fromkeys(parts, 0)
    originals = {part: getattr(cls, name) for part, (cls, name) in parts.items()}

    def timed(part: str, f):
        def call(*args, **kwargs):
            t0 = time.perf_counter_ns()
            try:
                return f(*args, **kwargs)
            finally:
                spent[part] += time.perf_counter_ns() - t0

        return call

    for part, (cls, name) in parts.items():
        setattr(cls, name, timed(part, originals[part]))
    try:
        wall, summary = _lockstep_run(cfg, duration, True)
    finally:
        for part, (cls, name) in parts.items():
            setattr(cls, name, originals[part])
    cycles = summary["loop"]["cycles"]
    return wall / cycles * 1e6, {k: v / cycles / 1e3 for k, v in spent.items()}


def bench_lockstep_sil(s: Settings) -> list[Row]:
    """Lockstep SIL on `virtual` (`run_controller` + the plant, as `ssmp sil --bus virtual
    --lockstep`): simulated s per wall s of the run itself, on the in-process bus (the
    default) and with the plant in a thread (`--plant-thread`), alternating, two runs
    each: the faster of each, and their ratio."""
    cfg = Config()
    duration = 2 * s.rt_s
    load0 = os.getloadavg()[0]
    walls: dict[bool, list[float]] = {True: [], False: []}
    summaries = {}
    for in_process in (False, True, False, True):
        wall, summaries[in_process] = _lockstep_run(cfg, duration, in_process)
        walls[in_process].append(wall)
    split_us, part_us = _lockstep_split(cfg, duration)
    load1 = os.getloadavg()[0]
    best = {k: min(v) for k, v in walls.items()}
    factor, threaded = duration / best[True], duration / best[False]
    met = "met" if factor >= LOCKSTEP_TARGET else "missed"
    gc_ = summaries[True]["loop"]["gc"]
    runs = ", ".join(f"{w:.2f}" for w in walls[True])
    runs_t = ", ".join(f"{w:.2f}" for w in walls[False])
    cycles = summaries[True]["loop"]["cycles"]
    return [
        (
            "lockstep SIL on virtual: real-time factor (in-process bus)",
            factor,
            "x",
            f"target ≥ {LOCKSTEP_TARGET:g}: {met}; {duration:g} s simulated in {runs} s "
            f"({best[True] / cycles * 1e6:.0f} µs a cycle), {summaries[True]['final_state']}; "
            f"load avg {load0:.2f} → {load1:.2f}",
        ),
        (
            "lockstep SIL on virtual: real-time factor (--plant-thread)",
            threaded,
            "x",
            f"the plant in a thread; {duration:g} s simulated in {runs_t} s, "
            f"{summaries[False]['final_state']}",
        ),
        (
            "lockstep SIL: in-process / threaded speed",
            best[False] / best[True],
            "x",
            "same run, alternating, best of two each",
        ),
        (
            "lockstep SIL: a cycle with its parts timed",
            split_us,
            "µs",
            "one more in-process run, the timers' overhead in it; of it (µs a cycle): "
            + ", ".join(f"{k} {v:.1f}" for k, v in part_us.items())
            + f", the controller's cycle the rest ({split_us - sum(part_us.values()):.1f}); "
            f"15× is {1e6 / cfg.controller.rate_hz / LOCKSTEP_TARGET:.0f} µs a cycle",
        ),
        (
            "lockstep SIL: GC pauses while running",
            float(gc_["pauses"]),
            "",
            f"longest {gc_['max_pause_us']} µs, generation-2 collections {gc_['gen2_collections']}",
        ),
    ]

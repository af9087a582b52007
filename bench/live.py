"""The loop with and without `--live` (and `--ros2`): ``python bench/live.py [--seconds S]``.

1. The per-cycle cost the observers add to the loop: `TimeSeries.append` against
   `PublishingSeries.append` (the same, plus one record into the telemetry ring), timed
   side by side, alternating, on the same inputs.
2. Real-time `ssmp sil --bus udp` runs of S seconds (default 10; `--rt-priority N`
   passed on), alternately without and with `--live` (the Foxglove server in its own
   process reading the ring), two of each: overruns, lateness and compute time from
   each run's summary.json.

Prints rows; numbers move with the machine's load (printed first and last): compare
the rows of one run, not across runs.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ssmp_ctrl.core.controller import Controller
from ssmp_ctrl.core.estimator import StateEstimator
from ssmp_ctrl.core.record import TimeSeries
from ssmp_ctrl.core.trajectory import Circle, offset_start
from ssmp_ctrl.params import Config
from ssmp_ctrl.runtime.loop import LoopStats
from ssmp_ctrl.runtime.telemetry import PublishingSeries, TelemetryReader, TelemetryWriter


class _Loop:
    state = 3
    stats = LoopStats()


class _Wheel:
    angle_rad = 0.0
    speed_rad_s = 0.0


class _Driver:
    def __init__(self):
        self.wheels = [_Wheel() for _ in range(4)]


def append_cost(n: int = 20000) -> tuple[float, float]:
    """Median ns per append: plain, publishing (a reader attached, never reading)."""
    cfg = Config()
    traj = Circle()
    ctl = Controller(cfg.platform, cfg.controller, traj)
    est = StateEstimator(cfg.platform, cfg.controller.friction, offset_start(traj))
    m = est.update((0.0, 0.0, 0.0, 0.0), None, (0.0, 0.0), 0.002)
    outs = [(k * 0.002, ctl.step(m, k * 0.002, 0.002)) for k in range(200)]
    writer = TelemetryWriter()
    reader = TelemetryReader(writer.path)
    plain = TimeSeries(cfg.platform.r)
    pub = PublishingSeries(TimeSeries(cfg.platform.r), writer, _Driver(), time.time, _Loop())
    t_plain, t_pub = [], []
    for k in range(n):
        t, out = outs[k % len(outs)]
        for series, times in (
            ((plain, t_plain), (pub, t_pub)) if k % 2 else ((pub, t_pub), (plain, t_plain))
        ):
            t0 = time.perf_counter_ns()
            series.append(t, m, out)
            times.append(time.perf_counter_ns() - t0)
    reader.close()
    writer.remove()
    t_plain.sort()
    t_pub.sort()
    return t_plain[len(t_plain) // 2], t_pub[len(t_pub) // 2]


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


def sil_run(seconds: float, live: bool, extra: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "ssmp_ctrl.cli", "sil", "--bus", "udp", "--port",
               str(_port()), "--duration", str(seconds), "--out", tmp]  # fmt: skip
        cmd += extra
        if live:
            cmd += ["--live", str(_port())]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        summary = json.loads((Path(tmp) / "summary.json").read_text())
    loop = summary["loop"]
    return {
        "live": live,
        "final_state": summary["final_state"],
        "cycles": loop["cycles"],
        "overruns": loop["overruns"],
        "lateness_p99_us": loop["lateness_us"]["p99"],
        "compute_p50_us": loop["compute_us"]["p50"],
        "compute_p99_us": loop["compute_us"]["p99"],
        "exit": r.returncode,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument(
        "--rt-priority", type=int, help="run the controllers SCHED_FIFO (as on the robot)"
    )
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}")
    plain_ns, pub_ns = append_cost()
    print(f"TimeSeries.append        median {plain_ns / 1e3:6.2f} µs")
    print(
        f"PublishingSeries.append  median {pub_ns / 1e3:6.2f} µs"
        f"  (+{(pub_ns - plain_ns) / 1e3:.2f} µs a cycle)"
    )
    for _ in range(args.pairs):
        for live in (False, True):
            extra = [] if args.rt_priority is None else ["--rt-priority", str(args.rt_priority)]
            row = sil_run(args.seconds, live, extra)
            print(
                f"sil --bus udp {args.seconds:g} s {'--live' if live else '      '}  "
                f"{row['final_state']:8s} {row['overruns']:4d} overruns / {row['cycles']} cycles, "
                f"lateness p99 {row['lateness_p99_us']:.0f} µs, compute p50/p99 "
                f"{row['compute_p50_us']:.0f}/{row['compute_p99_us']:.0f} µs"
            )
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

"""Memory per hour of control: ``python bench/memory.py [--lengths 30,150] [--json F]``.

Peak RSS (the kernel's ru_maxrss of the process, from `os.wait4`) of ``ssmp sil
--lockstep --bus virtual`` (controller, plant thread, frame log, timeseries.csv,
summary and figures, all in one process) after two run lengths, and the growth between
them extrapolated to one hour of control at the configured rate (500 Hz):
(RSS₂ − RSS₁) / (T₂ − T₁) · 3600 s. Lockstep, so each length is exactly T · rate cycles
whatever the machine's load; the figures of both runs are drawn, from at most 20,000 rows.
``--pythonpath DIR`` measures another checkout (e.g. main) with the same command, side
by side. Target: ≤ 10 MB per hour.

The same runs are also sampled (VmRSS of /proc/PID/status every `SAMPLE_S`), which shows
where the peak comes from: the RSS just before the summary and figures (the last sample
before the plant's summary line, which `ssmp sil` prints once the loop and the summary
are done and before it draws), and the loop's steady growth (the least-squares slope of
the samples over the second half of the longer run's loop, per hour of control). The
peak of both lengths is the figures' (matplotlib: +40 MB over the loop's RSS, drawn from
the same 15,000 rows at 60 s and 240 s), so the peak row alone says little about the loop.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGET_MB_PER_H = 10.0
SAMPLE_S = 0.5  # VmRSS sampling period
LOOP_END = "plant: "  # the plant's summary line: the loop and the summary are done


def _vm_rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def peak_rss_mb(duration_s: float, pythonpath: str | None = None) -> tuple[float, float, int, list]:
    """(peak RSS in MB, wall seconds, cycles, samples) of one lockstep `ssmp sil` run;
    samples: (wall s, VmRSS MB, loop done) every `SAMPLE_S`."""
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"  # the plant's line appears when it is printed
    for key in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        env.pop(key, None)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    with tempfile.TemporaryDirectory(prefix="ssmp-mem-") as out:
        argv = [sys.executable, "-m", "ssmp_ctrl.cli", "sil", "--lockstep", "--bus", "virtual"]
        argv += ["--duration", f"{duration_s:g}", "--out", out]
        t0 = time.monotonic()
        log = Path(out) / "stdout.txt"
        samples: list[tuple[float, float, bool]] = []
        with log.open("w") as fh:
            proc = subprocess.Popen(argv, env=env, stdout=fh, stderr=subprocess.STDOUT)
            done = False
            while True:
                pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
                if pid:
                    break
                done = done or LOOP_END in log.read_text()
                rss = _vm_rss_mb(proc.pid)
                if rss is not None:
                    samples.append((time.monotonic() - t0, rss, done))
                time.sleep(SAMPLE_S)
        wall = time.monotonic() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            tail = " | ".join(log.read_text().splitlines()[-12:])
            raise SystemExit(f"ssmp sil --duration {duration_s:g}: exit {proc.returncode}: {tail}")
        summary = json.loads((Path(out) / "summary.json").read_text())
    return usage.ru_maxrss / 1024, wall, int(summary["cycles"]), samples


def _before_figures(samples: list) -> float:
    """VmRSS of the last sample before the loop-done line (the loop, the summary)."""
    before = [rss for _, rss, done in samples if not done]
    return before[-1] if before else float("nan")


def _steady_slope_mb_per_s(samples: list) -> float:
    """Least-squares slope (MB per wall s) of VmRSS over the second half of the loop."""
    loop = [(t, rss) for t, rss, done in samples if not done]
    if len(loop) < 4:
        return float("nan")
    t_end = loop[-1][0]
    half = [(t, rss) for t, rss in loop if t >= t_end / 2]
    n = len(half)
    mt = sum(t for t, _ in half) / n
    mr = sum(r for _, r in half) / n
    var = sum((t - mt) ** 2 for t, _ in half)
    return sum((t - mt) * (r - mr) for t, r in half) / var if var else float("nan")


def measure(lengths: tuple[float, float], pythonpath: str | None = None) -> dict:
    (rss1, wall1, n1, s1), (rss2, wall2, n2, s2) = (peak_rss_mb(t, pythonpath) for t in lengths)
    rate_hz = (n2 - n1) / (lengths[1] - lengths[0])
    per_hour = (rss2 - rss1) / (lengths[1] - lengths[0]) * 3600.0
    pre1, pre2 = _before_figures(s1), _before_figures(s2)
    loop_wall = max((t for t, _, done in s2 if not done), default=wall2)
    control_per_wall = lengths[1] / loop_wall  # control seconds per wall second, the loop
    steady = _steady_slope_mb_per_s(s2) / control_per_wall * 3600.0
    return {
        "lengths_s": list(lengths),
        "cycles": [n1, n2],
        "peak_rss_mb": [round(rss1, 1), round(rss2, 1)],
        "wall_s": [round(wall1, 1), round(wall2, 1)],
        "rate_hz": round(rate_hz),
        "mb_per_hour": round(per_hour, 1),
        "bytes_per_cycle": round((rss2 - rss1) * 2**20 / (n2 - n1), 1),
        "before_figures_mb": [round(pre1, 1), round(pre2, 1)],
        "before_figures_mb_per_hour": round((pre2 - pre1) / (lengths[1] - lengths[0]) * 3600, 1),
        "steady_mb_per_hour": round(steady, 1),
        "pythonpath": pythonpath,
    }


def row(m: dict) -> str:
    (t1, t2), (r1, r2) = m["lengths_s"], m["peak_rss_mb"]
    verdict = "met" if m["mb_per_hour"] <= TARGET_MB_PER_H else "missed"
    where = f" ({m['pythonpath']})" if m["pythonpath"] else ""
    return (
        f"| peak RSS, `ssmp sil --lockstep --bus virtual`{where} | {r1:.1f} MB after {t1:g} s, "
        f"{r2:.1f} MB after {t2:g} s | {m['mb_per_hour']:+.1f} MB per hour at "
        f"{m['rate_hz']} Hz ({m['bytes_per_cycle']:+.1f} B a cycle) | target "
        f"≤ {TARGET_MB_PER_H:g} MB/h — {verdict} |\n"
        f"| RSS before the summary and figures{where} | {m['before_figures_mb'][0]:.1f} MB "
        f"after {t1:g} s, {m['before_figures_mb'][1]:.1f} MB after {t2:g} s | "
        f"{m['before_figures_mb_per_hour']:+.1f} MB per hour | the loop's steady growth "
        f"(VmRSS slope over the second half of the {t2:g} s loop): "
        f"{m['steady_mb_per_hour']:+.1f} MB per hour of control |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--lengths",
        default="60,240",
        help="two run lengths in s (default 60,240: both figure series decimated to 15,000 rows)",
    )
    ap.add_argument("--pythonpath", action="append", default=[], help="also measure this tree")
    ap.add_argument("--json", type=Path, help="also write the results to this JSON file")
    args = ap.parse_args(argv)
    t1, t2 = (float(x) for x in args.lengths.split(","))
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    results = [measure((t1, t2))] + [measure((t1, t2), p) for p in args.pythonpath]
    for m in results:
        print(row(m))
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

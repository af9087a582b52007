"""Memory per hour of control: ``python bench/memory.py [--lengths 30,150] [--json F]``.

Peak RSS (the kernel's ru_maxrss of the process, from `os.wait4`) of ``ssmp sil
--lockstep --bus virtual`` (controller, plant thread, frame log, timeseries.csv,
summary and figures, all in one process) after two run lengths, and the growth between
them extrapolated to one hour of control at the configured rate (500 Hz):
(RSS₂ − RSS₁) / (T₂ − T₁) · 3600 s. Lockstep, so each length is exactly T · rate cycles
whatever the machine's load; the figures of both runs are drawn, from at most 20,000 rows.
``--pythonpath DIR`` measures another checkout (e.g. main) with the same command, side
by side. Target: ≤ 10 MB per hour.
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


def peak_rss_mb(duration_s: float, pythonpath: str | None = None) -> tuple[float, float, int]:
    """(peak RSS in MB, wall seconds, cycles) of one lockstep `ssmp sil` run."""
    env = dict(os.environ)
    for key in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        env.pop(key, None)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    with tempfile.TemporaryDirectory(prefix="ssmp-mem-") as out:
        argv = [sys.executable, "-m", "ssmp_ctrl.cli", "sil", "--lockstep", "--bus", "virtual"]
        argv += ["--duration", f"{duration_s:g}", "--out", out]
        t0 = time.monotonic()
        log = Path(out) / "stdout.txt"
        with log.open("w") as fh:
            proc = subprocess.Popen(argv, env=env, stdout=fh, stderr=subprocess.STDOUT)
            _, status, usage = os.wait4(proc.pid, 0)
        wall = time.monotonic() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            tail = " | ".join(log.read_text().splitlines()[-12:])
            raise SystemExit(f"ssmp sil --duration {duration_s:g}: exit {proc.returncode}: {tail}")
        summary = json.loads((Path(out) / "summary.json").read_text())
    return usage.ru_maxrss / 1024, wall, int(summary["cycles"])


def measure(lengths: tuple[float, float], pythonpath: str | None = None) -> dict:
    (rss1, wall1, n1), (rss2, wall2, n2) = (peak_rss_mb(t, pythonpath) for t in lengths)
    rate_hz = (n2 - n1) / (lengths[1] - lengths[0])
    per_hour = (rss2 - rss1) / (lengths[1] - lengths[0]) * 3600.0
    return {
        "lengths_s": list(lengths),
        "cycles": [n1, n2],
        "peak_rss_mb": [round(rss1, 1), round(rss2, 1)],
        "wall_s": [round(wall1, 1), round(wall2, 1)],
        "rate_hz": round(rate_hz),
        "mb_per_hour": round(per_hour, 1),
        "bytes_per_cycle": round((rss2 - rss1) * 2**20 / (n2 - n1), 1),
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
        f"≤ {TARGET_MB_PER_H:g} MB/h — {verdict} |"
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

"""The CAN cycle of two source trees side by side in one process: before / after a change.

``python bench/compare_trees.py OLD NEW [CYCLES]``, OLD and NEW two checkouts of the
repository (e.g. ``git archive COMMIT | tar -x -C DIR``). Each tree's modules are
imported in turn (ours dropped from `sys.modules` in between), so each tree's
`can_cycle.CycleRig` runs its own code; the two rigs and NEW's `FloorRig` then run
interleaved in blocks (`run_interleaved`), GC as in the loop, so that the machine's load
shows in all three alike. Prints one JSON line: the medians (µs), NEW/OLD, each per the
floor, the phase medians and the slack work, and the load average before and after.
Separate processes, one per tree, differ here by up to 2× with the machine's load; in
one process the ratio holds to a few per cent.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

OURS = ("ssmp_ctrl", "drivers", "hil_sim", "can_cycle", "common", "core", "sil", "busload",
        "sweep", "motor_drivers")  # fmt: skip


def load(tree: str):
    """`can_cycle` of `tree`, with the packages it imports from there."""
    for name in [k for k in sys.modules if k.split(".")[0] in OURS]:
        del sys.modules[name]
    sys.path[:0] = [os.path.join(tree, "bench"), tree]
    try:
        import can_cycle

        import ssmp_ctrl

        if not os.path.abspath(ssmp_ctrl.__file__).startswith(os.path.abspath(tree)):
            raise SystemExit(f"{tree}: ssmp_ctrl came from {ssmp_ctrl.__file__}")
    finally:
        del sys.path[:2]
    return can_cycle


def main(argv: list[str]) -> int:
    if len(argv) not in (2, 3):
        print(__doc__.splitlines()[2], file=sys.stderr)
        return 2
    n = int(argv[2]) if len(argv) == 3 else 4000
    tag = os.getpid()
    old_cycle = load(argv[0])
    old = old_cycle.CycleRig("virtual", f"trees-{tag}-old")
    new_cycle = load(argv[1])
    new = new_cycle.CycleRig("virtual", f"trees-{tag}-new")
    floor = new_cycle.FloorRig(f"trees-{tag}-floor")
    from ssmp_ctrl.runtime.gc_policy import GcDiscipline

    gcd = GcDiscipline()
    load0 = os.getloadavg()[0]
    gcd.start()
    try:
        new_cycle.run_interleaved([old, new, floor], n, 200, 250)
    finally:
        gcd.stop()
        for rig in (old, new, floor):
            rig.close()

    def med(rig) -> float:
        return float(np.median(rig.total_ns)) / 1e3

    def phases(rig) -> list[float]:
        return [round(float(x) / 1e3, 1) for x in np.median(np.concatenate(rig.phases), axis=0)]

    def slack(rig) -> float:
        return round(float(np.median(np.concatenate(rig.slack))) / 1e3, 1)

    o, w, f = med(old), med(new), med(floor)
    print(json.dumps({
        "cycles": n, "old_us": round(o, 1), "new_us": round(w, 1), "floor_us": round(f, 1),
        "new/old": round(w / o, 3), "old/floor": round(o / f, 3), "new/floor": round(w / f, 3),
        "phases_old_us": phases(old), "phases_new_us": phases(new),
        "slack_old_us": slack(old), "slack_new_us": slack(new),
        "load": [round(load0, 2), round(os.getloadavg()[0], 2)],
    }))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

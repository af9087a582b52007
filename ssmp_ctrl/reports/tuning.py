"""The search behind `params.Baseline`'s defaults: a grid of wheel-loop PI gains, each run
through the offline closed loop on the paper's three trajectories (`tune`, `select`)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

from ssmp_ctrl.core.trajectory import CLOSED_TRAJECTORIES, make_trajectory, offset_start
from ssmp_ctrl.params import Config
from ssmp_ctrl.sim.closed_loop import simulate

TUNE_KP = (5.0, 10.0, 20.0, 40.0, 80.0)  # N·m per rad/s
TUNE_KI_OVER_KP = (0.0, 2.5, 5.0, 10.0, 20.0)  # 1/s: the PI zero
# The best of that grid lay on its edge (K_i/K_p = 20), so it was extended along K_i:
TUNE_EXTRA = ((10.0, 400.0), (20.0, 800.0), (10.0, 800.0), (20.0, 1600.0), (5.0, 400.0),
              (10.0, 1600.0), (40.0, 1600.0), (20.0, 3200.0))  # fmt: skip
TUNE_TRAJECTORIES = CLOSED_TRAJECTORIES
TUNE_TOLERANCE = 0.01  # pick the lowest peak torque among costs within 1 % of the best


def tuning_cost(kp: float, ki: float, cfg: Config | None = None) -> dict:
    """RMS position error of the baseline on the nominal circle (60 s), square (80 s) and
    figure-eight (62.8 s), paper's start offset; `cost` is their mean (inf if one diverged).
    """
    cfg = cfg or Config()
    gains = dataclasses.replace(cfg.controller.baseline, kp_Nm_s_per_rad=kp, ki_Nm_per_rad=ki)
    ctl = dataclasses.replace(cfg.controller, law="baseline", baseline=gains)
    cfg = dataclasses.replace(cfg, controller=ctl)
    out: dict = {"kp": kp, "ki": ki}
    for name in TUNE_TRAJECTORIES:
        traj = make_trajectory(name)
        s = simulate(cfg, traj, traj.default_duration_s, offset_start(traj)).summary
        out[name] = math.inf if s["diverged"] else s["rms_position_error_m"]
        out[f"{name}_max_torque_Nm"] = s["max_abs_torque_Nm"]
    out["cost"] = sum(out[n] for n in TUNE_TRAJECTORIES) / len(TUNE_TRAJECTORIES)
    return out


def tune(
    kp_grid: Sequence[float] = TUNE_KP,
    zero_grid: Sequence[float] = TUNE_KI_OVER_KP,
    extra: Sequence[tuple[float, float]] = TUNE_EXTRA,
    workers: int = 2,
) -> tuple[dict, list[dict]]:
    """The search behind `params.Baseline`'s defaults: every (K_p, K_i = K_p·z) of the grids
    and the `extra` pairs through `tuning_cost`; (the pick of `select`, all rows best first).
    About 100 simulated minutes: several minutes on two cores."""
    from concurrent.futures import ProcessPoolExecutor

    pairs = [(kp, kp * z) for kp in kp_grid for z in zero_grid]
    pairs += [pair for pair in extra if pair not in pairs]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        rows = list(pool.map(tuning_cost, *zip(*pairs)))
    rows.sort(key=lambda row: row["cost"])
    return select(rows), rows


def select(rows: Sequence[dict], tolerance: float = TUNE_TOLERANCE) -> dict:
    """Of the rows whose cost is within `tolerance` of the best, the one whose largest peak
    torque (over the trajectories) is lowest: the position error is set by law (9) once the
    wheel loops are fast enough, and past that point more gain only buys torque."""
    best = min(row["cost"] for row in rows)
    near = [row for row in rows if row["cost"] <= best * (1 + tolerance)]
    return min(near, key=lambda row: max(row[f"{n}_max_torque_Nm"] for n in TUNE_TRAJECTORIES))

"""Figures of a log from its frames alone (no run.json): what the bus carried, decoded."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import (
    LocPose,
    LocVelocity,
    TorqueCommand,
    WheelFeedback,
    protocol_for,
)
from ssmp_ctrl.runtime.replay import read_log

WHEEL_NAMES = ("1 front-left", "2 rear-left", "3 front-right", "4 rear-right")


def plot_signals(path: Path, cfg: Config, out: Path) -> list[Path]:
    """Path (LocPose), wheel torques (commanded and measured), wheel speeds, lateral slip."""
    protocol = protocol_for(cfg)
    series: dict[str, list[tuple[float, float]]] = defaultdict(list)
    xy: list[tuple[float, float]] = []
    t0 = None
    for msg in read_log(path):
        try:
            f = protocol.decode(msg)
        except ValueError:
            continue
        if f is None:
            continue
        t0 = msg.timestamp if t0 is None else t0
        t = msg.timestamp - t0
        if isinstance(f, TorqueCommand):
            series[f"cmd{f.wheel}"].append((t, f.torque_Nm))
        elif isinstance(f, WheelFeedback):
            series[f"speed{f.wheel}"].append((t, f.speed_rad_s))
            series[f"meas{f.wheel}"].append((t, f.torque_Nm))
        elif isinstance(f, LocPose):
            xy.append((f.x_m, f.y_m))
        elif isinstance(f, LocVelocity):
            series["v_lat"].append((t, f.v_lat_mps))
    paths = []

    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    if xy:
        ax.plot(*zip(*xy), lw=1.2, label="LocPose")
        ax.legend(loc="best")
    ax.set(xlabel="x [m]", ylabel="y [m]", title=f"Path ({path.name})", aspect="equal")
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out / "path.png"))

    fig, axes = plt.subplots(3, 1, figsize=(7.5, 8.0), sharex=True)
    for w, name in enumerate(WHEEL_NAMES):
        for key, ax, ls in ((f"cmd{w}", axes[0], "-"), (f"meas{w}", axes[0], ":")):
            if series[key]:
                ax.plot(*zip(*series[key]), lw=0.9, ls=ls, label=f"{name} {key[:-1]}")
        if series[f"speed{w}"]:
            axes[1].plot(*zip(*series[f"speed{w}"]), lw=0.9, label=name)
    if series["v_lat"]:
        axes[2].plot(*zip(*series["v_lat"]), lw=0.9)
    axes[0].set_ylabel("torque [N·m]")
    axes[1].set_ylabel("wheel speed [rad/s]")
    axes[2].set_ylabel("lateral slip [m/s]")
    axes[2].set_xlabel("t [s] from the first frame")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(ncol=2, fontsize="x-small")
    axes[0].set_title(f"Signals ({path.name})")
    paths.append(_save(fig, out / "signals.png"))
    return paths


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

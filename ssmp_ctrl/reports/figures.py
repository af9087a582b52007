"""PNG figures of a run, like the paper's Figs. 3–10, plus torques and lateral slip."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ssmp_ctrl.core.record import COLUMNS, TimeSeries
from ssmp_ctrl.runtime.series import StreamedSeries

FIGURES = ("path.png", "errors.png", "torques.png", "slip.png")


def write_figures(ts: TimeSeries | StreamedSeries, out: Path, title: str = "") -> list[Path]:
    """Write the four figures into `out`; return their paths. They are drawn from the
    series decimated to at most 20,000 rows (`decimated()`), so a run of hours draws as
    fast, and in as little memory, as one of minutes."""
    a = ts.decimated().array()
    c = {name: a[:, i] for i, name in enumerate(COLUMNS)}
    t = c["t_s"]
    paths = [out / name for name in FIGURES]

    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    ax.plot(c["x_d_m"], c["y_d_m"], "--", color="0.5", lw=1.5, label="desired")
    ax.plot(c["x_m"], c["y_m"], color="C0", lw=1.2, label="actual")
    ax.plot(c["x_m"][:1], c["y_m"][:1], "o", color="C0", label="start")
    ax.set(xlabel="x [m]", ylabel="y [m]", title=f"Path {title}".strip(), aspect="equal")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    _save(fig, paths[0])

    fig, axes = plt.subplots(3, 1, figsize=(7.5, 6.5), sharex=True)
    for ax, key, label in zip(
        axes, ("e_x_m", "e_y_m", "e_phi_rad"), ("$e_x$ [m]", "$e_y$ [m]", r"$e_\varphi$ [rad]")
    ):
        ax.plot(t, c[key], lw=1.0)
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_title(f"Tracking errors {title}".strip())
    axes[-1].set_xlabel("t [s]")
    _save(fig, paths[1])

    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    for i, name in enumerate(("1 front-left", "2 rear-left", "3 front-right", "4 rear-right")):
        ax.plot(t, c[f"tau{i + 1}_Nm"], lw=1.0, ls="-" if i % 2 == 0 else ":", label=name)
    ax.set(xlabel="t [s]", ylabel="wheel torque [N·m]", title=f"Torques {title}".strip())
    ax.grid(alpha=0.3)
    ax.legend(ncol=4, fontsize="small", loc="upper right")
    _save(fig, paths[2])

    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    ax.plot(t, c["v_lat_mps"], lw=1.0, label=r"lateral slip $r\eta_3$")
    ax.plot(t, ts.wheel_radius_m * c["eta3_ref_rad_s"], lw=1.0, ls="--", label=r"$r\eta_{3ref}$")
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.set(xlabel="t [s]", ylabel="[m/s] (+ = right)", title=f"Lateral slip {title}".strip())
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right")
    if len(t) and np.all(np.isfinite(c["v_lat_mps"])):
        lim = float(np.percentile(np.abs(c["v_lat_mps"]), 99.5)) * 1.3 or 1.0
        ax.set_ylim(-lim, lim)
    _save(fig, paths[3])
    return paths


def _save(fig: plt.Figure, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

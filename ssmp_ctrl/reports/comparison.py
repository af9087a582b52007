"""The comparison report (`ssmp comparison`, `make comparison` → docs/comparison.md):
the paper's law, the slip-aware law and the baseline on the paper's trajectories, with
exact and mismatched models, run through `ssmp_ctrl.reports.sweep`."""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np

from ssmp_ctrl.core.trajectory import DEFAULT_START_OFFSET, make_trajectory
from ssmp_ctrl.output import ensure_out_dir, out_dir
from ssmp_ctrl.params import LAWS, Config, ranged
from ssmp_ctrl.reports.sweep import (
    DEFAULT_RANGES,
    METRIC_LABELS,
    MISMATCH_RANGES,
    Scenario,
    _g,
    csv_text,
    markdown_table,
    random_scenarios,
    run_sweep,
)


def add_comparison_arguments(p: argparse.ArgumentParser) -> None:
    """The options of `ssmp comparison`."""
    p.add_argument("--out", type=out_dir, default=Path("docs"), help="comparison.md goes here")
    p.add_argument(
        "--workers", type=ranged(int, 1, 1024), help="local processes (default: all cores)"
    )
    p.add_argument("--dask", metavar="ADDRESS", help="submit to this Dask scheduler instead")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--no-tuning",
        action="store_true",
        help="skip the baseline's gain search (about 100 simulated minutes)",
    )


def cmd_comparison(args: argparse.Namespace) -> int:
    """`ssmp comparison`: docs/comparison.md and its figures."""
    ensure_out_dir(args.out)
    path = write_comparison(
        args.out, args.workers, args.dask, not args.no_progress, tuning=not args.no_tuning
    )
    print(f"wrote {path}")
    return 0


COMPARISON_DURATIONS = {"circle": 60.0, "square": 80.0, "figure8": 2 * math.pi / 0.1}
COMPARISON_SEEDS = {"mismatch": 1, "sensing": 2}
COMPARISON_SAMPLES = {"mismatch": 6, "sensing": 4}
LAW_STYLES = {
    "paper": {"color": "C0", "lw": 1.3},
    "slip-aware": {"color": "C3", "lw": 1.3},
    "baseline": {"color": "C2", "lw": 1.3, "ls": "--"},
}
GROUP_TEXT = {
    "exact": "exact model: plant = controller's parameters, perfect measurement",
    "mismatch": "model mismatch: plant's m_t, I_p and I_xx, μ, f_r, r scaled at random "
    "(uniform: " + ", ".join(f"{k} ×[{lo:g}, {hi:g}]" for k, (lo, hi) in
                              MISMATCH_RANGES.items()) + "), perfect measurement",
    "sensing": "mismatch as above plus measurement noise (σ uniform in: x, y "
    f"[0, {DEFAULT_RANGES['noise_pos'][1]:g}] m, φ [0, {DEFAULT_RANGES['noise_phi'][1]:g}] "
    f"rad, η [0, {DEFAULT_RANGES['noise_eta'][1]:g}] rad/s) and a feedback delay of "
    f"{DEFAULT_RANGES['delay'][0]}–{DEFAULT_RANGES['delay'][1]} whole cycles",
}  # fmt: skip


def comparison_scenarios(samples: dict[str, int] | None = None) -> list[Scenario]:
    """The runs of docs/comparison.md: each law on each trajectory (one lap, or 60 s of the
    circle), exact; then the same `mismatch` and `sensing` samples for every law."""
    samples = COMPARISON_SAMPLES if samples is None else samples
    out = [
        Scenario(law=law, trajectory=traj, duration_s=dur, group="exact")
        for traj, dur in COMPARISON_DURATIONS.items()
        for law in LAWS
    ]
    for group, ranges in (("mismatch", MISMATCH_RANGES), ("sensing", DEFAULT_RANGES)):
        for traj, dur in COMPARISON_DURATIONS.items():
            out += random_scenarios(samples[group], COMPARISON_SEEDS[group], LAWS, (traj,),
                                    dur, ranges, group=group)  # fmt: skip
    return out


def write_comparison(
    out_dir: str | Path = "docs",
    workers: int | None = None,
    dask: object | None = None,
    progress: bool = True,
    samples: dict[str, int] | None = None,
    tuning: bool = True,
    saturation: bool = True,
) -> Path:
    """Run `comparison_scenarios` (and, with `tuning`, the baseline's gain search
    `tuning.tune` on the local cores), write out_dir/comparison.md, its figures and
    out_dir/figures/comparison/comparison.csv; return the report's path."""
    out_dir = Path(out_dir)
    fig_dir = out_dir / "figures" / "comparison"
    fig_dir.mkdir(parents=True, exist_ok=True)
    scenarios = comparison_scenarios(samples)
    exact = [s for s in scenarios if s.group == "exact"]
    rest = [s for s in scenarios if s.group != "exact"]
    t0 = time.perf_counter()
    exact_rows = run_sweep(exact, workers, dask, progress, keep_series=True)
    rows = exact_rows + run_sweep(rest, workers, dask, progress)
    searched = None
    if tuning:
        from ssmp_ctrl.reports.tuning import tune

        searched = tune(workers=workers or os.cpu_count() or 1)
    wall = time.perf_counter() - t0
    (fig_dir / "comparison.csv").write_text(csv_text(rows))
    figs = [_comparison_figure(traj, exact_rows, fig_dir) for traj in COMPARISON_DURATIONS]
    text = _comparison_report(rows, exact_rows, figs, out_dir, wall, searched)
    if saturation:  # the torque-limit sweep (`ssmp_ctrl.reports.saturation`)
        from ssmp_ctrl.reports import saturation as sat

        text += "\n" + sat.section(sat.run_all(workers))
    path = out_dir / "comparison.md"
    path.write_text(text)
    return path


def _comparison_figure(traj: str, exact_rows: list[dict], fig_dir: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = fig_dir / f"{traj}.png"
    fig, (ax_p, ax_e) = plt.subplots(1, 2, figsize=(12.5, 5.0))
    rows = [r for r in exact_rows if r["trajectory"] == traj]
    s0 = rows[0]["series"]
    ax_p.plot(s0[:, 4], s0[:, 5], color="0.5", lw=2.5, alpha=0.5, label="desired")
    for r in rows:
        s = r["series"]
        style = LAW_STYLES[r["law"]]
        ax_p.plot(s[:, 1], s[:, 2], label=r["law"], **style)
        ax_e.semilogy(s[:, 0], np.maximum(s[:, 7], 1e-5), label=r["law"], **style)
    ax_p.plot(s0[:1, 1], s0[:1, 2], "ko", ms=4, label="start")
    ax_p.set(xlabel="x [m]", ylabel="y [m]", aspect="equal", title=f"Path, {traj}, exact model")
    ax_e.set(xlabel="t [s]", ylabel="position error [m]", title="Position error (log scale)")
    for ax in (ax_p, ax_e):
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _row(rows: list[dict], group: str, traj: str, law: str) -> list[dict]:
    return [r for r in rows if (r["group"], r["trajectory"], r["law"]) == (group, traj, law)]


def _comparison_report(
    rows: list[dict],
    exact_rows: list[dict],
    figs: list[Path],
    out_dir: Path,
    wall: float,
    tuning: tuple[dict, list[dict]] | None = None,
) -> str:
    from ssmp_ctrl.params import Baseline, SlipAware

    cfg = Config()
    p, k = cfg.platform, cfg.controller
    bl, sa = Baseline(), SlipAware()
    n_runs = len(rows)
    searched = ""
    if tuning is not None:
        searched = f", plus the baseline's gain search: {len(tuning[1])} pairs of gains"
    simulated = sum(r["diverged_at_s"] or r["duration_s"] for r in rows)

    def val(group: str, traj: str, law: str, metric: str) -> float:
        vals = [r[metric] for r in _row(rows, group, traj, law) if not r["diverged"]]
        return float(np.mean(vals)) if vals else math.nan

    exact_metrics = (
        "rms_position_error_m", "final_position_error_m", "max_position_error_m",
        "final_abs_heading_error_rad", "final_abs_course_error_rad", "max_abs_torque_Nm",
        "energy_J",
    )  # fmt: skip
    head = ["trajectory", "law", *(METRIC_LABELS[m] for m in exact_metrics), "diverged"]
    exact_table = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in exact_rows:
        cells = [r["trajectory"], r["law"], *(_g(r[m]) for m in exact_metrics)]
        cells.append(f"yes, t = {r['diverged_at_s']:.2f} s" if r["diverged"] else "no")
        exact_table.append("| " + " | ".join(cells) + " |")

    c_paper = val("exact", "circle", "paper", "final_position_error_m")
    c_slip = val("exact", "circle", "slip-aware", "final_position_error_m")
    c_base = val("exact", "circle", "baseline", "final_position_error_m")
    m_paper = val("mismatch", "circle", "paper", "final_position_error_m")
    m_slip = val("mismatch", "circle", "slip-aware", "final_position_error_m")
    s_paper = val("sensing", "circle", "paper", "final_position_error_m")
    s_slip = val("sensing", "circle", "slip-aware", "final_position_error_m")
    m_base = val("mismatch", "circle", "baseline", "final_position_error_m")
    s_base = val("sensing", "circle", "baseline", "final_position_error_m")
    slip_exact = _row(exact_rows, "exact", "circle", "slip-aware")[0]["series"]
    late = slip_exact[:, 0] >= slip_exact[-1, 0] - 10.0
    tail_max = float(np.max(slip_exact[late, 7]))
    energy_spread = max(
        max(e) / min(e) - 1
        for t in COMPARISON_DURATIONS
        if (e := [val("exact", t, law, "energy_J") for law in LAWS])
    )
    v_d = make_trajectory("circle").at(0.0).v
    rolling = cfg.plant.friction.f_r * p.m_t * p.g * v_d * COMPARISON_DURATIONS["circle"]
    n_div = sum(r["diverged"] for r in rows)
    div_lines = [
        f"- {r['group']}, {r['law']} on the {r['trajectory']} (sample {r['index']}): "
        f"{r['reason']} at t = {r['diverged_at_s']:.2f} s"
        for r in rows if r["diverged"]
    ]  # fmt: skip

    def ratio(a: float, b: float) -> str:
        return f"{a / b:.2g}" if b > 0 and math.isfinite(a / b) else "n/a"

    def law_compare(group: str, traj: str, metric: str, scale: float = 1.0) -> str:
        return ", ".join(f"{law} {_g(val(group, traj, law, metric) * scale)}" for law in LAWS)

    sections = [
        "# Paper law vs slip-aware law vs baseline\n",
        "Generated by `ssmp comparison --out docs` (`make comparison`); do not edit by hand: every "
        f"number below is measured by the runs it describes ({n_runs} runs, "
        f"{simulated:.0f} simulated s{searched}; {wall:.0f} s of wall time on this machine, "
        "all included). The runs "
        "are listed in [figures/comparison/comparison.csv](figures/comparison/comparison.csv)."
        "\n",
        "## Set-up\n",
        f"The paper's platform and gains (`Config()`: m_t = {p.m_t:g} kg, I_p = {p.I_p:g} "
        f"kg·m², a = {p.a:g} m, b = {p.b:g} m, r = {p.r:g} m, k1 = {k.k1:g}, k2 = {k.k2:g}, "
        f"K_d = {k.K_d:g}) at {k.rate_hz:g} Hz, zero-order hold, no torque limit, Coulomb "
        "friction (per-wheel rolling resistance and lateral Coulomb friction, "
        f"μ = f_r = {cfg.plant.friction.mu:g}, sgn smoothed over "
        f"{cfg.plant.friction.sign_width_mps:g} m/s) in plant and controller. Start: the "
        f"trajectory's start + {DEFAULT_START_OFFSET} (m, m, rad). Circle 60 s, square one "
        f"lap (80 s), figure-eight one lap ({COMPARISON_DURATIONS['figure8']:.1f} s). The "
        "runs are `ssmp_ctrl.reports.sweep.run_scenario`: the offline loop of `ssmp simulate` with "
        "the measurement path of a sweep (noise, delay, the wheel radius the localization "
        "assumes). Three groups:\n",
        *(
            f"- **{g}**: {GROUP_TEXT[g]}"
            + (
                f"; {COMPARISON_SAMPLES[g]} samples (seed {COMPARISON_SEEDS[g]}), the same "
                "plants for every law"
                if g != "exact"
                else ""
            )
            + "."
            for g in GROUP_TEXT
        ),
        "",
        "Figures, all of the true state: position error √(e_x² + e_y²); 'final' = mean over "
        "the last 10 % of the run; heading error |φ − φ_d|; course error |φ − atan2(v_lat, v)"
        " − φ_d|, the direction of the platform's velocity against the path's (the "
        "slip-aware law turns the body away from the path by design, so its heading error "
        "is its crab angle); peak torque max |τ_i|; energy Σ_i ∫|τ_i·θ̇_i| dt with "
        "θ̇_i = η1 ∓ b·η2 (the mechanical work of the four drives, motoring and braking "
        "alike).\n",
        "## The three laws\n",
        "**paper** — law (9) (Samson, with the cosine the print lost) → law (10) with η3ref "
        "from the corrected (14): `controller.Controller`, unchanged "
        "(docs/reproduction.md).\n",
        "**slip-aware** (`ssmp_ctrl.core.slip_aware`) — the paper's cascade with law (9) applied "
        "in a frame turned by a crab angle. *Idea:* a skid-steering platform that turns "
        "slides sideways, roughly as a rigid body turning about a point of its long axis "
        "at a distance x_s ahead of the mass centre (the point that does not slide): "
        "v_lat ≈ x_s·ω. Law (9) assumes v_lat = 0, so on the circle the slip enters "
        "ė_y = −ω·e_x − v_lat + v_d·sin e_φ as a disturbance that only a standing heading "
        "error cancels, and e_y = −k1·e_φ/(k2·v_d) remains (docs/reproduction.md). To follow "
        "the path the body must lead the tangent by the crab angle δ with "
        "v_d·sin δ = x_s·ω_d. *Derivation:* (1) x̂, an estimate of x_s, from the measured "
        "lateral slip by normalised LMS, dx̂/dt = ω·(v_lat − x̂·ω)/(T_x·(ω² + ω_min²)); "
        "(2) δ* = asin(x̂·ω_d/v_d), read ahead on the trajectory by the filter's lag "
        "2/ω_n, through a critically damped second-order filter, so δ, δ̇ are states and "
        "δ̈ is algebraic; (3) law (9) on the errors ε in the frame of heading ψ = φ − δ, "
        "where the platform's velocity has components V = v·cos δ + v_lat·sin δ along and "
        "ν = v_lat·cos δ − v·sin δ across and ψ̇ = ω − δ̇: the error dynamics are those of "
        "§5.1 with (v, ω, v_lat) → (V, ψ̇, ν), and V_L = (k2/2)(ε_x² + ε_y²) + ε_ψ²/2 gives "
        "V̇_L = −k2·ε_x² − k1·ε_ψ² − k2·ε_y·ν, where the paper's law has −k2·e_y·v_lat; "
        "ν = 0 when the crab angle is right; (4) body references v_r = V_r·cos δ, "
        "ω_r = ψ̇_r + δ̇ with analytic derivatives (v̇_r = V̇_r·cos δ − V_r·sin δ·δ̇, "
        "ω̇_r = ψ̈_r + δ̈), then law (10) and (14) as the paper's. *Why not cancel the "
        "measured slip directly:* turning the frame by the measured side-slip angle "
        "atan(v_lat/v) makes ω_r contain its derivative, and v_lat follows ω within "
        "milliseconds; the mass centre lies behind the point that does not slide, so exact "
        "tracking of the mass centre has unstable zero dynamics (δ̇ = v_d·sin δ/x_s − ω_d, "
        "a repeller for x_s > 0). That variant limit-cycled in our runs, heading swinging "
        "by ±0.5 rad; hence the feed-forward and the slow estimate. *Limits:* it needs the "
        "measured η3 (on the robot: the LocVelocity frame); x_s is a rigid-body picture "
        "that depends on speed, load and friction, so where ω_d changes (the figure-eight) "
        "δ is only quasi-static; on the square ω_d = 0 between corners, so δ = 0 and the "
        "law is the paper's there; it does not reduce the slip or the energy it costs; "
        "and like the paper's law it relies on friction to keep η3 bounded. Gains: "
        f"ω_n = {sa.filter_rad_s:g} rad/s, T_x = {sa.adapt_time_s:g} s, "
        f"ω_min = {sa.min_turn_rate_rad_s:g} rad/s, x̂(0) = {sa.icr_prior_m:g} m, "
        f"|δ| ≤ {sa.max_slip_angle_rad:g} rad, v_d ≥ {sa.min_speed_mps:g} m/s in δ*; k1, "
        "k2, K_d as the paper's.\n",
        "**baseline** (`ssmp_ctrl.core.baseline`) — what most skid-steering robots run: law (9) "
        "with the same k1, k2 gives (v_r, ω_r); diff_drive_controller's kinematics turn it "
        "into wheel speeds, θ̇_L,R = (v_r ∓ ω_r·s/2)/r with the wheel separation "
        f"s = {bl.wheel_separation_multiplier:g}·2b; a PI loop per wheel "
        "(τ_i = K_p·e_i + K_i·∫e_i, clipped to the torque limit, conditional integration "
        "against wind-up) stands in for each drive's velocity mode, at the controller's "
        f"rate. K_p = {bl.kp_Nm_s_per_rad:g} N·m·s/rad, K_i = {bl.ki_Nm_per_rad:g} N·m/rad. "
        "No model of the platform and no η3. *Tuning:* " + baseline_tuning_text(tuning) + "\n",
        "## Results: exact model\n",
        "\n".join(exact_table) + "\n",
        "## Results: model mismatch, and mismatch with noise and delay\n",
        "Each cell: mean ± std [min, max] over the samples that did not diverge.\n",
        markdown_table([r for r in rows if r["group"] != "exact"]),
        "## What the runs show\n",
        f"**Circle, exact model.** Final position error: paper {_g(c_paper * 100)} cm, "
        f"slip-aware {_g(c_slip * 100)} cm ({ratio(c_paper, c_slip)}× smaller), baseline "
        f"{_g(c_base * 100)} cm. In the end every law moves parallel to the path (final "
        f"course error: {law_compare('exact', 'circle', 'final_abs_course_error_rad')} rad) "
        "with the same heading, the crab angle (final heading error: "
        f"{law_compare('exact', 'circle', 'final_abs_heading_error_rad')} rad). The paper's "
        "law and the baseline reach it only through a standing lateral error "
        "e_y = −k1·e_φ/(k2·v_d); the slip-aware law feeds it forward. Its error oscillates "
        "with a period of about 3 s (as the others do) and decays slowly: its largest value "
        f"over the last 10 s is {_g(tail_max * 100)} cm; x̂ converges with "
        f"T_x = {sa.adapt_time_s:g} s.\n",
        f"**Circle, mismatch.** Mean final position error: paper {_g(m_paper * 100)} cm, "
        f"slip-aware {_g(m_slip * 100)} cm, baseline {_g(m_base * 100)} cm; with noise and "
        f"delay: paper {_g(s_paper * 100)} cm, slip-aware {_g(s_slip * 100)} cm, baseline "
        f"{_g(s_base * 100)} cm (spread in the table above). The gain of the slip-aware "
        "law shrinks with the mismatch, and more with noise and delay, within these 60 s "
        "runs.\n",
        "**Square.** ω_d = 0 between corners: the slip-aware law is the paper's there "
        f"(rms position error, exact: {law_compare('exact', 'square', 'rms_position_error_m')}"
        " m). The baseline trades the corner transients differently: peak torque "
        f"{law_compare('exact', 'square', 'max_abs_torque_Nm')} N·m.\n",
        "**Figure-eight.** RMS position error, exact: "
        f"{law_compare('exact', 'figure8', 'rms_position_error_m')} m; final: "
        f"{law_compare('exact', 'figure8', 'final_position_error_m')} m.\n",
        "**Energy** (exact, circle / square / figure-eight, J): "
        + "; ".join(
            f"{law} "
            + " / ".join(_g(val("exact", t, law, "energy_J")) for t in COMPARISON_DURATIONS)
            for law in LAWS
        )
        + f". The laws differ by at most {energy_spread * 100:.2g} % on a trajectory: the "
        "energy goes into the motion, not the control. On the circle rolling resistance "
        f"alone, f_r·m_t·g·v_d·T, takes {rolling / 1e3:.3g} kJ; with the kinetic energy at "
        f"v_d only {0.5 * p.m_t * v_d**2:.3g} J, the rest is mostly the lateral friction "
        "of skidding.\n",
        f"**Divergence.** {n_div} of {n_runs} runs diverged"
        + (":\n" + "\n".join(div_lines) if div_lines else ".")
        + "\n",
        "## Figures\n",
        "Path and position error of each law on each trajectory, exact model:\n",
        *(f"![{f.stem}]({f.relative_to(out_dir).as_posix()})\n" for f in figs),
    ]
    return "\n".join(sections)


def baseline_tuning_text(tuning: tuple[dict, list[dict]] | None) -> str:
    """The *Tuning* paragraph of the baseline: the search `tuning.tune` as this run
    measured it (its best 12 pairs and the best P-only one), or that it was not run."""
    from ssmp_ctrl.params import Baseline
    from ssmp_ctrl.reports.tuning import (
        TUNE_EXTRA,
        TUNE_KI_OVER_KP,
        TUNE_KP,
        TUNE_TOLERANCE,
        TUNE_TRAJECTORIES,
    )

    grid = f"K_p ∈ {{{', '.join(f'{v:g}' for v in TUNE_KP)}}} N·m·s/rad × K_i/K_p ∈ {{"
    grid += ", ".join(f"{v:g}" for v in TUNE_KI_OVER_KP) + "} 1/s"
    n_grid = len(TUNE_KP) * len(TUNE_KI_OVER_KP)
    pairs = {(kp, kp * z) for kp in TUNE_KP for z in TUNE_KI_OVER_KP}
    n_extra = sum(1 for pair in TUNE_EXTRA if pair not in pairs)
    how = (
        f"a search on the nominal plant (`ssmp_ctrl.reports.tuning.tune`): the grid {grid}, "
        f"extended along K_i ({n_extra} more pairs, {n_grid + n_extra} in all), each pair run "
        f"on the {', '.join(TUNE_TRAJECTORIES)} (each trajectory's own duration) from the same "
        "start as here. Cost: the mean of the RMS position errors. The pick "
        f"(`reports.tuning.select`) is, among the pairs within {TUNE_TOLERANCE:.0%} of the "
        "best cost, the one with the lowest peak torque: once the wheel loops are fast "
        "enough law (9) sets the error, and more gain only buys torque. The same law (9) "
        "and gains k1, k2 as the paper's law; the paper's law was not tuned at all (its "
        "gains are the paper's). "
    )
    if tuning is None:
        return how + (
            "The search was not run by this report (`--no-tuning`): run `ssmp comparison` "
            "without it for the measured table.\n"
        )
    pick, rows = tuning
    bl = Baseline()
    defaults = (bl.kp_Nm_s_per_rad, bl.ki_Nm_per_rad)
    same = (pick["kp"], pick["ki"]) == defaults
    p_only = [r for r in rows if r["ki"] == 0.0][:1]
    shown = rows[:12] + [r for r in p_only if r not in rows[:12]]
    verdict = (
        f"The pick, K_p = {pick['kp']:g}, K_i = {pick['ki']:g}, "
        + ("is `params.Baseline`'s default." if same else
           f"is NOT `params.Baseline`'s default ({defaults[0]:g}, {defaults[1]:g}).")
    )  # fmt: skip
    head = (
        "| K_p [N·m·s/rad] | K_i [N·m/rad] | "
        + " | ".join(f"rms {t} [m]" for t in TUNE_TRAJECTORIES)
        + " | cost [m] | largest peak torque [N·m] |\n"
        + "|---:|---:|"
        + "---:|" * len(TUNE_TRAJECTORIES)
        + "---:|---:|\n"
    )
    lines = []
    for r in shown:
        peak = max(r[f"{t}_max_torque_Nm"] for t in TUNE_TRAJECTORIES)
        picked = r is pick or (r["kp"], r["ki"]) == (pick["kp"], pick["ki"])
        kp, ki, pk = f"{r['kp']:g}", f"{r['ki']:g}", f"{peak:.0f}"
        if picked:
            kp, ki, pk = f"**{kp}**", f"**{ki}**", f"**{pk}** (picked)"
        cells = [kp, ki, *(f"{r[t]:.4f}" for t in TUNE_TRAJECTORIES), f"{r['cost']:.4f}", pk]
        lines.append("| " + " | ".join(cells) + " |")
    return (
        how + f"Measured by this run (the best {min(12, len(rows))} of {len(rows)}, and the "
        f"best P-only pair). {verdict}\n\n" + head + "\n".join(lines) + "\n"
    )

"""`ssmp reproduce`: the paper's §6 runs, their figures and a report, docs/reproduction.md.

Six offline runs with the paper's parameters and gains (``Config()`` defaults): the
circle (60 s) and one lap of the square (80 s), each with plant and controller friction
both ``coulomb``, both ``paper`` and both ``none``. The report's prose is built from
the measured numbers, so regenerating it after a change keeps it true.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ssmp_ctrl.core.model import InertiaStar
from ssmp_ctrl.core.record import COLUMNS
from ssmp_ctrl.core.trajectory import DEFAULT_START_OFFSET, Circle, Square, Trajectory, offset_start
from ssmp_ctrl.output import write_json
from ssmp_ctrl.params import FRICTION_MODEL_NAMES, Config, Platform
from ssmp_ctrl.params import Controller as ControllerParams
from ssmp_ctrl.reports.figures import write_figures
from ssmp_ctrl.sim.closed_loop import DIVERGENCE_BOUND_M, simulate

FRICTIONS = FRICTION_MODEL_NAMES
LABELS = {"coulomb": "Coulomb friction", "paper": "the paper's F*", "none": "no friction"}
SETTLE_S = 1.0  # e_η and torques are judged outside [t0, t0 + SETTLE_S) of t = 0 and corners
DPI = 100
STYLES: dict[str, dict] = {
    "coulomb": {"color": "C0", "lw": 1.2},
    "paper": {"color": "C1", "lw": 3.0, "alpha": 0.6},
    "none": {"color": "C2", "lw": 1.2, "ls": "--"},
}


@dataclass(frozen=True)
class Case:
    """One run: a named trajectory, its duration, and the friction of plant and controller."""

    trajectory: str
    friction: str

    @property
    def name(self) -> str:
        return f"{self.trajectory}-{self.friction}"

    @property
    def duration_s(self) -> float:
        return DURATIONS[self.trajectory]


TRAJECTORIES: dict[str, Callable[[], Trajectory]] = {"circle": Circle, "square": Square}
DURATIONS = {"circle": 60.0, "square": 80.0}
CASES = tuple(Case(t, f) for t in TRAJECTORIES for f in FRICTIONS)


@dataclass
class CaseResult:
    """A run's summary and time series (rows in the order of `record.COLUMNS`)."""

    case: Case
    summary: dict
    data: np.ndarray

    def col(self, name: str) -> np.ndarray:
        return self.data[:, COLUMNS.index(name)]


def case_config(friction: str, base: Config | None = None) -> Config:
    """`base` (default: the paper's) with plant and controller friction set to `friction`."""
    cfg = base or Config()
    ctl = dataclasses.replace(
        cfg.controller, friction=dataclasses.replace(cfg.controller.friction, model=friction)
    )
    plant = dataclasses.replace(
        cfg.plant, friction=dataclasses.replace(cfg.plant.friction, model=friction)
    )
    return dataclasses.replace(cfg, controller=ctl, plant=plant)


def run_case(
    case: Case, fig_dir: Path | None = None, bound_m: float = DIVERGENCE_BOUND_M
) -> CaseResult:
    """Simulate `case`; with `fig_dir`, write its figures and summary.json there."""
    traj = TRAJECTORIES[case.trajectory]()
    initial = offset_start(traj)
    res = simulate(case_config(case.friction), traj, case.duration_s, initial, bound_m)
    summary = {**res.summary, "case": case.name, "initial_pose": list(initial)}
    if fig_dir is not None:
        fig_dir.mkdir(parents=True, exist_ok=True)
        write_figures(res.series, fig_dir, f"({case.trajectory}, {LABELS[case.friction]})")
        write_json(fig_dir / "summary.json", summary)
    return CaseResult(case, summary, res.series.array())


def _run_unbounded(case: Case) -> CaseResult:
    return run_case(case, None, math.inf)


def reproduce(out_dir: Path, workers: int = 2) -> Path:
    """Run `CASES`, write figures to out_dir/figures/<case>/ and the report
    out_dir/reproduction.md; return the report's path."""
    out_dir = Path(out_dir)
    fig_root = out_dir / "figures"
    fig_root.mkdir(parents=True, exist_ok=True)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        results = list(pool.map(run_case, CASES, [fig_root / c.name for c in CASES]))
        diverged = [r.case for r in results if r.summary["diverged"]]
        unbounded = dict(zip(diverged, pool.map(_run_unbounded, diverged)))
    overlays = [_overlay_figure(traj, results, fig_root) for traj in TRAJECTORIES]
    text = _report(results, unbounded, overlays, out_dir)
    path = out_dir / "reproduction.md"
    path.write_text(text)
    return path


# ---------------------------------------------------------------------------- analysis


def position_error(r: CaseResult) -> np.ndarray:
    return np.hypot(r.col("e_x_m"), r.col("e_y_m"))


def velocity_error(r: CaseResult) -> np.ndarray:
    """|r·e_η| per component, shape (n, 3): m/s, rad/s, m/s (e_η = η − η_r)."""
    rad = Config().platform.r
    names = (("eta1_rad_s", "eta1_r_rad_s"), ("eta2_rad_s", "eta2_r_rad_s"),
             ("eta3_rad_s", "eta3_ref_rad_s"))  # fmt: skip
    return np.abs(np.column_stack([r.col(a) - r.col(b) for a, b in names])) * rad


def corner_times(r: CaseResult) -> np.ndarray:
    """Times where φ_d jumps (the square's corners)."""
    phi_d = r.col("phi_d_rad")
    return r.col("t_s")[1:][np.abs(np.diff(phi_d)) > 0.5]


def settled_mask(r: CaseResult) -> np.ndarray:
    """True outside [t0, t0 + SETTLE_S) for t0 = 0 and each corner."""
    t = r.col("t_s")
    mask = t >= SETTLE_S
    for tc in corner_times(r):
        mask &= ~((t >= tc) & (t < tc + SETTLE_S))
    return mask


def max_torque(r: CaseResult) -> np.ndarray:
    return np.max(np.abs(r.data[:, COLUMNS.index("tau1_Nm") : COLUMNS.index("tau4_Nm") + 1]), 1)


def value_at(r: CaseResult, values: np.ndarray, t: float) -> float | None:
    """`values` at the sample nearest t, None past the end of the run."""
    ts = r.col("t_s")
    if t > ts[-1] + 1e-9:
        return None
    return float(values[int(np.argmin(np.abs(ts - t)))])


def first_time(r: CaseResult, cond: np.ndarray) -> float | None:
    idx = np.flatnonzero(cond)
    return float(r.col("t_s")[idx[0]]) if len(idx) else None


# ---------------------------------------------------------------------------- figures


def _overlay_figure(traj: str, results: Iterable[CaseResult], fig_root: Path) -> Path:
    """Position error vs time of the three friction models, log y; one PNG per trajectory."""
    path = fig_root / f"position-error-{traj}.png"
    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    corners: np.ndarray = np.array([])
    for r in results:
        if r.case.trajectory != traj:
            continue
        e = np.maximum(position_error(r), 1e-6)
        label = LABELS[r.case.friction] + (" (diverged)" if r.summary["diverged"] else "")
        ax.semilogy(r.col("t_s"), e, label=label, **STYLES[r.case.friction])
        corners = corner_times(r) if len(corner_times(r)) > len(corners) else corners
    ax.axhline(DIVERGENCE_BOUND_M, color="0.4", ls="--", lw=0.8, label="divergence bound")
    for tc in corners:
        ax.axvline(tc, color="0.7", ls=":", lw=0.8)
    ax.set(xlabel="t [s]", ylabel="position error $\\sqrt{e_x^2+e_y^2}$ [m]")
    ax.set_title(f"Position error, {traj}, plant = controller friction")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="lower right", fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------- report


def _g(x: float | None, digits: int = 3) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{digits}g}"


def _e(x: float) -> str:
    return f"{x:.1e}"


def _diverged(s: dict, data_end_s: float) -> str:
    return f"yes, t = {data_end_s:.2f} s" if s["diverged"] else "no"


def _report(
    results: list[CaseResult],
    unbounded: dict[Case, CaseResult],
    overlays: list[Path],
    out_dir: Path,
) -> str:
    cfg = Config()
    p, k = cfg.platform, cfg.controller
    by = {(r.case.trajectory, r.case.friction): r for r in results}
    lines: list[str] = []
    add = lines.append

    add("# Reproduction of §6: circle and square, three friction models\n")
    add(
        "Generated by `make report` (that is, `ssmp reproduce --out docs`); do not edit by "
        "hand: every number and most sentences below are computed from the runs. The paper: "
        'A. Mazur, W. Domski, M. Kaczmarek, M. Cholewiński, "New Approach to the Artificial '
        'Force Concept for Skid-steering Mobile Platform"; the errors of its print and how '
        "each was verified: [paper-errata.md](paper-errata.md).\n"
    )

    add("## Set-up\n")
    add(_setup(cfg, results))

    add("## Summary\n")
    add(
        "'final' is the mean over the last 10 % of the run, as in `summary.json`. A run is "
        f"stopped as diverged when the position error passes {DIVERGENCE_BOUND_M:g} m "
        "(as `ssmp simulate` does); its figures end there.\n"
    )
    add(
        "| trajectory | friction (plant = controller) | rms position error [m] | final "
        "position error [m] | max position error [m] | final abs heading error [rad] | "
        "max abs torque [N·m] | max abs lateral slip [m/s] | diverged |"
    )
    add("|---|---|---:|---:|---:|---:|---:|---:|---|")
    for r in results:
        s = r.summary
        add(
            f"| {r.case.trajectory} | {r.case.friction} | {_g(s['rms_position_error_m'])} | "
            f"{_g(s['final_position_error_m'])} | {_g(s['max_position_error_m'])} | "
            f"{_g(s['final_abs_heading_error_rad'])} | {_g(s['max_abs_torque_Nm'])} | "
            f"{_g(s['max_abs_lateral_slip_mps'])} | {_diverged(s, r.col('t_s')[-1])} |"
        )
    add("")
    add(_velocity_table(results))

    add("## What holds and what does not\n")
    add(_velocity_findings(results, p, k))
    add(_square_findings(by[("square", "coulomb")], p, k))
    add(_circle_coulomb_findings(by[("circle", "coulomb")], p, k))
    add(_divergence_findings(results, unbounded))
    add(_misprints(p, k))

    add("## Figures\n")
    add(
        "Position error of the three friction models overlaid (log scale; dotted lines: "
        "the square's corners):\n"
    )
    for path in overlays:
        add(f"![{path.stem}]({path.relative_to(out_dir).as_posix()})\n")
    for r in results:
        rel = f"figures/{r.case.name}"
        s = r.summary
        add(
            f"### {r.case.trajectory}, {LABELS[r.case.friction]} "
            f"(final position error {_g(s['final_position_error_m'])} m"
            + (f", diverged at t = {r.col('t_s')[-1]:.2f} s" if s["diverged"] else "")
            + ")\n"
        )
        add(f"![path]({rel}/path.png) ![errors]({rel}/errors.png)\n")
        add(
            f"Also: [torques]({rel}/torques.png), [lateral slip]({rel}/slip.png), "
            f"[summary.json]({rel}/summary.json).\n"
        )
    return "\n".join(lines).rstrip() + "\n"


def _setup(cfg: Config, results: list[CaseResult]) -> str:
    p, k, pl = cfg.platform, cfg.controller, cfg.plant
    f = pl.friction
    inits = {r.case.trajectory: r.summary["initial_pose"] for r in results}
    rows = [
        ("platform", f"m_t = {p.m_t:g} kg, I_p = {p.I_p:g} kg·m², I_xx = {p.I_xx:g} kg·m², "
         f"a = {p.a:g} m, b = {p.b:g} m, r = {p.r:g} m, g = {p.g:g} m/s²"),
        ("gains", f"k1 = {k.k1:g}, k2 = {k.k2:g}, K_d = {k.K_d:g} (as K_d·I₃)"),
        ("friction coefficients", f"μ = {f.mu:g}, f_r = {f.f_r:g}; sgn(v) ≈ "
         f"tanh(v / {f.sign_width_mps:g} m/s); plant and controller use the same model"),
        ("controller", f"{k.rate_hz:g} Hz, zero-order hold, torque limit "
         f"{'none' if math.isinf(k.torque_limit_Nm) else f'{k.torque_limit_Nm:g} N·m'}, "
         "perfect measurement of pose and η (η3 included)"),
        ("plant", f"model (6) with u_3add = 0, RK4 with sub-steps ≤ {pl.max_step_s * 1e3:g} ms"),
        ("circle", f"R = 10 m, ω = 0.1 rad/s (v_d = 1 m/s), {DURATIONS['circle']:g} s; "
         f"initial pose (x, y, φ) = {tuple(inits['circle'])}"),
        ("square", f"side 10 m, v_d = 0.5 m/s, one lap, {DURATIONS['square']:g} s; "
         f"initial pose (x, y, φ) = {tuple(inits['square'])}"),
    ]  # fmt: skip
    out = ["| | |", "|---|---|", *(f"| {a} | {b} |" for a, b in rows)]
    return (
        "The paper's parameters and gains of §6 (the defaults of `ssmp_ctrl.params.Config`):\n\n"
        + "\n".join(out)
        + f"\n\nThe initial pose is the trajectory's start plus {DEFAULT_START_OFFSET} "
        "(m, m, rad), "
        "the CLI's default; the paper gives none. η and η3ref start at zero.\n"
    )


def _velocity_table(results: list[CaseResult]) -> str:
    out = [
        "Velocity error r·|e_η| = r·|η − η_r| per component (m/s, rad/s, m/s): its largest "
        f"value in the first {SETTLE_S:g} s, once settled (t ≥ {SETTLE_S:g} s and not within "
        f"{SETTLE_S:g} s after a corner) and at the last settled sample:\n",
        "| run | max, t < 1 s | max, settled | last settled sample |",
        "|---|---|---|---|",
    ]
    for r in results:
        e, m = velocity_error(r), settled_mask(r)
        early = e[r.col("t_s") < SETTLE_S].max(0)
        settled = e[m].max(0) if m.any() else np.full(3, np.nan)
        last = e[m][-1] if m.any() else np.full(3, np.nan)
        out.append(
            f"| {r.case.name} | {' / '.join(map(_e, early))} | "
            f"{' / '.join(map(_e, settled))} | {' / '.join(map(_e, last))} |"
        )
    return "\n".join(out) + "\n"


def _velocity_findings(results: list[CaseResult], p: Platform, k: ControllerParams) -> str:
    early = {r.case: float(velocity_error(r)[r.col("t_s") < SETTLE_S].max()) for r in results}
    settled = {r.case: velocity_error(r)[settled_mask(r)].max(1) for r in results}
    median = max(float(np.median(v)) for v in settled.values())
    worst = max(results, key=lambda r: float(settled[r.case].max()))
    i = np.flatnonzero(settled_mask(worst))[int(np.argmax(settled[worst.case]))]
    t_w = float(worst.col("t_s")[i])
    w = p.r * worst.col("eta2_rad_s")
    crosses = bool(np.any(np.sign(w[max(0, i - 25) : i + 26]) != np.sign(w[i])))
    n_div = sum(r.summary["diverged"] for r in results)
    Ms = InertiaStar.of(p)
    M = np.array([[Ms.M11, Ms.M12, 0.0], [Ms.M12, Ms.M22, Ms.M23], [0.0, Ms.M23, Ms.M33]])
    taus = ", ".join(f"{x * 1e3:.1f}" for x in np.linalg.eigvalsh(M) / k.K_d)
    factor = min(early[c] / max(float(np.median(v)), 1e-300) for c, v in settled.items())
    held = "holds" if factor >= 100 else "does not hold"
    return (
        f"**Velocity error e_η: the paper's claim {held}.** In all {len(results)} runs, the "
        f"{n_div} diverging ones included, the largest component of r·|e_η| falls from "
        f"{_span(list(early.values()), 2)} (m/s or rad/s) just after the start to a median of "
        f"at most {median:.2g} once settled (a factor of {factor:.0f} or more; table above); "
        "the closed loop "
        "M*·ė_η = −(C* + K_d)·e_η has time constants "
        f"eig(M*)/K_d = {taus} ms. The worst settled value, {float(settled[worst.case].max()):.2g} "
        f"in {worst.case.name} at t = {t_w:.3g} s, comes "
        + ("as φ̇ changes sign, where the smoothed sgn of the friction switches within a few "
           "control periods and the sampled law lags it"
           if crosses else f"at φ̇ = {float(w[i]):.2g} rad/s")
        + ". The square's corners restart the transient: φ_d steps, so η_r jumps. The "
        "guarantee of (11)–(13) is on e_η only; whether the position follows depends on the "
        "lateral slip, which the law does not control.\n"
    )  # fmt: skip


def _square_findings(r: CaseResult, p: Platform, k: ControllerParams) -> str:
    t, e, tau = r.col("t_s"), position_error(r), max_torque(r)
    sq = Square()
    leg_s = sq.side_m / sq.speed_mps
    corners = corner_times(r)
    full = [tc for tc in corners if tc + leg_s <= t[-1] + 1e-9]  # a whole leg follows
    leg_end = [float(x) for tc in corners if (x := value_at(r, e, tc - 0.1)) is not None]
    peaks, peak_dt = [], []
    for tc in full:
        w = np.flatnonzero((t >= tc) & (t < tc + leg_s))
        i = w[np.argmax(e[w])]
        peaks.append(float(e[i]))
        peak_dt.append(float(t[i] - tc))
    tau_peaks = []
    for tc in corners:
        w = np.flatnonzero((t >= tc) & (t < tc + SETTLE_S))
        i = w[np.argmax(tau[w])]
        tau_peaks.append((float(tau[i]), float(t[i] - tc)))
    m = settled_mask(r)
    dphi = math.pi / 2
    predicted = k.K_d / (4 * p.r) * (k.k1 * dphi / p.b + sq.speed_mps * (1 - math.cos(dphi)))
    s = r.summary
    ok = not s["diverged"] and bool(leg_end) and max(leg_end) < 0.01
    last = corners[-1] if len(corners) and corners[-1] >= t[-1] - 1e-9 else None
    dt_max = max(dt for _, dt in tau_peaks) if tau_peaks else math.nan
    when = "at the corner sample itself" if dt_max == 0 else f"within {dt_max * 1e3:.0f} ms"
    start_tau = float(tau[t < SETTLE_S].max())
    return (
        f"**Square, Coulomb friction: the claim {'holds' if ok else 'does not hold'}.** "
        "The position error just before each corner (0.1 s before t = "
        f"{', '.join(f'{tc:g}' for tc in corners)} s) is "
        f"{_span([x * 1e3 for x in leg_end], 2)} mm. After each corner it spikes to "
        f"{_span(peaks)} m, {_span(peak_dt, 2)} s after the corner, and falls again"
        + (f" (the corner at t = {last:g} s is the run's last sample: the start of a "
           "second lap)" if last is not None else "")
        + f". The final heading error is {_g(s['final_abs_heading_error_rad'], 2)} rad.\n\n"
        "**Torque peaks at the corners.** The largest wheel torque within "
        f"{SETTLE_S:g} s of each corner is {_span([x for x, _ in tau_peaks])} N·m, {when}; "
        f"in the first {SETTLE_S:g} s (start from rest at an offset) it is {start_tau:.3g} N·m, "
        f"and elsewhere it stays below {_g(float(tau[m].max()))} N·m. At a corner φ_d steps "
        "by π/2, so e_φ, ω_r and v_r jump, and the term −K_d·e_η alone asks for "
        f"K_d/(4r)·(k1·(π/2)/b + v_d) = {predicted:.0f} N·m at the left (inner) wheels. "
        "A real drive's torque limit would clip these peaks (the runs have none).\n"
    )  # fmt: skip


def _span(xs: list[float], digits: int = 3) -> str:
    """'a–b' of the smallest and largest, or one number when they print alike."""
    if not xs:
        return "n/a"
    lo, hi = _g(min(xs), digits), _g(max(xs), digits)
    return lo if lo == hi else f"{lo}–{hi}"


def _circle_coulomb_findings(r: CaseResult, p: Platform, k: ControllerParams) -> str:
    t, e = r.col("t_s"), position_error(r)
    n = len(t)
    tail = slice(n - max(1, n // 10), None)
    prev = slice(n - 2 * max(1, n // 10), n - max(1, n // 10))
    circle = Circle()
    v_d, w_d = circle.radius_m * circle.omega_rad_s, circle.omega_rad_s
    v_lat = float(r.col("v_lat_mps")[tail].mean())
    w = p.r * float(r.col("eta2_rad_s")[tail].mean())
    e_x, e_y = float(r.col("e_x_m")[tail].mean()), float(r.col("e_y_m")[tail].mean())
    e_phi = float(r.col("e_phi_rad")[tail].mean())
    e_tail = float(e[tail].mean())
    pred_phi = math.asin((v_lat + w * e_x) / v_d)
    pred_y = -k.k1 * pred_phi / (k.k2 * v_d * math.sin(pred_phi) / pred_phi)
    change = abs(e_tail / float(e[prev].mean()) - 1)
    front, rear = p.a * w - v_lat, -p.a * w - v_lat  # lateral speed of the axles, + = left
    eps, mu = Config().plant.friction.sign_width_mps, Config().plant.friction.mu
    span = t[-1] - t[tail][0]
    return (
        "**Circle, Coulomb friction: bounded, but not zero.** "
        f"Over the last {span:.0f} s the position error is {e_tail * 100:.2g} cm on average "
        f"(it changed by {change * 100:.2g} % from the {span:.0f} s before"
        f"{': settled' if change < 0.05 else ''}), with e_x = {e_x * 100:.2g} cm, "
        f"e_y = {e_y * 100:.2g} cm, e_φ = {e_phi:.3g} rad. The lateral slip settles at "
        f"v_lat = {v_lat:.3g} m/s outwards ({v_lat / (p.a * w_d):.2g}·a·ω_d): the front axle "
        f"slides sideways at {front:.2g} m/s, the rear one at {rear:.2g} m/s. "
        "v_lat = a·ω would mean one axle not sliding at all; with sgn smoothed over "
        f"ε = {eps:g} m/s the slower axle slides at {min(abs(front), abs(rear)) / eps:.2g} ε, "
        "so this value depends on ε. Law (9) ignores the lateral slip, so it is cancelled "
        "through the errors themselves: ė_y = 0 needs v_d·sin e_φ = v_lat + ω·e_x, i.e. "
        f"e_φ = {pred_phi:.3g} rad (measured {e_phi:.3g}), and ω_r = ω_d then needs "
        f"k2·v_d·(sin e_φ/e_φ)·e_y = −k1·e_φ, i.e. e_y = {pred_y * 100:.3g} cm (measured "
        f"{e_y * 100:.3g} cm). The wheel torque is then at most "
        f"{_g(float(max_torque(r)[tail].max()))} N·m (the lateral friction moment "
        f"μ·m_t·g·a = {mu * p.m_t * p.g * p.a:.0f} N·m, shared by four wheels of radius r, "
        f"is {mu * p.m_t * p.g * p.a * p.r / (4 * p.b):.0f} N·m a wheel when the turning "
        "moment comes from the sides' torque difference alone: τ·4b/r); "
        f"the run's largest, {_g(r.summary['max_abs_torque_Nm'])} N·m, is at "
        f"t = {t[int(np.argmax(max_torque(r)))]:g} s, the start from rest.\n"
    )


def _divergence_findings(results: list[CaseResult], unbounded: dict[Case, CaseResult]) -> str:
    parts = [
        "**The paper's F* and no friction: nothing resists lateral slip.** F*₃ = 0 in both, "
        "so the centrifugal coupling of C* drives η3 unopposed, and once |v_lat| exceeds v_d "
        "no heading error can cancel it in ė_y = −ω·e_x − v_lat + v_d·sin e_φ.\n"
    ]
    for r in results:
        if r.case.friction == "coulomb":
            continue
        v_d = TRAJECTORIES[r.case.trajectory]().at(0.0).v
        t_slip = first_time(r, np.abs(r.col("v_lat_mps")) > v_d)
        s = r.summary
        line = f"- {r.case.trajectory}, {LABELS[r.case.friction]}: "
        if not s["diverged"]:
            parts.append(
                line + f"did not diverge (max position error {_g(s['max_position_error_m'])} "
                f"m, max lateral slip {_g(s['max_abs_lateral_slip_mps'])} m/s)."
            )
            continue
        line += (
            f"the position error passed {DIVERGENCE_BOUND_M:g} m at t = {r.col('t_s')[-1]:.2f} s"
        )
        if t_slip is not None:
            line += f"; |v_lat| first exceeded v_d = {v_d:g} m/s at t = {t_slip:.2f} s"
        u = unbounded.get(r.case)
        if u is not None:
            e_u, t_u = position_error(u), u.col("t_s")
            fin = np.isfinite(e_u) & np.isfinite(u.col("v_lat_mps"))
            i = int(np.flatnonzero(fin)[-1])
            end = (
                f"at t = {t_u[i]:g} s, where the simulation stopped on non-finite values"
                if u.summary["diverged"]
                else f"at the end, t = {t_u[i]:g} s"
            )
            line += (
                f". Run on without the bound, the error reaches {_g(float(e_u[i]))} m {end} "
                f"(lateral slip {_g(float(abs(u.col('v_lat_mps')[i])))} m/s)"
            )
        parts.append(line + ".")
    for traj in TRAJECTORIES:
        pair = [r for r in results if r.case.trajectory == traj and r.case.friction != "coulomb"]
        if len(pair) == 2:
            n = min(len(pair[0].data), len(pair[1].data))
            diff = float(np.max(np.abs(position_error(pair[0])[:n] - position_error(pair[1])[:n])))
            parts.append(
                f"- On the {traj}, the two runs differ in position error by at most "
                f"{_g(diff, 2)} m over their common {pair[0].col('t_s')[n - 1]:.1f} s"
                + (
                    ": the controller cancels the F* it shares with the plant, so the printed "
                    "F* changes the torques but hardly the motion."
                    if diff < 0.01 * DIVERGENCE_BOUND_M
                    else "."
                )
            )
    return "\n".join(parts) + "\n"


def _misprints(p: Platform, k: ControllerParams) -> str:
    Ms = InertiaStar.of(p)
    f = Config().plant.friction
    return f"""**The paper's F* is inconsistent.** As implemented (`friction.paper_star`),
its ẋ is read as η1 and ẏ as η2. Row 2 then equals the rolling-resistance moment summed
wheel by wheel. Row 1, g·m_t·μ·sgn(η2) = ±{p.g * p.m_t * f.mu:.0f}, is a forward force
with the sign of the rotation and without the factor r that every row of F* = Gᵀ F
carries (the per-wheel rolling resistance gives F*₁ = r·f_r·m_t·g =
{p.r * f.f_r * p.m_t * p.g:.1f} when all wheels roll forward). Row 3 is zero: the lateral
friction that makes a skid-steering platform skid (a moment up to μ·m_t·g·a =
{f.mu * p.m_t * p.g * p.a:.0f} N·m) is missing. `coulomb` (`friction.coulomb_star`) is
F* = Gᵀ F derived wheel by wheel as eq. (6) defines it (Kozłowski & Pazderski 2004):
rolling resistance f_r·N_i·sgn(v_xi) and lateral Coulomb friction μ·N_i·sgn(v_yi),
N_i = m_t·g/4.

**Misprints, as implemented.**
- Eq. (9) lost a cosine: the code uses v_r = v_d·cos e_φ − e_x and
  ω_r = ω_d − k1·e_φ − k2·(sin e_φ/e_φ)·v_d·e_y (Samson), with η̇_r differentiated
  analytically along the error dynamics (`kinematic.samson`), not by finite differences.
- Eq. (14): its left side is the derivative η̇3ref. The controller keeps η3ref as a state
  and integrates row 3 of (10) set to zero, M23·η̇2r + M33·η̇3r + (C*η_r)₃ + F*₃ −
  K_d·(η3 − η3r) = 0, exactly over each period with its forcing held (time constant
  M33/K_d = {Ms.M33 / k.K_d * 1e3:.1f} ms).
- I_xx is used as printed ({p.I_xx:g} kg·m² = 2·m_k·r²), not ½·m_k·r² of its formula.
- The §6 "G" is Gᵀ; B* acts on (u_L, u_R, u_3add), split to wheels as τ1 = τ2 = u_L/2,
  τ3 = τ4 = u_R/2.
"""


# ---------------------------------------------------------------------------- CLI

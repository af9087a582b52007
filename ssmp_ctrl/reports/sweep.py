"""Robustness sweeps (`ssmp sweep`); `ssmp_ctrl.reports.comparison` builds its report on them.

A `Scenario` is one offline run of one law on one trajectory, with the plant's
parameters scaled against the controller's (the controller keeps `Config()`'s, the
paper's), noise on the measurement, a feedback delay of whole control cycles, a torque
limit and a start offset. `run_scenario` runs it in the one offline closed loop
(`ssmp_ctrl.sim.closed_loop.run_closed_loop`, whose hooks give the measurement path:
noise, delay, the wheel-radius mismatch seen by the localization) and returns its
figures, judged on the true state. `run_sweep` runs many, in parallel on the local cores
(ProcessPoolExecutor) or on a Dask cluster, with a progress bar, and returns the rows in
scenario order, whatever order they finish in, so the same seed gives the same table. A
run that diverges (position error past the bound, a non-finite value, or an exception in
the plant) is kept, marked diverged, with its time and reason.

`write_table` writes sweep.csv (one row per run) and sweep.md (per law and trajectory:
runs, diverged, and each figure's mean ± std [min, max] over the runs that did not
diverge). `ssmp_ctrl.reports.comparison.write_comparison` runs the comparison campaign.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import itertools
import math
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ssmp_ctrl.core.record import METRICS, tracking_figures
from ssmp_ctrl.core.trajectory import CLOSED_TRAJECTORIES, DEFAULT_START_OFFSET, make_trajectory
from ssmp_ctrl.output import ensure_out_dir, out_dir
from ssmp_ctrl.params import LAWS, TRAJECTORIES, Config, ConfigError, Friction, Platform, ranged
from ssmp_ctrl.sim.closed_loop import DIVERGENCE_BOUND_M, TRUE_COLUMNS, Sensing, run_closed_loop


@dataclass(frozen=True)
class Scenario:
    """One run. Scales multiply the plant's parameter (the controller keeps the nominal one);
    noise is the σ of zero-mean Gaussian noise added to each measured quantity."""

    law: str = "paper"
    trajectory: str = "circle"
    duration_s: float = 20.0
    mass: float = 1.0  # plant m_t = nominal × this
    inertia: float = 1.0  # plant I_p and I_xx = nominal × this
    mu: float = 1.0  # plant lateral friction coefficient × this
    f_r: float = 1.0  # plant rolling resistance × this
    radius: float = 1.0  # plant wheel radius × this
    noise_pos: float = 0.0  # σ on x and y, m
    noise_phi: float = 0.0  # σ on φ, rad
    noise_eta: float = 0.0  # σ on η1, η2, η3, rad/s
    delay: int = 0  # the controller sees the measurement of `delay` cycles ago
    torque_limit: float = math.inf  # per wheel, N·m (the controller's saturation)
    offset_x: float = DEFAULT_START_OFFSET[0]  # start pose − trajectory start, m
    offset_y: float = DEFAULT_START_OFFSET[1]
    offset_phi: float = DEFAULT_START_OFFSET[2]  # rad
    seed: int = 0  # of the measurement noise
    group: str = ""  # a label for the tables
    index: int = 0  # the sample this run belongs to (the same for each law and trajectory)


# Keys of `Scenario` a sweep may vary, the form of their values, and the default ranges of
# a random sweep (uniform; `delay` uniform over the integers of the range).
AXES: dict[str, Callable[[str], float]] = {
    "mass": float, "inertia": float, "mu": float, "f_r": float, "radius": float,
    "noise_pos": float, "noise_phi": float, "noise_eta": float, "delay": int,
    "torque_limit": float, "offset_x": float, "offset_y": float, "offset_phi": float,
}  # fmt: skip
DEFAULT_RANGES: dict[str, tuple[float, float]] = {
    "mass": (0.8, 1.2),
    "inertia": (0.7, 1.3),
    "mu": (0.5, 1.5),
    "f_r": (0.5, 1.5),
    "radius": (0.97, 1.03),
    "noise_pos": (0.0, 0.01),
    "noise_phi": (0.0, 0.01),
    "noise_eta": (0.0, 0.05),
    "delay": (0, 2),
}
MISMATCH_RANGES = {k: DEFAULT_RANGES[k] for k in ("mass", "inertia", "mu", "f_r", "radius")}

METRIC_LABELS = {
    "rms_position_error_m": "rms position error [m]",
    "final_position_error_m": "final position error [m]",
    "max_position_error_m": "max position error [m]",
    "final_abs_heading_error_rad": "final heading error [rad]",
    "final_abs_course_error_rad": "final course error [rad]",
    "max_abs_torque_Nm": "peak torque [N·m]",
    "energy_J": "energy ∫Σ|τ·θ̇|dt [J]",
    "max_abs_lateral_slip_mps": "max lateral slip [m/s]",
}
TABLE_METRICS = (
    "rms_position_error_m", "final_position_error_m", "final_abs_heading_error_rad",
    "max_abs_torque_Nm", "energy_J",
)  # fmt: skip
SCENARIO_FIELDS = tuple(f.name for f in dataclasses.fields(Scenario))
RESULT_FIELDS = (*SCENARIO_FIELDS, "diverged", "diverged_at_s", "reason", *METRICS)  # + wall_s

# Columns of the arrays `run_scenario(..., keep_series=True)` returns (true state).
SERIES = TRUE_COLUMNS


# ---------------------------------------------------------------------------- one run


def scenario_configs(sc: Scenario, base: Config | None = None) -> tuple[Config, Platform, Friction]:
    """(the controller's config, the plant's platform, the plant's friction) of `sc`."""
    cfg = base or Config()
    ctl = dataclasses.replace(cfg.controller, law=sc.law, torque_limit_Nm=sc.torque_limit)
    p = cfg.platform
    plant_platform = dataclasses.replace(
        p, m_t=p.m_t * sc.mass, I_p=p.I_p * sc.inertia, I_xx=p.I_xx * sc.inertia,
        r=p.r * sc.radius,
    )  # fmt: skip
    f = cfg.plant.friction
    plant_friction = dataclasses.replace(f, mu=f.mu * sc.mu, f_r=f.f_r * sc.f_r)
    return dataclasses.replace(cfg, controller=ctl), plant_platform, plant_friction


def run_scenario(
    sc: Scenario, keep_series: bool = False, bound_m: float = DIVERGENCE_BOUND_M
) -> dict:
    """Run `sc` in the offline closed loop (`ssmp_ctrl.sim.closed_loop.run_closed_loop`);
    its row of figures (`RESULT_FIELDS`), plus "series" (an array of the `SERIES`
    columns, true state) when `keep_series`.

    Each cycle k: the true state is measured (pose, η; η3 as the localization sees it,
    v_lat/r with the controller's r), noise added, the measurement queued; the controller
    gets the one of cycle k − delay (the first one until then), the plant advances with
    its torques. Figures are of the true state: 'final' is the mean over the last 10 %."""
    wall0 = time.perf_counter()
    cfg, plant_platform, plant_friction = scenario_configs(sc)
    traj = make_trajectory(sc.trajectory)
    dt = 1.0 / cfg.controller.rate_hz
    d0 = traj.at(0.0)
    sensing = Sensing(
        noise_pos_m=sc.noise_pos, noise_phi_rad=sc.noise_phi, noise_eta_rad_s=sc.noise_eta,
        delay_cycles=sc.delay, slip_scale=plant_platform.r / cfg.platform.r, seed=sc.seed,
    )  # fmt: skip
    run = run_closed_loop(
        cfg, traj, sc.duration_s, (d0.x + sc.offset_x, d0.y + sc.offset_y, d0.phi + sc.offset_phi),
        plant_platform=plant_platform, plant_friction=plant_friction, sensing=sensing,
        bound_m=bound_m, keep_series=False, keep_true=True,
        catch=(ArithmeticError, ValueError),  # the plant or the law blew up
    )  # fmt: skip
    rows = run.true_rows
    assert rows is not None
    reason = run.reason
    if run.stop == "bound":
        reason = f"position error {run.stop_error_m:.3g} m passed {bound_m:g} m"
    elif run.stop == "non-finite":
        reason = "non-finite value"
    result = {f: getattr(sc, f) for f in SCENARIO_FIELDS}
    result.update(
        diverged=run.stop is not None,
        diverged_at_s=run.stop_t_s,
        reason=reason,
        **figures(rows, dt, plant_platform),
        wall_s=time.perf_counter() - wall0,
    )
    if keep_series:
        result["series"] = rows
    return result


def figures(rows: np.ndarray, dt: float, p: Platform) -> dict[str, float]:
    """The `METRICS` of a run's `SERIES` rows, those that are finite (NaN if none is)."""
    ok = rows[np.all(np.isfinite(rows), axis=1)]
    if len(ok) == 0:
        return {m: math.nan for m in METRICS}
    c = {name: ok[:, i] for i, name in enumerate(SERIES)}
    eta = ok[:, SERIES.index("eta1_rad_s") : SERIES.index("eta3_rad_s") + 1]
    tau = ok[:, SERIES.index("tau1_Nm") : SERIES.index("tau4_Nm") + 1]
    return tracking_figures(c["pos_err_m"], c["heading_err_rad"], eta, tau, dt, p)


# ---------------------------------------------------------------------------- scenarios


def random_scenarios(
    n: int,
    seed: int,
    laws: Sequence[str] = LAWS,
    trajectories: Sequence[str] = CLOSED_TRAJECTORIES,
    duration_s: float = 20.0,
    ranges: dict[str, tuple[float, float]] | None = None,
    fixed: dict[str, float] | None = None,
    group: str = "",
) -> list[Scenario]:
    """n samples drawn from `ranges` (uniform, in sorted key order, from `seed`), each run
    by every law on every trajectory: the laws meet the same plants."""
    ranges = DEFAULT_RANGES if ranges is None else ranges
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        values: dict = dict(fixed or {})
        for key in sorted(ranges):
            lo, hi = ranges[key]
            if AXES[key] is int:
                values[key] = int(rng.integers(int(lo), int(hi) + 1))
            else:
                values[key] = float(rng.uniform(lo, hi))
        out += _every_law(values, i, seed, laws, trajectories, duration_s, group)
    return out


def _every_law(
    values: dict, i: int, seed: int, laws: Sequence[str], trajectories: Sequence[str],
    duration_s: float, group: str,
) -> list[Scenario]:  # fmt: skip
    """Point i of a sweep for every law and trajectory; its noise seed derives from (seed, i)."""
    noise_seed = int(np.random.SeedSequence([seed, i]).generate_state(1)[0])
    return [
        Scenario(law=law, trajectory=traj, duration_s=duration_s, seed=noise_seed,
                 group=group, index=i, **values)
        for law, traj in itertools.product(laws, trajectories)
    ]  # fmt: skip


def grid_scenarios(
    grid: dict[str, Sequence[float]],
    seed: int,
    laws: Sequence[str] = LAWS,
    trajectories: Sequence[str] = CLOSED_TRAJECTORIES,
    duration_s: float = 20.0,
    group: str = "",
) -> list[Scenario]:
    """The cartesian product of `grid`'s values (keys in sorted order), for every law and
    trajectory; the noise seed of point i is derived from (seed, i)."""
    keys = sorted(grid)
    out = []
    for i, point in enumerate(itertools.product(*(grid[k] for k in keys))):
        values = {k: AXES[k](v) for k, v in zip(keys, point)}
        out += _every_law(values, i, seed, laws, trajectories, duration_s, group)
    return out


# ---------------------------------------------------------------------------- running


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, disable=not enabled, desc="sweep", unit="run", file=sys.stderr)


def run_sweep(
    scenarios: Sequence[Scenario],
    workers: int | None = None,
    dask: object | None = None,
    progress: bool = True,
    keep_series: bool = False,
) -> list[dict]:
    """Run every scenario; rows in the order of `scenarios`.

    Local by default: a ProcessPoolExecutor of `workers` processes (default: all cores;
    1 = in this process). `dask`: a scheduler address ("tcp://host:8786") or a
    `distributed.Client`; the same runs are submitted there instead."""
    results: list[dict | None] = [None] * len(scenarios)
    with _progress(len(scenarios), progress) as bar:
        if dask is not None:
            _run_dask(scenarios, dask, keep_series, results, bar)
        elif workers == 1:
            for i, sc in enumerate(scenarios):
                results[i] = run_scenario(sc, keep_series)
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                futures = {pool.submit(run_scenario, sc, keep_series): i
                           for i, sc in enumerate(scenarios)}  # fmt: skip
                for fut in as_completed(futures):
                    results[futures[fut]] = fut.result()
                    bar.update()
    return results  # type: ignore[return-value]


def _run_dask(scenarios, dask, keep_series, results, bar) -> None:
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise RuntimeError("--dask needs dask.distributed: pip install 'ssmp-ctrl[dask]'") from None
    client = dask if isinstance(dask, Client) else Client(str(dask))
    try:
        futures = client.map(run_scenario, list(scenarios), keep_series=keep_series, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in dask_completed(futures):
            results[index[fut.key]] = fut.result()
            bar.update()
    finally:
        if client is not dask:
            client.close()


# ---------------------------------------------------------------------------- tables


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "nan" if v != v else "-inf")
    return str(v)


def csv_text(rows: Iterable[dict]) -> str:
    """One line per run, the columns of `RESULT_FIELDS` (floats in full precision; the
    rows' wall_s is left out, so that the same runs give the same text)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(RESULT_FIELDS)
    for r in rows:
        w.writerow([_cell(r[f]) for f in RESULT_FIELDS])
    return buf.getvalue()


def _g(x: float, digits: int = 3) -> str:
    if not math.isfinite(x):
        return "—"
    return f"{x:.{digits}g}"


def spread(values: Sequence[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if len(a) == 0:
        return {"n": 0, "mean": math.nan, "std": math.nan, "min": math.nan, "max": math.nan}
    return {"n": len(a), "mean": float(a.mean()), "std": float(a.std(ddof=1)) if len(a) > 1
            else 0.0, "min": float(a.min()), "max": float(a.max())}  # fmt: skip


def _spread_cell(values: Sequence[float]) -> str:
    s = spread(values)
    if s["n"] == 0:
        return "—"
    if s["n"] == 1:
        return _g(s["mean"])
    return f"{_g(s['mean'])} ± {_g(s['std'], 2)} [{_g(s['min'])}, {_g(s['max'])}]"


def summary_groups(rows: Sequence[dict]) -> dict[tuple[str, str, str], list[dict]]:
    """Rows by (group, trajectory, law), in first-seen order."""
    groups: dict[tuple[str, str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["group"], r["trajectory"], r["law"]), []).append(r)
    return groups


def markdown_table(rows: Sequence[dict], metrics: Sequence[str] = TABLE_METRICS) -> str:
    """Per group, trajectory and law: runs, diverged, each figure as mean ± std [min, max]
    over the runs that did not diverge."""
    with_group = any(r["group"] for r in rows)
    head = (["group"] if with_group else []) + ["trajectory", "law", "runs", "diverged"]
    head += [METRIC_LABELS[m] for m in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (group, traj, law), rs in summary_groups(rows).items():
        ok = [r for r in rs if not r["diverged"]]
        n_div = len(rs) - len(ok)
        cells = ([group] if with_group else []) + [traj, law, str(len(rs)), str(n_div)]
        cells += [_spread_cell([r[m] for r in ok]) for m in metrics]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def sweep_markdown(rows: Sequence[dict], title: str, how: str) -> str:
    n_div = sum(r["diverged"] for r in rows)
    parts = [
        f"# {title}\n",
        how + "\n",
        "Each cell: mean ± std [min, max] over the runs that did not diverge; 'final' is the "
        "mean over the last 10 % of a run. Figures are of the true state (not the noisy, "
        "delayed measurement the controller saw).\n",
        markdown_table(rows),
    ]
    if n_div:
        parts.append(f"\nDiverged runs ({n_div}):\n")
        for r in rows:
            if r["diverged"]:
                parts.append(
                    f"- {r['law']} on the {r['trajectory']} (sample {r['index']}"
                    + (f", {r['group']}" if r["group"] else "")
                    + f"): {r['reason']} at t = {r['diverged_at_s']:.3f} s; "
                    + ", ".join(f"{k} = {_cell(r[k])}" for k in AXES if r[k] != _NOMINAL[k])
                )
        parts.append("")
    return "\n".join(parts)


_NOMINAL = {k: getattr(Scenario(), k) for k in AXES}


def write_table(rows: Sequence[dict], out_dir: Path, how: str = "") -> tuple[Path, Path]:
    """out_dir/sweep.csv and out_dir/sweep.md; their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out_dir / "sweep.csv", out_dir / "sweep.md"
    csv_path.write_text(csv_text(rows))
    md_path.write_text(sweep_markdown(rows, "Robustness sweep", how))
    return csv_path, md_path


# ---------------------------------------------------------------------------- CLI


def _key_values(text: str, what: str) -> tuple[str, list[str]]:
    key, sep, values = text.partition("=")
    key = key.strip().replace("-", "_")
    if not sep or key not in AXES or not values:
        raise ConfigError(
            f"command line: {what} {text!r}: expected KEY=... with KEY one of {', '.join(AXES)}"
        )
    return key, [v.strip() for v in values.split(",")]


def _number(key: str, text: str) -> float:
    try:
        return AXES[key](float(text)) if AXES[key] is int else float(text)
    except ValueError:
        raise ConfigError(f"command line: {key}: not a number: {text!r}") from None


def _names(text: str, allowed: Sequence[str], what: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in allowed]
    if bad or not names:
        raise ConfigError(f"command line: {what}: choose from {', '.join(allowed)} (got {text!r})")
    return names


def add_sweep_arguments(p: argparse.ArgumentParser) -> None:
    """The options of `ssmp sweep`."""
    p.add_argument("--laws", default=",".join(LAWS), help="comma-separated (default: all)")
    p.add_argument("--trajectories", default=",".join(CLOSED_TRAJECTORIES), help="comma-separated")
    p.add_argument(
        "--duration",
        type=ranged(float, 0.0, 3600.0, low_open=True, unit=" s"),
        default=20.0,
        help="seconds per run, ≤ 3600 (default 20)",
    )
    p.add_argument(
        "--samples", type=ranged(int, 1, 100_000), default=8, help="random samples (default 8)"
    )
    p.add_argument(
        "--seed", type=ranged(int, 0, 2**63 - 1), default=0, help="of the samples and the noise"
    )
    p.add_argument(
        "--ranges",
        choices=("all", "mismatch", "none"),
        default="all",
        help="default ranges: all (mismatch, noise, delay), mismatch (model only), none",
    )
    p.add_argument(
        "--range",
        action="append",
        default=[],
        metavar="KEY=LO,HI",
        help=f"sample KEY uniformly in [LO, HI]; KEY: {', '.join(AXES)}",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="hold KEY at VALUE in every run",
    )
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="a grid instead of random samples: the product of all --grid axes",
    )
    p.add_argument(
        "--workers", type=ranged(int, 1, 1024), help="local processes (default: all cores)"
    )
    p.add_argument("--dask", metavar="ADDRESS", help="submit to this Dask scheduler instead")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", type=out_dir, default=Path("out/sweep"), help="sweep.csv, sweep.md")


def scenarios_from_args(args: argparse.Namespace) -> tuple[list[Scenario], str]:
    """The runs `ssmp sweep` asks for, and a sentence saying how they were made."""
    laws = _names(args.laws, LAWS, "--laws")
    trajs = _names(args.trajectories, TRAJECTORIES, "--trajectories")
    if not (args.duration > 0 and math.isfinite(args.duration)):
        raise ConfigError(f"command line: --duration must be positive (got {args.duration})")
    fixed = {}
    for text in args.set:
        key, values = _key_values(text, "--set")
        if len(values) != 1:
            raise ConfigError(f"command line: --set {text!r}: one value")
        fixed[key] = _number(key, values[0])
    common = f"laws {', '.join(laws)}; trajectories {', '.join(trajs)}; {args.duration:g} s each"
    held = "; held: " + ", ".join(f"{k} = {v:g}" for k, v in fixed.items()) if fixed else ""
    if args.grid:
        grid = {}
        for text in args.grid:
            key, values = _key_values(text, "--grid")
            grid[key] = [_number(key, v) for v in values]
        for key, value in fixed.items():
            grid.setdefault(key, [value])
        axes = "; ".join(f"{k} ∈ {{{', '.join(f'{v:g}' for v in vs)}}}" for k, vs in grid.items())
        how = f"Grid: {axes}; {common}; seed {args.seed}{held}."
        return grid_scenarios(grid, args.seed, laws, trajs, args.duration), how
    ranges = {"all": DEFAULT_RANGES, "mismatch": MISMATCH_RANGES, "none": {}}[args.ranges]
    ranges = dict(ranges)
    for text in args.range:
        key, values = _key_values(text, "--range")
        if len(values) != 2:
            raise ConfigError(f"command line: --range {text!r}: expected KEY=LO,HI")
        lo, hi = (_number(key, v) for v in values)
        if not lo <= hi:
            raise ConfigError(f"command line: --range {text!r}: LO must not exceed HI")
        ranges[key] = (lo, hi)
    for key in fixed:
        ranges.pop(key, None)
    if args.samples < 1:
        raise ConfigError(f"command line: --samples must be at least 1 (got {args.samples})")
    spans = ", ".join(f"{k} ∈ [{lo:g}, {hi:g}]" for k, (lo, hi) in sorted(ranges.items()))
    how = (
        f"Random: {args.samples} samples (seed {args.seed}), uniform: {spans or 'nominal'}; "
        f"{common}{held}."
    )
    return random_scenarios(args.samples, args.seed, laws, trajs, args.duration, ranges, fixed), how


def cmd_sweep(args: argparse.Namespace) -> int:
    """`ssmp sweep`: run the scenarios, write sweep.csv and sweep.md, print the table."""
    scenarios, how = scenarios_from_args(args)
    ensure_out_dir(args.out)
    how += " Scales multiply the plant's parameter; the controller keeps the nominal one."
    t0 = time.perf_counter()
    rows = run_sweep(scenarios, args.workers, args.dask, progress=not args.no_progress)
    wall = time.perf_counter() - t0
    csv_path, md_path = write_table(rows, args.out, how)
    print(markdown_table(rows), end="")
    simulated = sum(r["diverged_at_s"] or r["duration_s"] for r in rows)
    n_div = sum(r["diverged"] for r in rows)
    print(
        f"{len(rows)} runs ({n_div} diverged), {simulated:.0f} simulated s in {wall:.1f} s; "
        f"wrote {csv_path} and {md_path}"
    )
    return 0

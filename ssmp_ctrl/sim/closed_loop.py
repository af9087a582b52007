"""The offline closed loop: the controller at a fixed rate, zero-order hold, the RK4 plant.

One loop (`run_closed_loop`) with hooks serves `ssmp simulate` (`simulate`: perfect
sensing), the sweep's `run_scenario` (`ssmp_ctrl.reports.sweep`: model mismatch through
the plant's own platform and friction, measurement noise, a delay of whole cycles, the
localization's η3 seen with the controller's wheel radius) and the benchmarks' replayed
inputs (`on_cycle`). Each cycle k at t = k·dt: the true state is measured (`Sensing`),
the controller gets the measurement of cycle k − delay (the first one until then), the
plant advances one period under its torques. The run stops early when the true position
error passes the bound or a torque or the error is not finite.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ssmp_ctrl.core.controller import ControlOutput, Measurement
from ssmp_ctrl.core.kinematic import tracking_error
from ssmp_ctrl.core.laws import TrackingController, make_controller
from ssmp_ctrl.core.model import side_torques
from ssmp_ctrl.core.path_metrics import path_errors
from ssmp_ctrl.core.record import TimeSeries, summarize
from ssmp_ctrl.core.trajectory import Trajectory
from ssmp_ctrl.params import Config, Friction, Platform
from ssmp_ctrl.sim.plant import Plant, PlantState

DIVERGENCE_BOUND_M = 10.0  # a run whose true position error passes this has diverged

# Columns of `ClosedLoopRun.true_rows` (the true state, not the measured one).
TRUE_COLUMNS = ("t_s", "x_m", "y_m", "phi_rad", "x_d_m", "y_d_m", "phi_d_rad", "pos_err_m",
                "heading_err_rad", "eta1_rad_s", "eta2_rad_s", "eta3_rad_s",
                "tau1_Nm", "tau2_Nm", "tau3_Nm", "tau4_Nm")  # fmt: skip


@dataclass(frozen=True)
class Sensing:
    """How the controller sees the true state: σ of zero-mean Gaussian noise on each
    measured quantity (drawn from `seed`, six numbers a cycle, only when one σ > 0), a
    delay of whole control cycles, and η3 scaled by `slip_scale` (the lateral slip
    v_lat measured in m/s and divided by the controller's r, not the plant's). The
    default is perfect sensing."""

    noise_pos_m: float = 0.0  # on x and y
    noise_phi_rad: float = 0.0
    noise_eta_rad_s: float = 0.0  # on η1, η2, η3
    delay_cycles: int = 0
    slip_scale: float = 1.0
    seed: int = 0

    @property
    def perfect(self) -> bool:
        return self == PERFECT


PERFECT = Sensing()


@dataclass
class ClosedLoopRun:
    """What a run of `run_closed_loop` left: the controller's view (`series`, when kept),
    the true state (`true_rows`, `TRUE_COLUMNS`, when kept), the final plant state, the
    controller (its own state: η3ref, a time-scaling schedule), and
    why it stopped early (`stop`: None, ``"bound"``, ``"non-finite"`` or
    ``"exception"``; `reason` says more)."""

    cycles: int
    final_state: PlantState
    controller: TrackingController
    series: TimeSeries | None
    true_rows: np.ndarray | None
    stop: str | None = None
    stop_t_s: float | None = None
    stop_error_m: float | None = None
    reason: str | None = None


OnCycle = Callable[[int, float, PlantState, Measurement, ControlOutput], None]


def run_closed_loop(
    cfg: Config,
    trajectory: Trajectory,
    duration_s: float,
    initial: tuple[float, float, float],
    *,
    plant_platform: Platform | None = None,
    plant_friction: Friction | None = None,
    sensing: Sensing = PERFECT,
    bound_m: float = DIVERGENCE_BOUND_M,
    keep_series: bool = True,
    keep_true: bool = False,
    catch: tuple[type[BaseException], ...] = (),
    on_cycle: OnCycle | None = None,
    end_when: Callable[[TrackingController], bool] | None = None,
) -> ClosedLoopRun:
    """Run `cfg`'s controller (its law, gains and platform) against a plant of
    `plant_platform` and `plant_friction` (default: the config's, i.e. no mismatch) for
    t in [0, duration_s). `keep_series`: the controller's view as a `TimeSeries`
    (measurement fed to it, its output); `keep_true`: the true-state rows. Exceptions of
    the `catch` types (the plant or the law blowing up) end the run as ``"exception"``,
    without the row of the cycle that raised. `on_cycle(k, t, state, m, out)` sees every
    cycle before the plant advances; `end_when(controller)`, asked after each advance,
    ends the run early (not a stop) when True."""
    dt = 1.0 / cfg.controller.rate_hz
    ctl = make_controller(cfg.platform, cfg.controller, trajectory)
    plant = Plant(
        plant_platform or cfg.platform, plant_friction or cfg.plant.friction, cfg.plant.max_step_s
    )
    state = PlantState(*initial)
    n = round(duration_s / dt)
    series = TimeSeries(cfg.platform.r) if keep_series else None
    rows = np.full((n, len(TRUE_COLUMNS)), np.nan) if keep_true else None
    perfect = sensing.perfect  # then the controller's own error is the true error
    noisy = sensing.noise_pos_m > 0 or sensing.noise_phi_rad > 0 or sensing.noise_eta_rad_s > 0
    rng = np.random.default_rng(sensing.seed) if noisy else None
    s_pos, s_phi, s_eta = sensing.noise_pos_m, sensing.noise_phi_rad, sensing.noise_eta_rad_s
    slip_scale, delay = sensing.slip_scale, sensing.delay_cycles
    queue: deque[Measurement] = deque()
    run = ClosedLoopRun(n, state, ctl, series, rows)
    k = 0
    try:
        for k in range(n):
            t = k * dt
            eta = state.eta
            if perfect:
                m = Measurement(state.x, state.y, state.phi, eta)
            else:
                eta_m = (eta[0], eta[1], eta[2] * slip_scale)
                if rng is not None:
                    e = rng.standard_normal(6)
                    m = Measurement(
                        state.x + s_pos * e[0], state.y + s_pos * e[1], state.phi + s_phi * e[2],
                        (eta_m[0] + s_eta * e[3], eta_m[1] + s_eta * e[4],
                         eta_m[2] + s_eta * e[5]),
                    )  # fmt: skip
                else:
                    m = Measurement(state.x, state.y, state.phi, eta_m)
            if delay:
                queue.append(m)
                if len(queue) > delay + 1:
                    queue.popleft()
                m = queue[0]
            out = ctl.step(m, t, dt)
            d = out.desired
            true = out.error if perfect else tracking_error(state.x, state.y, state.phi, d)
            err = math.hypot(true.e_x, true.e_y)
            if series is not None:
                series.append(t, m, out)
            if rows is not None:
                rows[k] = (t, state.x, state.y, state.phi, d.x, d.y, d.phi, err, true.e_phi,
                           *eta, *out.tau)  # fmt: skip
            if on_cycle is not None:
                on_cycle(k, t, state, m, out)
            finite = math.isfinite(err) and all(map(math.isfinite, out.tau))
            if not (finite and err <= bound_m):
                run.stop = "bound" if finite else "non-finite"
                run.stop_t_s, run.stop_error_m, run.cycles = t, err, k + 1
                break
            state = plant.advance(state, *side_torques(out.tau), dt)
            if end_when is not None and end_when(ctl):
                run.cycles = k + 1
                break
    except catch as exc:
        run.stop, run.stop_t_s, run.cycles = "exception", k * dt, k
        run.reason = f"{type(exc).__name__}: {exc}"
    run.final_state = state
    if rows is not None:
        run.true_rows = rows[: run.cycles]
    return run


@dataclass(frozen=True)
class SimResult:
    series: TimeSeries
    summary: dict
    final_state: PlantState


def simulate(
    cfg: Config,
    trajectory: Trajectory,
    duration_s: float,
    initial: tuple[float, float, float],
    divergence_bound_m: float = DIVERGENCE_BOUND_M,
    schedule_end_s: float | None = None,
) -> SimResult:
    """`run_closed_loop` with perfect sensing and no mismatch; stop early when the
    position error passes the bound or anything is not finite (the summary then says
    ``diverged``). With a time-scaled reference, `schedule_end_s` ends the run once the
    reference has covered that much of its nominal schedule (duration_s still bounds it)."""

    def lap_covered(ctl: TrackingController) -> bool:
        schedule = getattr(ctl, "schedule", None)  # a time-scaled reference (core.time_scaling)
        return schedule is not None and schedule.s >= schedule_end_s

    run = run_closed_loop(
        cfg, trajectory, duration_s, initial, bound_m=divergence_bound_m,
        end_when=None if schedule_end_s is None else lap_covered,
    )  # fmt: skip
    reason = None
    if run.stop == "bound":
        reason = (
            f"position error {run.stop_error_m:.3g} m passed {divergence_bound_m} m "
            f"at t = {run.stop_t_s:.3f} s"
        )
    elif run.stop == "non-finite":
        reason = f"non-finite value at t = {run.stop_t_s:.3f} s"
    series = run.series
    assert series is not None
    dt = 1.0 / cfg.controller.rate_hz
    summary = summarize(series, cfg.platform, dt, reason is not None, reason)
    schedule = getattr(run.controller, "schedule", None)  # time-scaled (core.time_scaling)
    s_end = schedule.s if schedule is not None else len(series) * dt
    if len(series):
        a = series.array()
        summary.update(path_errors(trajectory, a[:, 0], a[:, 1], a[:, 2], s_end))
    summary["time_lost_s"] = len(series) * dt - s_end
    return SimResult(series, summary, run.final_state)

"""The pure math's speed: `Controller.step` beside its numpy matrix form, `Plant.advance`
over one period, and the offline closed loop `simulate`."""

from __future__ import annotations

import dataclasses
import math
import os
import time

import numpy as np
from common import INITIAL, Row, Settings, closed_loop_inputs, median_p99_us, time_calls

from ssmp_ctrl.core.controller import Controller, Measurement
from ssmp_ctrl.core.model import side_torques
from ssmp_ctrl.core.trajectory import Circle
from ssmp_ctrl.params import Config
from ssmp_ctrl.sim.closed_loop import simulate
from ssmp_ctrl.sim.plant import Plant

SCIPY_TARGET = 0.25  # issue 14: offline loop / solve_ivp reference


def bench_controller_step(s: Settings) -> list[Row]:
    """Controller.step beside ReferenceController.step (numpy, matrix form), same inputs."""
    cfg = Config()
    inp = closed_loop_inputs(cfg, 1_000)
    n = len(inp.times)
    note = f"{s.samples} calls, circle, {cfg.controller.friction.model} friction"
    closed = Controller(cfg.platform, cfg.controller, Circle())

    def step_closed(i: int) -> object:
        return closed.step(inp.measurements[i], inp.times[i], inp.dt)

    try:
        from ssmp_ctrl.core.reference import ReferenceController
    except ImportError as exc:  # the other implementation is not there
        (ns,) = time_calls([step_closed], s, n)
        med, p99 = median_p99_us(ns)
        missing = f"ssmp_ctrl.core.reference not importable: {exc}"
        return [
            ("Controller.step median", med, "µs", note),
            ("Controller.step p99", p99, "µs", note),
            ("ReferenceController.step median", math.nan, "µs", missing),
        ]
    ref = ReferenceController(cfg.platform, cfg.controller, Circle())

    def step_ref(i: int) -> object:
        return ref.step(inp.measurements[i], inp.times[i], inp.dt)

    ns_c, ns_r = time_calls([step_closed, step_ref], s, n)
    (c_med, c_p99), (r_med, r_p99) = median_p99_us(ns_c), median_p99_us(ns_r)
    return [
        ("Controller.step median", c_med, "µs", note + "; closed form"),
        ("Controller.step p99", c_p99, "µs", note),
        ("ReferenceController.step median", r_med, "µs", note + "; numpy matrix form"),
        ("ReferenceController.step p99", r_p99, "µs", note),
        ("reference / closed form, median", r_med / c_med, "x", "same run, interleaved"),
        ("reference / closed form, p99", r_p99 / c_p99, "x", "same run, interleaved"),
    ]


def bench_plant_advance(s: Settings) -> list[Row]:
    """Plant.advance over one control period (RK4 sub-steps), replaying closed-loop states."""
    cfg = Config()
    inp = closed_loop_inputs(cfg, 1_000)
    plant = Plant(cfg.platform, cfg.plant.friction, cfg.plant.max_step_s)
    n_sub = max(1, math.ceil(inp.dt / cfg.plant.max_step_s - 1e-9))

    def advance(i: int) -> object:
        return plant.advance(inp.states[i], *inp.sides[i], inp.dt)

    def reference(i: int) -> object:
        return plant.reference_advance(inp.states[i], *inp.sides[i], inp.dt)

    ns, ns_ref = time_calls([advance, reference], s, len(inp.states))
    med, p99 = median_p99_us(ns)
    ref_med, _ = median_p99_us(ns_ref)
    note = (
        f"{s.samples} calls, dt = {inp.dt * 1e3:g} ms = {n_sub} RK4 sub-steps, "
        f"{cfg.plant.friction.model} friction"
    )
    return [
        ("Plant.advance median", med, "µs", note + "; unrolled RK4 kernel"),
        ("Plant.advance p99", p99, "µs", note),
        ("Plant.reference_advance median", ref_med, "µs", "RK4 on Plant.rates as written"),
        ("reference / unrolled kernel, median", ref_med / med, "x", "same run, interleaved"),
    ]


def bench_offline_sim(s: Settings) -> list[Row]:
    """simulate() of the paper's circle at the default rate: wall time and real-time factor."""
    cfg = Config()
    walls = []
    for _ in range(s.sim_repeats):
        t0 = time.perf_counter_ns()
        res = simulate(cfg, Circle(), s.sim_s, INITIAL)
        walls.append((time.perf_counter_ns() - t0) / 1e9)
    wall = float(np.median(walls))
    simulated = res.summary["duration_s"]
    note = (
        f"circle {s.sim_s:g} s at {cfg.controller.rate_hz:g} Hz, {cfg.plant.friction.model} "
        f"friction, median of {s.sim_repeats}"
        + ("" if not res.summary["diverged"] else "; DIVERGED")
    )
    return [
        ("offline simulation wall time", wall, "s", note),
        ("offline simulation real-time factor", simulated / wall, "x", "simulated s / wall s"),
    ]


def reference_simulate(cfg: Config, trajectory, duration_s: float, initial) -> float:
    """The closed loop of `simulate` with the plant integrated by scipy's `solve_ivp`
    (RK45, its default tolerances) over each period instead of fixed-step RK4: the same
    controller, zero-order hold and time series. Returns the final position error (m)
    as `simulate`'s summary computes it."""
    from scipy.integrate import solve_ivp

    from ssmp_ctrl.core.laws import make_controller
    from ssmp_ctrl.core.record import TimeSeries, summarize

    dt = 1.0 / cfg.controller.rate_hz
    ctl = make_controller(cfg.platform, cfg.controller, trajectory)
    plant = Plant(cfg.platform, cfg.plant.friction, cfg.plant.max_step_s)
    series = TimeSeries(cfg.platform.r)
    s = [*initial, 0.0, 0.0, 0.0, 0.0, 0.0]
    for k in range(round(duration_s / dt)):
        t = k * dt
        m = Measurement(s[0], s[1], s[2], (s[5], s[6], s[7]))
        out = ctl.step(m, t, dt)
        series.append(t, m, out)
        u_L, u_R = side_torques(out.tau)
        sol = solve_ivp(
            lambda _t, y, u_L=u_L, u_R=u_R: plant.rates(y, u_L, u_R), (t, t + dt), s, method="RK45"
        )
        s = list(sol.y[:, -1])
    return summarize(series, cfg.platform, dt, False, None)["final_position_error_m"]


def bench_offline_vs_scipy(s: Settings) -> list[Row]:
    """The 60 s circle at 500 Hz: `simulate` against `reference_simulate`, alternately,
    with its accuracy: |final error − the final error with 0.25 ms RK4 sub-steps|."""
    cfg, traj, duration = Config(), Circle(), 60.0
    fine = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, max_step_s=0.25e-3))
    load1 = os.getloadavg()[0]
    ours, ref = [], []
    for _ in range(s.sim_repeats):
        t0 = time.perf_counter()
        res = simulate(cfg, traj, duration, INITIAL)
        ours.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ref_err = reference_simulate(cfg, traj, duration, INITIAL)
        ref.append(time.perf_counter() - t0)
    err = res.summary["final_position_error_m"]
    fine_err = simulate(fine, traj, duration, INITIAL).summary["final_position_error_m"]
    ratio = float(np.median(ours) / np.median(ref))
    met = "met" if ratio <= SCIPY_TARGET else "missed"
    acc = abs(err - fine_err)
    return [
        (
            "offline 60 s circle: simulate wall",
            float(np.median(ours)),
            "s",
            f"median of {s.sim_repeats}; {duration / np.median(ours):.0f}× real time; "
            f"load avg {load1:.2f}",
        ),
        (
            "offline 60 s circle: solve_ivp reference wall",
            float(np.median(ref)),
            "s",
            f"scipy RK45 per period, default tolerances; its final error {ref_err:.5f} m",
        ),
        (
            "offline 60 s circle: simulate / solve_ivp",
            ratio,
            "x",
            f"target ≤ {SCIPY_TARGET:g}: {met}",
        ),
        (
            "offline 60 s circle: |final error − 0.25 ms sub-steps|",
            acc,
            "m",
            f"target ≤ 1e-4 m: {'met' if acc <= 1e-4 else 'missed'}; final error {err:.6f} m, "
            f"with 0.25 ms sub-steps {fine_err:.6f} m",
        ),
    ]

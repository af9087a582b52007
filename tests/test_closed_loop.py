"""Closed-loop outcomes of `simulate` with the paper's numbers (Config(), 500 Hz), pinned
to the figures measured on this code. Start: trajectory start + (0.5, −0.5, 0.2)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ssmp_ctrl.core.record import COLUMNS
from ssmp_ctrl.core.trajectory import Circle, Desired, Square
from ssmp_ctrl.params import Config, Friction
from ssmp_ctrl.sim.closed_loop import SimResult, simulate

TAU = slice(COLUMNS.index("tau1_Nm"), COLUMNS.index("tau4_Nm") + 1)


def offset_start(trajectory) -> tuple[float, float, float]:
    d = trajectory.at(0.0)
    return (d.x + 0.5, d.y - 0.5, d.phi + 0.2)


def config(plant: str, controller: str) -> Config:
    c = Config()
    return dataclasses.replace(
        c,
        plant=dataclasses.replace(c.plant, friction=Friction(model=plant)),
        controller=dataclasses.replace(c.controller, friction=Friction(model=controller)),
    )


def columns(res: SimResult) -> dict[str, np.ndarray]:
    a = res.series.array()
    return {name: a[:, i] for i, name in enumerate(COLUMNS)}


def position_error(c: dict[str, np.ndarray]) -> np.ndarray:
    return np.hypot(c["e_x_m"], c["e_y_m"])


@pytest.fixture(scope="module")
def circle_70s() -> SimResult:
    """coulomb/coulomb circle for 70 s: φ_d = 0.1·t passes π at 31.4 s and 2π at 62.8 s."""
    return simulate(Config(), Circle(), 70.0, offset_start(Circle()))


@pytest.mark.slow
def test_square_tracks_to_a_fraction_of_a_mm_before_each_corner() -> None:
    """coulomb/coulomb square, 80 s. Measured: max position error in t ∈ [20k − 0.5, 20k)
    is 0.23 mm (k = 1), 0.13 mm (k = 2, 3, 4); after each corner it spikes to 1.11 m;
    the largest torque, 556 N·m, is at the first corner (t = 20 s)."""
    res = simulate(Config(), Square(), 80.0, offset_start(Square()))
    c = columns(res)
    t, err = c["t_s"], position_error(c)
    assert not res.summary["diverged"]
    for k in range(1, 5):
        before = (t >= 20 * k - 0.5) & (t < 20 * k)
        assert err[before].max() < 1e-3  # well below the 1 cm asked for
    for k in range(1, 4):
        after = (t >= 20 * k) & (t < 20 * k + 10)
        assert err[after].max() == pytest.approx(1.11, abs=0.02)
    assert res.summary["max_position_error_m"] == pytest.approx(1.11, abs=0.02)
    assert res.summary["max_abs_torque_Nm"] == pytest.approx(556.0, rel=0.02)
    assert res.summary["final_position_error_m"] == pytest.approx(2.7e-3, abs=0.5e-3)


@pytest.mark.slow
def test_circle_stays_bounded(circle_70s: SimResult) -> None:
    """coulomb/coulomb circle. Measured (70 s run): final (mean over the last 7 s)
    5.71 cm; over t ≥ 30 s between 3.7 and 7.7 cm; lateral slip r·η3 ≈ 5.8 cm/s
    (a·ω_d would be 8 cm/s); largest torque 219 N·m (the start from rest)."""
    s, c = circle_70s.summary, columns(circle_70s)
    t, err = c["t_s"], position_error(c)
    assert not s["diverged"]
    assert s["final_position_error_m"] == pytest.approx(0.0571, abs=0.003)
    second_half = t >= 30.0
    assert err[second_half].min() > 0.035
    assert err[second_half].max() < 0.08
    assert c["v_lat_mps"][second_half].mean() == pytest.approx(0.058, abs=0.003)
    assert s["max_position_error_m"] == pytest.approx(math.hypot(0.5, 0.5), rel=1e-9)  # t = 0
    assert s["max_abs_torque_Nm"] == pytest.approx(219.1, abs=1.0)


@pytest.mark.slow
@pytest.mark.parametrize("model", ["none", "paper"])
def test_circle_diverges_without_lateral_friction(model: str) -> None:
    """none/none and paper/paper: nothing resists lateral slip. Measured: position error
    0.72 m at 5 s, 3.73 m at 10 s; the run stops at t = 13.78 s when it passes the 10 m
    bound, with lateral slip 3.35 m/s."""
    res = simulate(config(model, model), Circle(), 60.0, offset_start(Circle()))
    s, c = res.summary, columns(res)
    assert s["diverged"] is True
    assert "passed 10.0 m" in s["reason"]
    assert s["duration_s"] == pytest.approx(13.78, abs=0.05)
    t, err = c["t_s"], position_error(c)
    assert err[np.searchsorted(t, 10.0)] == pytest.approx(3.73, abs=0.05)
    assert abs(c["v_lat_mps"][-1]) == pytest.approx(3.35, abs=0.05)


class PhiMod2Pi:
    """A trajectory whose φ_d is reported modulo 2π: it jumps by −2π where φ_d passes 2π."""

    def __init__(self, base):
        self.base = base
        self.default_duration_s = base.default_duration_s

    def at(self, t: float) -> Desired:
        d = self.base.at(t)
        return dataclasses.replace(d, phi=d.phi % (2 * math.pi))


@pytest.mark.slow
def test_no_spike_where_the_heading_passes_pi_and_2pi(circle_70s: SimResult) -> None:
    """Measured per-cycle changes within ±0.5 s of t = 10π and 20π s: |Δe_φ| ≤ 3.2e-5 rad,
    |Δτ| ≤ 1.2e-4 N·m, against 1.4e-4 rad and 3.9e-3 N·m over the whole run after 10 s."""
    c = columns(circle_70s)
    t = c["t_s"][1:]
    d_ephi = np.abs(np.diff(c["e_phi_rad"]))
    d_tau = np.abs(np.diff(circle_70s.series.array()[:, TAU], axis=0)).max(axis=1)
    settled = t > 10.0
    for t_wrap in (10 * math.pi, 20 * math.pi):
        window = np.abs(t - t_wrap) < 0.5
        assert d_ephi[window].max() < 1e-4
        assert d_tau[window].max() < 1e-3
        assert np.abs(c["e_phi_rad"][1:][window]).max() < 0.07
    assert d_ephi[settled].max() < 2e-4 and d_tau[settled].max() < 5e-3


@pytest.mark.slow
def test_a_wrapped_desired_heading_changes_nothing(circle_70s: SimResult) -> None:
    """φ_d reported modulo 2π (a 2π jump at 62.8 s) gives the same run, to the bit."""
    wrapped = simulate(Config(), PhiMod2Pi(Circle()), 70.0, offset_start(Circle()))
    a, b = circle_70s.series.array(), wrapped.series.array()
    phi_d = COLUMNS.index("phi_d_rad")
    assert np.abs(a[:, phi_d] - b[:, phi_d]).max() == pytest.approx(2 * math.pi)
    others = [i for i in range(len(COLUMNS)) if i != phi_d]
    np.testing.assert_array_equal(a[:, others], b[:, others])


class StraightLine:
    """Straight line from the origin at heading φ_d, 1 m/s."""

    default_duration_s = 5.0

    def __init__(self, phi_d: float):
        self.phi_d = phi_d

    def at(self, t: float) -> Desired:
        c, s = math.cos(self.phi_d), math.sin(self.phi_d)
        return Desired(t * c, t * s, self.phi_d, 1.0, 0.0, 0.0, 0.0)


@pytest.mark.slow
def test_heading_error_across_the_cut_is_small() -> None:
    """φ = π − ε against φ_d = −π + ε (ε = 0.01): e_φ = −2ε, not 2π − 2ε. Measured:
    |e_φ| ≤ 0.0201 rad throughout, max torque 106.9 N·m — as for the same problem rotated
    to φ_d = 0, φ = −2ε (to 1e-11 N·m), and less than the 108.1 N·m of a start with no
    heading error at all (the torque is that of leaving rest); an e_φ of 2π − 2ε would
    ask for ω_r ≈ −6.2 rad/s, about 4·10³ N·m per wheel."""
    eps = 0.01
    res = simulate(Config(), StraightLine(-math.pi + eps), 5.0, (0.0, 0.0, math.pi - eps))
    c = columns(res)
    assert c["e_phi_rad"][0] == pytest.approx(-2 * eps, abs=1e-12)
    assert np.abs(c["e_phi_rad"]).max() < 2.1 * eps
    rotated = simulate(Config(), StraightLine(0.0), 5.0, (0.0, 0.0, -2 * eps))
    np.testing.assert_allclose(
        res.series.array()[:, TAU], rotated.series.array()[:, TAU], atol=1e-9
    )
    no_error = simulate(Config(), StraightLine(0.0), 5.0, (0.0, 0.0, 0.0))
    assert res.summary["max_abs_torque_Nm"] == pytest.approx(106.9, abs=0.5)
    assert res.summary["max_abs_torque_Nm"] < no_error.summary["max_abs_torque_Nm"]
    assert res.summary["final_position_error_m"] < 3e-3


# --- the hooks of the one offline loop (run_closed_loop) ------------------------------------
def test_perfect_sensing_is_the_default_and_equals_an_explicit_unit_slip_scale() -> None:
    from ssmp_ctrl.sim.closed_loop import Sensing, run_closed_loop

    traj, cfg = Circle(), Config()
    a = run_closed_loop(cfg, traj, 1.0, offset_start(traj), keep_true=True)
    # an imperfect Sensing that measures the same: takes the other branch, same numbers
    b = run_closed_loop(cfg, traj, 1.0, offset_start(traj), keep_true=True, sensing=Sensing(seed=1))
    assert a.series.data == b.series.data
    assert np.array_equal(a.true_rows, b.true_rows)


def test_delay_feeds_the_controller_the_measurement_of_k_minus_delay() -> None:
    from ssmp_ctrl.sim.closed_loop import Sensing, run_closed_loop

    traj, cfg = Circle(), Config()
    seen: list = []
    run = run_closed_loop(
        cfg, traj, 0.1, offset_start(traj), keep_true=True, sensing=Sensing(delay_cycles=3),
        on_cycle=lambda k, t, state, m, out: seen.append((state, m)),
    )  # fmt: skip
    assert run.cycles == len(seen) == 50
    for k, (_, m) in enumerate(seen):
        state = seen[max(0, k - 3)][0]
        assert (m.x, m.y, m.phi, m.eta) == (state.x, state.y, state.phi, state.eta)
    rows = run.true_rows
    assert rows[:, 0].tolist() == [k * 0.002 for k in range(50)]
    assert rows[10, 1] == seen[10][0].x  # true rows hold the true state, not the delayed one


def test_noise_is_seeded_and_slip_scale_scales_eta3() -> None:
    from ssmp_ctrl.sim.closed_loop import Sensing, run_closed_loop

    traj, cfg = Circle(), Config()
    pairs = []
    sensing = Sensing(noise_pos_m=0.01, slip_scale=2.0, seed=3)
    run_closed_loop(cfg, traj, 0.02, offset_start(traj), sensing=sensing,
                    on_cycle=lambda k, t, s, m, out: pairs.append((s, m)))  # fmt: skip
    again = []
    run_closed_loop(cfg, traj, 0.02, offset_start(traj), sensing=sensing,
                    on_cycle=lambda k, t, s, m, out: again.append(m))  # fmt: skip
    assert [m for _, m in pairs] == again
    rng = np.random.default_rng(3)
    for s, m in pairs:
        e = rng.standard_normal(6)
        assert m.x == s.x + 0.01 * e[0] and m.phi == s.phi  # σ_phi = 0: e[2] drawn, unused
        assert m.eta == (s.eta[0], s.eta[1], s.eta[2] * 2.0)


def test_an_exception_of_the_caught_kind_ends_the_run_without_its_row() -> None:
    from ssmp_ctrl.sim.closed_loop import run_closed_loop

    def boom(k, t, state, m, out) -> None:
        if k == 7:
            raise ValueError("the plant blew up")

    traj = Circle()
    run = run_closed_loop(
        Config(), traj, 1.0, offset_start(traj), keep_true=True, catch=(ValueError,),
        on_cycle=boom,
    )  # fmt: skip
    assert (run.stop, run.cycles, run.reason) == ("exception", 7, "ValueError: the plant blew up")
    assert run.stop_t_s == 7 * 0.002 and len(run.true_rows) == 7
    with pytest.raises(ValueError):
        run_closed_loop(Config(), traj, 1.0, offset_start(traj), on_cycle=boom)

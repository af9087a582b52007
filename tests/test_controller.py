"""The dynamic law (10) with η3ref from (14): closed form against the matrix form,
saturation, and the Lyapunov function (12) along closed loops with an exact model."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from helpers import random_platform

from ssmp_ctrl.core.controller import Controller, Measurement, saturate
from ssmp_ctrl.core.model import InertiaStar, side_torques
from ssmp_ctrl.core.reference import ReferenceController, inertia_star
from ssmp_ctrl.core.trajectory import Circle, FigureEight, Line, Square
from ssmp_ctrl.params import Config, Friction
from ssmp_ctrl.params import Controller as ControllerParams
from ssmp_ctrl.sim.plant import Plant, PlantState

MODELS = ("coulomb", "paper", "none")


def random_measurement(rng: np.random.Generator, scale: float) -> Measurement:
    x, y = rng.uniform(-15, 15, 2)
    phi = float(rng.uniform(-8, 8))
    eta = rng.normal(scale=scale, size=3)
    return Measurement(float(x), float(y), phi, (float(eta[0]), float(eta[1]), float(eta[2])))


def assert_same_output(a, b, tau_scale: float) -> None:
    np.testing.assert_allclose(a.tau, b.tau, rtol=1e-10, atol=1e-11 * tau_scale)
    np.testing.assert_allclose(
        (a.error.e_x, a.error.e_y, a.error.e_phi),
        (b.error.e_x, b.error.e_y, b.error.e_phi),
        rtol=1e-12,
        atol=1e-12,
    )
    ra, rb = a.reference, b.reference
    np.testing.assert_allclose(
        (ra.v_r, ra.omega_r, ra.v_r_dot, ra.omega_r_dot),
        (rb.v_r, rb.omega_r, rb.v_r_dot, rb.omega_r_dot),
        rtol=1e-11,
        atol=1e-11,
    )
    np.testing.assert_allclose(a.eta_r, b.eta_r, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(a.eta_r_dot, b.eta_r_dot, rtol=1e-10, atol=1e-10)
    assert a.saturated == b.saturated
    assert a.desired == b.desired


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("model", MODELS)
def test_closed_form_equals_matrix_form(model: str, seed: int) -> None:
    """30 steps of each at random measurements, times and periods: torques, η_r, η̇_r,
    the errors, and the η3ref state after each step agree to rounding."""
    rng = np.random.default_rng(100 + seed)
    p = random_platform(rng) if seed else Config().platform
    params = ControllerParams(
        k1=float(rng.uniform(0.2, 3)),
        k2=float(rng.uniform(0.2, 3)),
        K_d=float(rng.uniform(5, 200)),
        friction=Friction(model=model, mu=float(rng.uniform(0.2, 1.2)), f_r=0.7),
    )
    for trajectory in (Circle(), Square(), FigureEight()):
        eta3_ref0 = float(rng.normal())
        closed = Controller(p, params, trajectory, eta3_ref=eta3_ref0)
        matrix = ReferenceController(p, params, trajectory, eta3_ref=eta3_ref0)
        for i in range(30):
            # Large η, η of the order of the friction sign width, and tiny η.
            scale = (5.0, 0.02 / p.r, 1e-6)[i % 3]
            m = random_measurement(rng, scale)
            t, dt = float(rng.uniform(0, 80)), float(rng.choice([1e-4, 2e-3, 1e-2]))
            a, b = closed.step(m, t, dt), matrix.step(m, t, dt)
            tau_scale = max(1.0, float(np.abs(b.tau).max()))
            assert_same_output(a, b, tau_scale)
            assert closed.eta3_ref == pytest.approx(matrix.eta3_ref, rel=1e-10, abs=1e-10)
            # u_3add = (B*⁻¹ w)₃ = 0: the third row of (10) is (14).
            assert abs(matrix.u_3add) <= 1e-12 * tau_scale


def test_eta3_ref_is_the_exact_solution_of_14_over_a_period() -> None:
    """With the measurement held, stepping η3ref over dt once or in 100 sub-periods gives
    the same value: the update is the exact solution of the linear ODE (14)."""
    cfg = Config()
    m = Measurement(0.3, -0.2, 0.1, (7.0, 0.5, 0.3))
    one = Controller(cfg.platform, cfg.controller, Circle(), eta3_ref=-1.0)
    many = Controller(cfg.platform, cfg.controller, Circle(), eta3_ref=-1.0)
    out = one.step(m, 1.0, 0.01)
    for _ in range(100):
        many.step(m, 1.0, 1e-4)
    assert one.eta3_ref == pytest.approx(many.eta3_ref, rel=1e-12)
    assert out.eta_r[2] == -1.0  # η_r uses the state at t; the update is for t + dt
    # Over a short period it moves at the rate η̇3ref that (14) gives.
    short = Controller(cfg.platform, cfg.controller, Circle(), eta3_ref=-1.0)
    assert (short.eta3_ref - short.step(m, 1.0, 1e-7).eta_r[2]) == 0.0
    assert (short.eta3_ref + 1.0) / 1e-7 == pytest.approx(out.eta_r_dot[2], rel=1e-5)
    assert abs(out.eta_r_dot[2]) > 10.0


def test_on_the_trajectory_the_torque_is_the_friction_feed_forward() -> None:
    """Exactly on a line at v_d = 1 m/s with η = η_d and η3ref = 0: no friction needs no
    torque; coulomb rolling resistance needs r·f_r·m_t·g/4 = 9.344 N·m per wheel."""
    cfg = Config()
    p = cfg.platform
    m = Measurement(2.0, 0.0, 0.0, (1.0 / p.r, 0.0, 0.0))
    for model, expected in (("none", 0.0), ("coulomb", p.r * p.m_t * p.g / 4)):
        params = dataclasses.replace(cfg.controller, friction=Friction(model=model))
        out = Controller(p, params, Line()).step(m, 2.0, 0.002)
        np.testing.assert_allclose(out.tau, [expected] * 4, atol=1e-12)
    assert p.r * p.m_t * p.g / 4 == pytest.approx(9.344, abs=1e-3)


def test_saturation_clips_each_wheel_and_flags() -> None:
    cfg = Config()
    limited = dataclasses.replace(cfg.controller, torque_limit_Nm=5.0)
    rng = np.random.default_rng(7)
    n_saturated = 0
    for _ in range(50):
        m = random_measurement(rng, 3.0)
        t = float(rng.uniform(0, 60))
        free = Controller(cfg.platform, cfg.controller, FigureEight()).step(m, t, 0.002)
        ctl = Controller(cfg.platform, limited, FigureEight())
        out = ctl.step(m, t, 0.002)
        raw = np.array(free.tau)
        np.testing.assert_array_equal(out.tau, np.clip(raw, -5.0, 5.0))
        assert out.saturated == bool(np.any(np.abs(raw) > 5.0))
        assert not free.saturated
        n_saturated += out.saturated
        # Saturation does not enter the controller's state.
        other = Controller(cfg.platform, cfg.controller, FigureEight())
        other.step(m, t, 0.002)
        assert ctl.eta3_ref == other.eta3_ref
        ref = ReferenceController(cfg.platform, limited, FigureEight()).step(m, t, 0.002)
        assert ref.saturated == out.saturated
        np.testing.assert_allclose(ref.tau, out.tau, rtol=1e-10)
    assert n_saturated > 40  # random states at these speeds mostly need > 5 N·m
    assert saturate((1.0, -2.0, 3.0, -4.0), 4.0) == ((1.0, -2.0, 3.0, -4.0), False)
    assert saturate((1.0, -2.0, 3.0, -4.5), 4.0) == ((1.0, -2.0, 3.0, -4.0), True)
    assert saturate((1e300, -1e300, 0.0, 0.0), math.inf) == ((1e300, -1e300, 0.0, 0.0), False)


# ---------------------------------------------------------------- Lyapunov function (12)


def lyapunov_run(
    model: str, trajectory, rate_hz: float, duration_s: float = 3.0
) -> tuple[np.ndarray, np.ndarray]:
    """V_k = ½ e_ηᵀ M* e_η and max|e_η| at the cycle instants t_k = k/rate, with
    e_η = η(t_k) − η_r(t_k), η_r(t_k) as the controller computes it at t_k (η3ref is
    its state at t_k). Exact model: the plant's friction is the controller's; no torque
    limit; start at the trajectory start + (0.5, −0.5, 0.2), at rest."""
    cfg = Config()
    f = Friction(model=model)
    params = dataclasses.replace(cfg.controller, friction=f, rate_hz=rate_hz)
    dt = 1.0 / rate_hz
    ctl = Controller(cfg.platform, params, trajectory)
    plant = Plant(cfg.platform, f, max_step_s=min(1e-3, dt))
    M_star = inertia_star(cfg.platform, 0.0)
    d0 = trajectory.at(0.0)
    s = PlantState(d0.x + 0.5, d0.y - 0.5, d0.phi + 0.2)
    V, e_max = [], []
    for k in range(round(duration_s * rate_hz) + 1):
        out = ctl.step(Measurement(s.x, s.y, s.phi, s.eta), k * dt, dt)
        e = np.array(s.eta) - np.array(out.eta_r)
        V.append(0.5 * e @ M_star @ e)
        e_max.append(np.abs(e).max())
        s = plant.advance(s, *side_torques(out.tau), dt)
    return np.array(V), np.array(e_max)


def rate_of_eq_13(rate_hz: float) -> float:
    """One-period factor V(t + h)/V(t) ≤ exp(−2 K_d h / λ_max(M*)) that (13) implies."""
    lam_max = float(np.linalg.eigvalsh(inertia_star(Config().platform, 0.0)).max())
    return math.exp(-2 * Config().controller.K_d / (rate_hz * lam_max))


# Measured (3 s runs, e_η in rad/s; V0 = 11.6 J on the circle, 0.345 J on the square):
#   model    rate   traj    max V_{k+1}/V_k (V_k > 1e-4 V0) / ρ   max ΔV / V0   max|e_η| last 0.5 s
#   none      500   circle  0.7839 / 0.7953                        3.3e-11       7.9e-4
#   none      500   square  0.7835 / 0.7953                        2.4e-10       2.0e-4
#   coulomb  2000   circle  0.9435 / 0.9443                        1.6e-9        1.1e-4
#   coulomb  2000   square  0.9435 / 0.9443                        6.2e-10       1.0e-5
#   paper    5000   circle  0.9772 / 0.9774                        2.6e-14       7.7e-5
#   paper    5000   square  0.9772 / 0.9774                        6.6e-10       6.8e-5
# The ratio sits just under ρ because the zero-order hold of one period gives
# (1 − h K_d / λ_max)² < exp(−2 h K_d / λ_max) for the slowest mode. Below 1e-4 V0
# V reaches a floor set by the hold (η_r drifts by ~h²η̈_r/2 within a period), where it
# may rise by the stated ΔV. Rates: see test_zoh_with_stiff_friction_breaks_monotonicity.
LYAPUNOV_CASES = [
    ("none", 500.0, Circle(), 1e-9, 2e-3),
    ("none", 500.0, Square(), 1e-9, 1e-3),
    ("coulomb", 2000.0, Circle(), 1e-8, 5e-4),
    ("coulomb", 2000.0, Square(), 5e-9, 1e-4),
    ("paper", 5000.0, Circle(), 1e-9, 3e-4),
    ("paper", 5000.0, Square(), 5e-9, 3e-4),
]


@pytest.mark.parametrize(
    ("model", "rate_hz", "trajectory", "dV_rel_tol", "e_final_tol"),
    LYAPUNOV_CASES,
    ids=[f"{m}-{int(r)}Hz-{type(t).__name__}" for m, r, t, *_ in LYAPUNOV_CASES],
)
@pytest.mark.slow
def test_lyapunov_function_decreases_at_the_rate_of_eq_13(
    model: str, rate_hz: float, trajectory, dV_rel_tol: float, e_final_tol: float
) -> None:
    V, e_max = lyapunov_run(model, trajectory, rate_hz)
    V0 = V[0]
    assert V0 > 0.3  # the offset start gives a real transient
    ratio = V[1:] / V[:-1]
    above_floor = V[:-1] > 1e-4 * V0
    assert above_floor.sum() > 30
    assert ratio[above_floor].max() <= rate_of_eq_13(rate_hz)  # (13), one period at a time
    assert np.diff(V).max() <= dV_rel_tol * V0  # non-increasing up to the ZOH floor
    assert e_max[-round(0.5 * rate_hz) :].max() < e_final_tol  # e_η → 0
    assert e_max[0] > 0.75  # from 0.78 (square) or 4.6 (circle) rad/s


def test_zoh_with_stiff_friction_breaks_monotonicity() -> None:
    """At the default 500 Hz the friction sign tanh(v/ε), ε = 1 cm/s, is stiffer than the
    hold: in the band |v| < ε the lateral Coulomb friction has time constant
    ε/(μ g) ≈ 1 ms and the printed row 1, g m_t μ tanh(b r η2/ε), couples η2 into η1 with
    slope 1121 N·m·s against M*₁₁ = 0.87 kg·m² (≈ 0.8 ms). F*(η_k) held over 2 ms is stale.

    Measured: paper/square from rest, V grows by 55.8 % in the first period (0.345 →
    0.537); coulomb/square's first ratio is 0.829 > ρ = 0.795 (still < 1); on the
    coulomb circle V rises by up to ×2.03 per period near t = 1.46 s (V ≈ 2e-5, both
    axles' lateral speeds ±a·ω − v_lat crossing the band), ΔV ≤ 1.45e-7·V0.
    Shrinking the stiffness (ε = 10 cm/s) or the period (5 kHz) restores (13)."""
    rho = rate_of_eq_13(500.0)
    V, _ = lyapunov_run("paper", Square(), 500.0, duration_s=0.5)
    assert V[1] / V[0] == pytest.approx(1.558, abs=0.01)
    V, _ = lyapunov_run("coulomb", Square(), 500.0, duration_s=0.1)
    assert rho < V[1] / V[0] < 1.0
    assert V[1] / V[0] == pytest.approx(0.829, abs=0.005)
    V, _ = lyapunov_run("coulomb", Circle(), 500.0, duration_s=2.0)
    assert np.diff(V).max() / V[0] == pytest.approx(1.45e-7, rel=0.1)
    assert (V[1:] / V[:-1]).max() == pytest.approx(2.03, abs=0.05)
    V, _ = lyapunov_run("paper", Square(), 5000.0, duration_s=0.1)
    assert (V[1:] / V[:-1]).max() <= rate_of_eq_13(5000.0)


@pytest.mark.slow
def test_lyapunov_floor_is_the_hold() -> None:
    """The floor where V may rise scales with the period: e_η at the end of a 3 s
    circle run without friction is 7.9e-4 rad/s at 500 Hz and ~1/4 of it at 2 kHz."""
    _, e500 = lyapunov_run("none", Circle(), 500.0)
    _, e2000 = lyapunov_run("none", Circle(), 2000.0)
    assert e500[-1] == pytest.approx(7.9e-4, rel=0.05)
    assert 3.0 < e500[-1] / e2000[-1] < 5.0


def test_inertia_star_for_V_is_the_closed_form_one() -> None:
    p = Config().platform
    closed = np.column_stack([InertiaStar.of(p).times(tuple(c)) for c in np.eye(3)])
    np.testing.assert_allclose(inertia_star(p, 0.7), closed, rtol=1e-13, atol=1e-15)


def test_errata_eq_14_is_the_derivative_of_eta3_ref() -> None:
    """(14) prints η3ref = (1/(4 m_t r²))·(4K_d η3 − 4K_d η3ref + β m_t r² cos φ η̇2ref +
    α m_t r² sin φ η̇2ref + 4 m_t r² η1ref φ̇ + b m_t r² η2ref φ̇). Its right side is the
    rate η̇3ref that makes the third input of (10) zero (u_3add = 0, eq. 7): with the
    printed F* (F*₃ = 0) our η̇3ref equals it, and the third row of (10) vanishes. Read as
    printed, as a value of η3ref, it is not: that value leaves u_3add ≠ 0."""
    from ssmp_ctrl.core import reference as ref

    c = Config()
    k = dataclasses.replace(c.controller, friction=Friction(model="paper"))
    p = c.platform
    m = Measurement(0.3, -0.2, 0.4, (7.0, 0.5, 0.3))
    ctl = Controller(p, k, Circle(), eta3_ref=-1.0)
    out = ctl.step(m, 1.0, 1e-3)
    (e1r, e2r, e3r), (d1r, d2r, d3r) = out.eta_r, out.eta_r_dot
    phi, phi_dot, eta3 = m.phi, p.r * m.eta[1], m.eta[2]
    alpha = p.a * math.sin(phi) - p.b * math.cos(phi)
    beta = p.a * math.cos(phi) + p.b * math.sin(phi)
    mr2 = p.m_t * p.r**2
    rhs = (
        4 * k.K_d * eta3 - 4 * k.K_d * e3r + beta * mr2 * math.cos(phi) * d2r
        + alpha * mr2 * math.sin(phi) * d2r + 4 * mr2 * e1r * phi_dot + p.b * mr2 * e2r * phi_dot
    ) / (4 * mr2)  # fmt: skip
    assert d3r == pytest.approx(rhs, rel=1e-12)

    def u_3add(eta_r, eta_r_dot) -> float:  # row 3 of (10): (B*)⁻¹ of w, third input
        w = (
            ref.inertia_star(p, phi) @ np.array(eta_r_dot)
            + ref.coriolis_star(p, m.eta[1]) @ np.array(eta_r)
            + ref.friction_star(p, k.friction, np.array(m.eta))
            - k.K_d * (np.array(m.eta) - np.array(eta_r))
        )
        return float(np.linalg.solve(ref.input_star(p), w)[2])

    assert u_3add(out.eta_r, out.eta_r_dot) == pytest.approx(0.0, abs=1e-9)
    # The print read literally: η3ref = rhs(η3ref), a fixed point, held constant.
    lin = (4 * k.K_d) / (4 * mr2)  # rhs = rhs(0) − lin·η3ref
    rhs0 = rhs + lin * e3r
    literal = rhs0 / (1 + lin)
    assert abs(u_3add((e1r, e2r, literal), (d1r, d2r, 0.0))) > 1.0

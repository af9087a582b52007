"""The model (5)–(6) derived with sympy from §2.1 / eq. (2), against the closed form
(`ssmp_ctrl.core.model`, `ssmp_ctrl.core.friction`) and the matrix form
(`ssmp_ctrl.core.reference`).

The sympy derivation runs once per module (≈ 1 s) and is lambdified; the numeric
checks then run at random states with random platform parameters.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest
import sympy as sp
from helpers import random_platform

from ssmp_ctrl.core import reference as ref
from ssmp_ctrl.core.friction import coulomb_star, friction_star, no_friction, paper_star
from ssmp_ctrl.core.model import (
    InertiaStar,
    coriolis_times,
    input_force,
    pose_rates,
    side_torques,
    wheel_torques,
)
from ssmp_ctrl.params import Friction, Platform
from ssmp_ctrl.sim.plant import Plant

SEEDS = (0, 1, 2, 3, 4)
Q_NAMES = ("x", "y", "phi", "theta1", "theta2", "theta3", "theta4")


@functools.cache
def derivation() -> dict:
    """M(q) of §2.1, A(q) of eq. (2), G(q) of eq. (5) (docs/paper-errata.md); M*,
    C* = GᵀMĠ + GᵀCG, B*, contact J_i."""
    t = sp.Symbol("t")
    m_t, I_p, I_xx, a, b, r = sp.symbols("m_t I_p I_xx a b r", positive=True)
    params = (m_t, I_p, I_xx, a, b, r)
    eta = sp.Matrix(sp.symbols("eta1:4"))
    q = sp.Matrix([sp.Function(n)(t) for n in Q_NAMES])
    q_dot = q.diff(t)
    phi = q[2]
    c, s = sp.cos(phi), sp.sin(phi)
    alpha = a * s - b * c
    beta = a * c + b * s
    M = sp.diag(m_t, m_t, I_p, I_xx, I_xx, I_xx, I_xx)
    M[0, 2] = M[2, 0] = -m_t * alpha / 4
    M[1, 2] = M[2, 1] = m_t * beta / 4
    A = sp.Matrix(
        [
            [c, s, -b, -r, 0, 0, 0],
            [c, s, -b, 0, -r, 0, 0],
            [c, s, b, 0, 0, -r, 0],
            [c, s, b, 0, 0, 0, -r],
        ]
    )
    G = sp.Matrix(
        [
            [r * c, 0, r * s],
            [r * s, 0, -r * c],
            [0, r, 0],
            [1, -b, 0],
            [1, -b, 0],
            [1, b, 0],
            [1, b, 0],
        ]
    )
    on_G = {q_dot[i]: (G * eta)[i] for i in range(7)}  # q̇ = G η, eq. (5)
    # Coriolis matrix from the Christoffel symbols of M(q):
    # C_kj = Σ_i ½ (∂M_kj/∂q_i + ∂M_ki/∂q_j − ∂M_ij/∂q_k) q̇_i.
    C = sp.zeros(7, 7)
    for k in range(7):
        for j in range(7):
            C[k, j] = sum(
                sp.Rational(1, 2)
                * (M[k, j].diff(q[i]) + M[k, i].diff(q[j]) - M[i, j].diff(q[k]))
                * q_dot[i]
                for i in range(7)
            )
    M_star = sp.simplify(G.T * M * G)
    C_star = sp.simplify((G.T * M * G.diff(t) + G.T * C * G).subs(on_G))
    B = sp.Matrix.vstack(sp.zeros(3, 4), sp.eye(4))
    B_star_wheels = sp.simplify(G.T * B)
    # Contact point i at body (x_i, y_i): world position (x, y) + Rot(φ)(x_i, y_i); its
    # body-frame velocity Rot(φ)ᵀ·d/dt(...) along q̇ = G η, and J_i = ∂(v_xi, v_yi)/∂η.
    rot = sp.Matrix([[c, -s], [s, c]])
    jacobians = []
    for sx, sy in ref.WHEEL_SIGNS:
        p_i = sp.Matrix([q[0], q[1]]) + rot * sp.Matrix([int(sx) * a, int(sy) * b])
        v_i = sp.simplify((rot.T * p_i.diff(t)).subs(on_G))
        jacobians.append(v_i.jacobian(eta))
    phi_s = sp.Symbol("phi_s")

    def num(expr: sp.Matrix) -> callable:
        return sp.lambdify((params, phi_s, tuple(eta)), expr.subs(phi, phi_s), "numpy")

    return {
        "sym": {"A": A, "G": G, "M": M, "M_star": M_star, "C_star": C_star, "B": B_star_wheels},
        "symbols": dict(zip(("m_t", "I_p", "I_xx", "a", "b", "r"), params)),
        "alpha_beta_phi": (alpha, beta, phi),
        "eta": eta,
        "G": num(G),
        "M": num(M),
        "M_star": num(M_star),
        "C_star": num(C_star),
        "J": [num(J) for J in jacobians],
    }


def platform_args(p: Platform) -> tuple[float, ...]:
    return (p.m_t, p.I_p, p.I_xx, p.a, p.b, p.r)


def cases(seed: int) -> list[tuple[Platform, float, np.ndarray]]:
    """The paper's platform and random ones, at random φ and η (rad, rad/s)."""
    rng = np.random.default_rng(seed)
    platforms = [Platform()] + [random_platform(rng) for _ in range(3)]
    return [(p, float(rng.uniform(-10, 10)), rng.normal(scale=8.0, size=3)) for p in platforms]


def closed_form_matrix(fn: callable) -> np.ndarray:
    """The 3×3 matrix of a closed-form linear map w ↦ fn(w)."""
    return np.column_stack([fn(tuple(col)) for col in np.eye(3)])


# ---------------------------------------------------------------- symbolic identities


def test_G_spans_the_null_space_of_A() -> None:
    d = derivation()["sym"]
    assert sp.simplify(d["A"] * d["G"]) == sp.zeros(4, 3)  # A(q)·G(q) = 0
    assert d["G"].rank(simplify=True) == 3  # full rank


def test_M_star_is_the_printed_one_and_constant() -> None:
    d = derivation()
    s, (alpha, beta, phi) = d["symbols"], d["alpha_beta_phi"]
    m_t, I_p, I_xx, a, b, r = (s[k] for k in ("m_t", "I_p", "I_xx", "a", "b", "r"))
    c, s_ = sp.cos(phi), sp.sin(phi)
    M12 = -m_t * r**2 * (alpha * c - beta * s_) / 4  # as printed in §6
    M23 = -m_t * r**2 * (beta * c + alpha * s_) / 4
    printed = sp.Matrix(
        [
            [4 * I_xx + m_t * r**2, M12, 0],
            [0, 4 * b**2 * I_xx + I_p * r**2, M23],
            [0, 0, m_t * r**2],
        ]
    )
    printed = printed + printed.T - sp.diag(*printed.diagonal())
    assert sp.simplify(d["sym"]["M_star"] - printed) == sp.zeros(3, 3)
    assert d["sym"]["M_star"][0, 1] == b * m_t * r**2 / 4  # α cos φ − β sin φ = −b
    assert d["sym"]["M_star"][1, 2] == -a * m_t * r**2 / 4  # β cos φ + α sin φ = a
    assert not d["sym"]["M_star"].has(phi)


def test_C_star_from_christoffel_is_the_printed_one_and_skew() -> None:
    d = derivation()
    s, eta = d["symbols"], d["eta"]
    m_t, a, b, r = s["m_t"], s["a"], s["b"], s["r"]
    phi_dot = r * eta[1]
    c = m_t * r**2 * phi_dot
    printed = sp.Matrix([[0, -a * c / 4, c], [a * c / 4, 0, b * c / 4], [-c, -b * c / 4, 0]])
    C_star = d["sym"]["C_star"]
    assert sp.simplify(C_star - printed) == sp.zeros(3, 3)
    assert sp.simplify(C_star + C_star.T) == sp.zeros(3, 3)  # Ṁ* − 2C* = −2C* skew


def test_B_star_of_four_wheels() -> None:
    b = derivation()["symbols"]["b"]
    expected = sp.Matrix([[1, 1, 1, 1], [-b, -b, b, b], [0, 0, 0, 0]])
    assert derivation()["sym"]["B"] == expected  # Gᵀ [0₃ₓ₄; I₄]


# ---------------------------------------------------------------- numeric comparisons


@pytest.mark.parametrize("seed", SEEDS)
def test_G_and_M_numeric(seed: int) -> None:
    d = derivation()
    for p, phi, eta in cases(seed):
        G = ref.G_matrix(p, phi)
        np.testing.assert_allclose(G, d["G"](platform_args(p), phi, eta), atol=1e-14)
        np.testing.assert_allclose(ref.M_matrix(p, phi), d["M"](platform_args(p), phi, eta))
        assert np.abs(ref.A_matrix(p, phi) @ G).max() < 1e-14
        # Closed form q̇ = G η as (ẋ, ẏ, φ̇, θ̇_left, θ̇_right); wheels 1, 2 left, 3, 4 right.
        q_dot = G @ eta
        np.testing.assert_allclose(
            pose_rates(p, phi, tuple(eta)), q_dot[[0, 1, 2, 3, 5]], rtol=1e-13, atol=1e-12
        )
        assert q_dot[3] == q_dot[4] and q_dot[5] == q_dot[6]


@pytest.mark.parametrize("seed", SEEDS)
def test_M_star_numeric(seed: int) -> None:
    d = derivation()
    for p, phi, eta in cases(seed):
        sym = np.asarray(d["M_star"](platform_args(p), phi, eta), dtype=float)
        Ms = InertiaStar.of(p)
        closed = closed_form_matrix(Ms.times)
        np.testing.assert_allclose(closed, sym, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(ref.inertia_star(p, phi), sym, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(np.array(Ms.inv), np.linalg.inv(sym), rtol=1e-10)
        np.testing.assert_allclose(Ms.solve(Ms.times(tuple(eta))), eta, rtol=1e-11)
        assert np.all(np.linalg.eigvalsh(sym) > 0)  # positive definite


@pytest.mark.parametrize("seed", SEEDS)
def test_C_star_numeric(seed: int) -> None:
    d = derivation()
    for p, phi, eta in cases(seed):
        sym = np.asarray(d["C_star"](platform_args(p), phi, eta), dtype=float)
        closed = closed_form_matrix(lambda w, p=p, e2=eta[1]: coriolis_times(p, e2, w))
        scale = np.abs(sym).max()
        np.testing.assert_allclose(closed, sym, rtol=1e-13, atol=1e-14 * scale)
        np.testing.assert_allclose(
            ref.coriolis_star(p, eta[1]), sym, rtol=1e-13, atol=1e-14 * scale
        )
        np.testing.assert_allclose(closed, -closed.T, atol=1e-14 * scale)
        # Skew: C* does no work, ηᵀ C* η = 0.
        assert abs(eta @ sym @ eta) < 1e-12 * scale * (eta @ eta)


@pytest.mark.parametrize("seed", SEEDS)
def test_B_star_and_the_wheel_split(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for p, phi, _ in cases(seed):
        GtB = ref.G_matrix(p, phi).T @ ref.B_matrix()  # 3×4
        u_L, u_R = rng.normal(scale=50.0, size=2)
        tau = np.array(wheel_torques(u_L, u_R))
        np.testing.assert_allclose(ref.input_star(p) @ [u_L, u_R, 0.0], GtB @ tau, rtol=1e-13)
        np.testing.assert_allclose(input_force(p, u_L, u_R), GtB @ tau, rtol=1e-13, atol=1e-12)
        # The split is the minimum-norm τ with the same generalized force.
        np.testing.assert_allclose(tau, np.linalg.pinv(GtB) @ (GtB @ tau), rtol=1e-12)
        np.testing.assert_allclose(ref.SPLIT @ [u_L, u_R], tau, rtol=1e-15)
        np.testing.assert_allclose(side_torques(tuple(tau)), (u_L, u_R), rtol=1e-15)


@pytest.mark.parametrize("seed", SEEDS)
def test_contact_jacobians(seed: int) -> None:
    d = derivation()
    for p, phi, eta in cases(seed):
        J = ref.contact_jacobians(p)
        for i in range(4):
            sym = np.asarray(d["J"][i](platform_args(p), phi, eta), dtype=float)
            np.testing.assert_allclose(J[i], sym, rtol=1e-13, atol=1e-15)


def random_etas(rng: np.random.Generator, p: Platform, width: float) -> np.ndarray:
    """η whose contact-point speeds are large, of the order of the sign width, or ~0."""
    big = rng.normal(scale=5.0, size=(20, 3))
    near = rng.normal(scale=2 * width / p.r, size=(20, 3))
    tiny = rng.normal(scale=1e-6 * width / p.r, size=(5, 3))
    return np.vstack([big, near, tiny, np.zeros((1, 3))])


@pytest.mark.parametrize("seed", SEEDS)
def test_coulomb_closed_form_equals_wheel_by_wheel(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for p, _, _ in cases(seed):
        f = Friction(
            model="coulomb",
            mu=float(rng.uniform(0.1, 1.5)),
            f_r=float(rng.uniform(0.0, 1.0)),
            sign_width_mps=float(rng.choice([1e-3, 1e-2, 0.1])),
        )
        scale = p.r * p.m_t * p.g * (f.mu + f.f_r) * (1 + p.a + p.b)
        for eta in random_etas(rng, p, f.sign_width_mps):
            expected = ref.friction_star(p, f, eta)
            np.testing.assert_allclose(coulomb_star(p, f, tuple(eta)), expected, atol=1e-13 * scale)
            np.testing.assert_allclose(
                friction_star(p, f, tuple(eta)), expected, atol=1e-13 * scale
            )
            # Friction only dissipates: ηᵀ F* ≥ 0.
            assert eta @ expected >= -1e-12 * scale


def test_coulomb_limits() -> None:
    """Far from zero speed every contact slides: lateral force ±μ m_t g·r, moment μ m_t g a·r."""
    p, f = Platform(), Friction()
    turning = np.array([0.0, 10.0, 0.0])  # pure rotation, φ̇ = 1.27 rad/s, a·φ̇ ≫ sign width
    F = ref.friction_star(p, f, turning)
    # Rolling moment b·f_r·m_t·g·r plus lateral moment a·μ·m_t·g·r (29.9 + 29.9·a/b N·m).
    np.testing.assert_allclose(F, [0.0, p.r * p.m_t * p.g * (p.b + p.a), 0.0], rtol=1e-9)
    sliding = np.array([0.0, 0.0, 10.0])  # pure lateral slip to the right
    np.testing.assert_allclose(ref.friction_star(p, f, sliding), [0, 0, p.r * p.m_t * p.g])
    assert ref.friction_star(p, f, np.zeros(3)).tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("seed", SEEDS)
def test_paper_friction_matches_its_docstring_reading(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for p, _, _ in cases(seed):
        f = Friction(model="paper", mu=float(rng.uniform(0.1, 1.5)), f_r=float(rng.uniform(0.1, 1)))
        rolling_only = dataclasses.replace(f, model="coulomb", mu=0.0)
        for eta in random_etas(rng, p, f.sign_width_mps):
            F = paper_star(p, f, tuple(eta))
            np.testing.assert_allclose(F, ref.friction_star(p, f, eta), rtol=1e-13, atol=1e-12)
            # Row 1: g m_t μ sgn(ẏ) with ẏ read as η2, smoothed on b·φ̇.
            assert F[0] == pytest.approx(p.g * p.m_t * f.mu * math.tanh(p.b * p.r * eta[1] / 0.01))
            # Row 2 is the wheel-by-wheel rolling-resistance moment r Σ(−y_i) f_r N_i sgn(v_xi).
            assert F[1] == pytest.approx(ref.friction_star(p, rolling_only, eta)[1], abs=1e-9)
            assert F[2] == 0.0  # nothing resists lateral slip
    # Row 1 is no per-wheel force: in pure forward motion the wheel-by-wheel rolling
    # resistance is r·f_r·m_t·g = 37.4 N·m, the printed row 1 gives 0.
    p, f = Platform(), Friction(model="paper")
    assert paper_star(p, f, (5.0, 0.0, 0.0))[0] == 0.0
    assert ref.friction_coulomb(p, f, np.array([5.0, 0.0, 0.0]))[0] == pytest.approx(
        p.r * p.m_t * p.g
    )


def test_no_friction() -> None:
    p, f = Platform(), Friction(model="none")
    assert no_friction(p, f, (1.0, 2.0, 3.0)) == (0.0, 0.0, 0.0)
    assert ref.friction_star(p, f, np.ones(3)).tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("model", ["coulomb", "paper", "none"])
def test_plant_rates_are_model_6(seed: int, model: str) -> None:
    """Plant: q̇ = G η (5) and M* η̇ = B* (u_L, u_R, 0) − C* η − F* (6), in matrix form."""
    rng = np.random.default_rng(seed)
    for p, phi, eta in cases(seed):
        f = Friction(model=model)
        plant = Plant(p, f)
        u = rng.normal(scale=30.0, size=2)
        state = (1.0, -2.0, phi, 0.3, 0.4, *eta)
        rates = np.array(plant.rates(state, *u))
        eta_dot = np.linalg.solve(
            ref.inertia_star(p, phi),
            ref.input_star(p) @ [*u, 0.0]
            - ref.coriolis_star(p, eta[1]) @ eta
            - ref.friction_star(p, f, eta),
        )
        q_dot = ref.G_matrix(p, phi) @ eta
        np.testing.assert_allclose(rates[:5], q_dot[[0, 1, 2, 3, 5]], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rates[5:], eta_dot, rtol=1e-9, atol=1e-9 * np.abs(eta_dot).max())


# ---------------------------------------------------------------- errata of the print
# docs/paper-errata.md: each entry names the test that verifies it.


def test_errata_the_printed_G_is_its_transpose() -> None:
    """§6 prints "G" as 3×7; (5) needs G 7×3 with A·G = 0: the transpose of the print."""
    full = derivation()
    d, phi = full["sym"], full["alpha_beta_phi"][2]
    r, b = full["symbols"]["r"], full["symbols"]["b"]
    c, s = sp.cos(phi), sp.sin(phi)
    printed = sp.Matrix(
        [
            [r * c, r * s, 0, 1, 1, 1, 1],
            [0, 0, r, -b, -b, b, b],
            [r * s, -r * c, 0, 0, 0, 0, 0],
        ]
    )
    assert printed.shape == (3, 7) and d["A"].shape == (4, 7)  # A·printed is undefined
    assert d["G"] == printed.T
    assert sp.simplify(d["A"] * printed.T) == sp.zeros(4, 3)


def test_errata_the_printed_I_xx_is_twice_its_own_formula() -> None:
    """§2.1 defines I_xx = ½·m_k·r²; §6 prints I_xx = 0.0968 kg·m² with m_k = 3 kg and
    r = 0.127 m, which is 2·m_k·r² (the model keeps the printed value)."""
    m_k, r = 3.0, 0.127
    assert Platform().I_xx == 0.0968
    assert round(2 * m_k * r**2, 4) == 0.0968
    assert round(0.5 * m_k * r**2, 4) == 0.0242

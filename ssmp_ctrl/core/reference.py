"""Plain numpy, matrix-form implementation of the model (5)–(6) and the control law (9)–(10), (14).

Written equation by equation from the paper (Mazur, Domski, Kaczmarek, Cholewiński, "New
Approach to the Artificial Force Concept for Skid-steering Mobile Platform") and its
errata (docs/paper-errata.md), without the closed-form helpers of `model`, `friction`,
`kinematic` and `controller`: G(q) is 7×3,
M(q) 7×7 (§2.1), M* = GᵀMG is formed by matrix products at the measured φ, C*, B* are
the 3×3 matrices of §6, F* = Σ_i J_iᵀ F_i is summed wheel by wheel, and the law (10) is
solved with `np.linalg.solve`. The tests compare it with the closed form; the benchmark
uses it as the "plain numpy implementation" baseline. SI units; η in rad/s.
"""

from __future__ import annotations

import math

import numpy as np

from ssmp_ctrl.core.controller import ControlOutput, Measurement
from ssmp_ctrl.core.kinematic import Reference, TrackingError
from ssmp_ctrl.core.trajectory import Desired, Trajectory
from ssmp_ctrl.params import Controller as ControllerParams
from ssmp_ctrl.params import Friction, Platform

# Wheels 1 front-left, 2 rear-left, 3 front-right, 4 rear-right: body-frame contact
# points (x_i, y_i) in units of (a, b); x forward, y to the left.
WHEEL_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])

# Minimum-norm split of (u_L, u_R) to wheel torques: τ1 = τ2 = u_L/2, τ3 = τ4 = u_R/2.
SPLIT = np.array([[0.5, 0.0], [0.5, 0.0], [0.0, 0.5], [0.0, 0.5]])


def G_matrix(p: Platform, phi: float) -> np.ndarray:
    """G(q), 7×3, with A(q)·G(q) = 0 (eq. 5; the §6 print is Gᵀ: docs/paper-errata.md)."""
    c, s, r, b = math.cos(phi), math.sin(phi), p.r, p.b
    return np.array(
        [
            [r * c, 0.0, r * s],
            [r * s, 0.0, -r * c],
            [0.0, r, 0.0],
            [1.0, -b, 0.0],
            [1.0, -b, 0.0],
            [1.0, b, 0.0],
            [1.0, b, 0.0],
        ]
    )


def A_matrix(p: Platform, phi: float) -> np.ndarray:
    """Pfaff matrix A(q) of eq. (2), 4×7: no longitudinal slip of each wheel."""
    c, s, r, b = math.cos(phi), math.sin(phi), p.r, p.b
    A = np.zeros((4, 7))
    A[:, 0], A[:, 1] = c, s
    A[:, 2] = (-b, -b, b, b)
    A[:, 3:] = -r * np.eye(4)
    return A


def M_matrix(p: Platform, phi: float) -> np.ndarray:
    """Inertia matrix M(q) of §2.1, 7×7, with α = a sin φ − b cos φ, β = a cos φ + b sin φ."""
    alpha = p.a * math.sin(phi) - p.b * math.cos(phi)
    beta = p.a * math.cos(phi) + p.b * math.sin(phi)
    M = np.diag([p.m_t, p.m_t, p.I_p, p.I_xx, p.I_xx, p.I_xx, p.I_xx])
    M[0, 2] = M[2, 0] = -0.25 * p.m_t * alpha
    M[1, 2] = M[2, 1] = 0.25 * p.m_t * beta
    return M


def B_matrix() -> np.ndarray:
    """B of eq. (4), 7×4: [0₃ₓ₄; I₄], one torque per wheel."""
    return np.vstack([np.zeros((3, 4)), np.eye(4)])


def inertia_star(p: Platform, phi: float) -> np.ndarray:
    """M* = Gᵀ M G, eq. (6)."""
    G = G_matrix(p, phi)
    return G.T @ M_matrix(p, phi) @ G


def coriolis_star(p: Platform, eta2: float) -> np.ndarray:
    """C* of §6, 3×3, with φ̇ = r·η2."""
    c = p.m_t * p.r**2 * (p.r * eta2)  # m_t·r²·φ̇
    a4, b4 = 0.25 * p.a * c, 0.25 * p.b * c
    return np.array([[0.0, -a4, c], [a4, 0.0, b4], [-c, -b4, 0.0]])


def input_star(p: Platform) -> np.ndarray:
    """B* of §6, 3×3, acting on (u_L, u_R, u_3add) with u_L = τ1 + τ2, u_R = τ3 + τ4."""
    return np.array([[1.0, 1.0, 0.0], [-p.b, p.b, 0.0], [0.0, 0.0, p.r]])


def sgn(v: np.ndarray | float, width: float) -> np.ndarray:
    """Smoothed sign, tanh(v / width), of a speed in m/s."""
    return np.tanh(np.asarray(v, dtype=float) / width)


def contact_jacobians(p: Platform) -> np.ndarray:
    """J_i = ∂(v_xi, v_yi)/∂η, 4×2×3: body-frame velocity of contact point i.

    v_xi = r(η1 − y_i·η2), v_yi = r(−η3 + x_i·η2) (η3 is slip to the right, y is left +).
    """
    J = np.zeros((4, 2, 3))
    for i, (sx, sy) in enumerate(WHEEL_SIGNS):
        J[i, 0] = (p.r, -sy * p.b * p.r, 0.0)
        J[i, 1] = (0.0, sx * p.a * p.r, -p.r)
    return J


def friction_coulomb(p: Platform, f: Friction, eta: np.ndarray) -> np.ndarray:
    """F* = Σ_i J_iᵀ F_i, F_i = N_i·(f_r·sgn v_xi, μ·sgn v_yi), N_i = m_t·g/4.

    Longitudinal rolling resistance and lateral Coulomb friction at each contact point
    (Kozłowski & Pazderski 2004); F* = Gᵀ F of eq. (6).
    """
    J = contact_jacobians(p)
    N = p.m_t * p.g / 4
    F = np.zeros(3)
    for Ji in J:
        v_i = Ji @ eta
        F_i = N * np.array([f.f_r, f.mu]) * sgn(v_i, f.sign_width_mps)
        F += Ji.T @ F_i
    return F


def friction_paper(p: Platform, f: Friction, eta: np.ndarray) -> np.ndarray:
    """F* as printed in §6 with ẋ read as η1 and ẏ as η2; smoothed on r(η1 ± b·η2) and b·r·η2."""
    x_dot, y_dot, w = eta[0], eta[1], f.sign_width_mps
    return np.array(
        [
            p.g * p.m_t * f.mu * sgn(p.b * p.r * y_dot, w),
            0.5 * f.f_r * p.b * p.g * p.m_t * p.r
            * (sgn(p.r * (x_dot + p.b * y_dot), w) - sgn(p.r * (x_dot - p.b * y_dot), w)),
            0.0,
        ]
    )  # fmt: skip


def friction_star(p: Platform, f: Friction, eta: np.ndarray) -> np.ndarray:
    """F*(η) of eq. (6) for the model `f.model`."""
    eta = np.asarray(eta, dtype=float)
    if f.model == "coulomb":
        return friction_coulomb(p, f, eta)
    if f.model == "paper":
        return friction_paper(p, f, eta)
    if f.model == "none":
        return np.zeros(3)
    raise ValueError(f"unknown friction model {f.model!r}")


def wrap(a: float) -> float:
    """a wrapped to (−π, π]."""
    return a - 2 * math.pi * math.ceil((a - math.pi) / (2 * math.pi))


def rot_z(phi: float) -> np.ndarray:
    """Rot(z, φ), 3×3."""
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def sinc_and_derivative(e: float) -> tuple[float, float]:
    """sin e / e and d/de of it (Taylor series for |e| < 1e-3)."""
    if abs(e) < 1e-3:
        return 1 - e**2 / 6 + e**4 / 120, -e / 3 + e**3 / 30
    return math.sin(e) / e, (e * math.cos(e) - math.sin(e)) / e**2


class ReferenceController:
    """Same interface as `ssmp_ctrl.core.controller.Controller`; matrix algebra throughout."""

    def __init__(
        self,
        platform: Platform,
        params: ControllerParams,
        trajectory: Trajectory,
        eta3_ref: float = 0.0,
    ):
        self.platform = platform
        self.params = params
        self.trajectory = trajectory
        self.eta3_ref = eta3_ref
        self.B_star = input_star(platform)
        self.u_3add = 0.0  # last artificial input, (B*⁻¹ w)₃; zero up to rounding

    def step(self, m: Measurement, t: float, dt: float) -> ControlOutput:
        """Torques to hold over [t, t + dt); then η3ref advanced to t + dt."""
        p, k = self.platform, self.params
        eta = np.array(m.eta, dtype=float)
        d: Desired = self.trajectory.at(t)
        # §5.1: e_ξ = Rot(z, −φ)·(q − q_d), e_φ wrapped.
        e = rot_z(-m.phi) @ np.array([m.x - d.x, m.y - d.y, m.phi - d.phi])
        e[2] = wrap(e[2])
        sc, dsc = sinc_and_derivative(e[2])
        # Eq. (9) with the cosine.
        ref = np.array(
            [d.v * math.cos(e[2]) - e[0], d.omega - k.k1 * e[2] - k.k2 * sc * d.v * e[1]]
        )
        # ė_ξ along the motion: d/dt of Rot(z, −φ)·Δp with ṗ = G(q)η (5) and
        # ṗ_d = v_d·(cos φ_d, sin φ_d) (8).
        q_dot = G_matrix(p, m.phi) @ eta
        omega = q_dot[2]
        p_dot_d = np.array([d.v * math.cos(d.phi), d.v * math.sin(d.phi)])
        R_T = rot_z(-m.phi)[:2, :2]
        e_dot = np.empty(3)
        e_dot[:2] = omega * np.array([[0.0, 1.0], [-1.0, 0.0]]) @ e[:2] + R_T @ (
            q_dot[:2] - p_dot_d
        )
        e_dot[2] = omega - d.omega
        # Derivative of (9): ∂(v_r, ω_r)/∂e_ξ · ė_ξ + ∂(v_r, ω_r)/∂(v_d, ω_d) · (v̇_d, ω̇_d).
        J_e = np.array(
            [
                [-1.0, 0.0, -d.v * math.sin(e[2])],
                [0.0, -k.k2 * sc * d.v, -k.k1 - k.k2 * dsc * d.v * e[1]],
            ]
        )
        J_d = np.array([[math.cos(e[2]), 0.0], [-k.k2 * sc * e[1], 1.0]])
        ref_dot = J_e @ e_dot + J_d @ np.array([d.v_dot, d.omega_dot])

        eta_r = np.array([ref[0] / p.r, ref[1] / p.r, self.eta3_ref])
        eta_r_dot = np.array([ref_dot[0] / p.r, ref_dot[1] / p.r, 0.0])
        M_star = inertia_star(p, m.phi)
        C_star = coriolis_star(p, eta[1])
        F_star = friction_star(p, k.friction, eta)
        K_d = k.K_d * np.eye(3)
        e_eta = eta - eta_r
        # Eq. (14) corrected: row 3 of (10) with u_3add = 0, solved for η̇3ref.
        forcing = M_star[2, :2] @ eta_r_dot[:2] + (C_star @ eta_r)[2] + F_star[2]
        eta_r_dot[2] = (K_d[2, 2] * e_eta[2] - forcing) / M_star[2, 2]
        # Eq. (10): u = (B*)⁻¹ (M* η̇_r + C* η_r + F* − K_d e_η).
        w = M_star @ eta_r_dot + C_star @ eta_r + F_star - K_d @ e_eta
        u = np.linalg.solve(self.B_star, w)
        self.u_3add = float(u[2])
        tau_raw = SPLIT @ u[:2]
        limit = k.torque_limit_Nm
        tau = np.clip(tau_raw, -limit, limit)
        # η3ref over the period: the exact solution of M33·η̇3r = K_d(η3 − η3r) − forcing.
        decay = math.exp(-K_d[2, 2] * dt / M_star[2, 2])
        target = eta[2] - forcing / K_d[2, 2]
        self.eta3_ref = float(target + (self.eta3_ref - target) * decay)
        return ControlOutput(
            tau=tuple(float(x) for x in tau),  # type: ignore[arg-type]
            desired=d,
            error=TrackingError(float(e[0]), float(e[1]), float(e[2])),
            reference=Reference(float(ref[0]), float(ref[1]), float(ref_dot[0]), float(ref_dot[1])),
            eta_r=(float(eta_r[0]), float(eta_r[1]), float(eta_r[2])),
            eta_r_dot=(float(eta_r_dot[0]), float(eta_r_dot[1]), float(eta_r_dot[2])),
            saturated=bool(np.any(tau != tau_raw)),
            tau_demand=tuple(float(x) for x in tau_raw),  # type: ignore[arg-type]
        )

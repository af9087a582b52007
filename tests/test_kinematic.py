"""Samson's law (9): angle wrapping, the error geometry of §5.1, its analytic derivative."""

from __future__ import annotations

import dataclasses
import math

import mpmath
import numpy as np
import pytest

from ssmp_ctrl.core import reference as ref
from ssmp_ctrl.core.controller import Controller, Measurement
from ssmp_ctrl.core.kinematic import TrackingError, _sinc, samson, tracking_error, wrap_angle
from ssmp_ctrl.core.model import side_torques
from ssmp_ctrl.core.trajectory import Circle, Desired, FigureEight
from ssmp_ctrl.params import Config
from ssmp_ctrl.sim.plant import Plant, PlantState

PI = math.pi


def desired(x=0.0, y=0.0, phi=0.0, v=1.0, omega=0.0, v_dot=0.0, omega_dot=0.0) -> Desired:
    return Desired(x, y, phi, v, omega, v_dot, omega_dot)


# ---------------------------------------------------------------- wrap_angle


def test_wrap_angle_fixed_points_and_edges() -> None:
    assert wrap_angle(0.0) == 0.0
    assert wrap_angle(PI) == PI
    assert wrap_angle(-PI) == PI  # the interval is (−π, π]
    assert wrap_angle(3 * PI) == PI
    assert wrap_angle(-3 * PI) == PI
    assert wrap_angle(2 * PI) == 0.0
    assert wrap_angle(PI + 1e-9) == pytest.approx(-PI + 1e-9, abs=1e-15)
    assert wrap_angle(-PI + 1e-9) == -PI + 1e-9
    assert wrap_angle(1.0) == 1.0
    assert wrap_angle(-1.0) == -1.0


def test_wrap_angle_properties() -> None:
    rng = np.random.default_rng(0)
    angles = np.concatenate(
        [rng.uniform(-100, 100, 2000), np.arange(-20, 21) * PI, np.arange(-20, 21) * PI + 1e-12]
    )
    for a in angles:
        w = wrap_angle(float(a))
        assert -PI < w <= PI
        turns = (a - w) / (2 * PI)
        assert abs(turns - round(turns)) < 1e-12  # congruent mod 2π
        assert wrap_angle(w) == w  # idempotent
        assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-12)
        assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-12)
        assert ref.wrap(float(a)) == pytest.approx(w, abs=1e-12) or abs(w) == pytest.approx(PI)


# ---------------------------------------------------------------- tracking_error


def test_tracking_error_in_the_platform_frame() -> None:
    # Platform heading +y (φ = π/2), 0.3 m ahead of and 0.2 m to the left of the desired point.
    phi = PI / 2
    e = tracking_error(-0.2, 0.3, phi, desired(phi=phi))
    assert (e.e_x, e.e_y, e.e_phi) == pytest.approx((0.3, 0.2, 0.0), abs=1e-15)
    # Same displacement, platform rotated by −0.4 relative to φ_d.
    e = tracking_error(1.0, 2.0, 0.1, desired(x=1.0, y=1.0, phi=0.5))
    assert e.e_x == pytest.approx(math.sin(0.1))
    assert e.e_y == pytest.approx(math.cos(0.1))
    assert e.e_phi == pytest.approx(-0.4)


def test_tracking_error_is_invariant_under_rigid_motions() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        x, y, phi, xd, yd, phid = rng.uniform(-20, 20, 6)
        e = tracking_error(x, y, phi, desired(x=xd, y=yd, phi=phid))
        assert math.hypot(e.e_x, e.e_y) == pytest.approx(math.hypot(x - xd, y - yd))
        assert e.e_phi == pytest.approx(wrap_angle(phi - phid), abs=1e-12)
        # Rotate the world by ψ about the origin and translate it by (tx, ty).
        psi, tx, ty = rng.uniform(-10, 10, 3)
        c, s = math.cos(psi), math.sin(psi)
        moved = tracking_error(
            c * x - s * y + tx,
            s * x + c * y + ty,
            phi + psi,
            desired(x=c * xd - s * yd + tx, y=s * xd + c * yd + ty, phi=phid + psi),
        )
        assert (moved.e_x, moved.e_y) == pytest.approx((e.e_x, e.e_y), abs=1e-11)
        assert wrap_angle(moved.e_phi - e.e_phi) == pytest.approx(0.0, abs=1e-11)
        # Matrix form of §5.1: Rot(z, −φ)·(x − x_d, y − y_d, φ − φ_d).
        m = ref.rot_z(-phi) @ [x - xd, y - yd, phi - phid]
        assert (e.e_x, e.e_y) == pytest.approx((m[0], m[1]), abs=1e-12)


# ---------------------------------------------------------------- samson


def test_samson_at_zero_error_follows_the_desired_motion() -> None:
    d = desired(v=0.7, omega=0.2, v_dot=0.05, omega_dot=-0.01)
    out = samson(TrackingError(0.0, 0.0, 0.0), d, 1.0, 1.0, v=0.7, omega=0.2, v_lat=0.0)
    assert (out.v_r, out.omega_r, out.v_r_dot, out.omega_r_dot) == pytest.approx(
        (0.7, 0.2, 0.05, -0.01), abs=1e-15
    )


def test_samson_with_the_cosine_gives_the_lyapunov_decrease() -> None:
    """docs/paper-errata.md: without slip and with v = v_r, ω = ω_r, V = k2/2 (e_x² + e_y²) + e_φ²/2
    has V̇ = −k2 e_x² − k1 e_φ² — true for v_r = v_d cos e_φ − e_x, false for the print's
    v_d e_φ − e_x."""
    rng = np.random.default_rng(2)
    for _ in range(500):
        e_x, e_y = rng.uniform(-3, 3, 2)
        e_phi = float(rng.uniform(-PI, PI))
        k1, k2, v_d, w_d = rng.uniform(0.1, 3, 4)
        d = desired(v=v_d, omega=w_d)
        out = samson(TrackingError(e_x, e_y, e_phi), d, k1, k2, 0.0, 0.0, 0.0)
        v, w = out.v_r, out.omega_r
        ex_dot = w * e_y + v - v_d * math.cos(e_phi)
        ey_dot = -w * e_x + v_d * math.sin(e_phi)
        V_dot = k2 * (e_x * ex_dot + e_y * ey_dot) + e_phi * (w - w_d)
        assert V_dot == pytest.approx(-k2 * e_x**2 - k1 * e_phi**2, abs=1e-12)


def test_sinc_near_zero() -> None:
    """_sinc switches to its series at |e| < 1e-4. Against 50-digit values: sin e/e to
    ≤ 2e-16 everywhere; its derivative to ≤ 1e-12 absolute (measured 3.5e-13 at
    e = 1e-4, just past the switch, where (e cos e − sin e)/e² cancels)."""
    assert _sinc(0.0) == (1.0, 0.0)
    with mpmath.workdps(50):
        for e in (1e-12, 1e-8, 5e-5, 9.999e-5, 1e-4, 1.0001e-4, 3e-4, 1e-3, 0.1, 1.0, 3.0):
            for x in (e, -e):
                s, ds = _sinc(x)
                X = mpmath.mpf(x)
                assert abs(s - float(mpmath.sin(X) / X)) <= 2e-16
                assert abs(ds - float((X * mpmath.cos(X) - mpmath.sin(X)) / X**2)) <= 1e-12
    # Continuous across the switch, and odd/even as it should be.
    below, above = _sinc(1e-4 * (1 - 1e-12)), _sinc(1e-4 * (1 + 1e-12))
    assert below[0] == pytest.approx(above[0], abs=3e-16)  # 1 ulp
    assert below[1] == pytest.approx(above[1], abs=1e-12)
    assert _sinc(-0.3) == (_sinc(0.3)[0], -_sinc(0.3)[1])


def closed_loop(trajectory, rate_hz: float, duration_s: float) -> np.ndarray:
    """Rows (t, x, y, φ, η1, η2, η3, v_r, ω_r, v̇_r, ω̇_r) along a closed loop of
    Controller + Plant from the offset start (0.5, −0.5, 0.2), coulomb friction."""
    cfg = Config()
    params = dataclasses.replace(cfg.controller, rate_hz=rate_hz)
    dt = 1.0 / rate_hz
    ctl = Controller(cfg.platform, params, trajectory)
    plant = Plant(cfg.platform, cfg.plant.friction, max_step_s=dt)
    d0 = trajectory.at(0.0)
    s = PlantState(d0.x + 0.5, d0.y - 0.5, d0.phi + 0.2)
    rows = []
    for k in range(round(duration_s * rate_hz) + 1):
        out = ctl.step(Measurement(s.x, s.y, s.phi, s.eta), k * dt, dt)
        r = out.reference
        rows.append((k * dt, s.x, s.y, s.phi, *s.eta, r.v_r, r.omega_r, r.v_r_dot, r.omega_r_dot))
        s = plant.advance(s, *side_torques(out.tau), dt)
    return np.array(rows)


@pytest.mark.parametrize(
    ("trajectory", "tol_all", "tol_after"),
    [
        # Measured max |central difference − analytic| (v̇_r m/s², ω̇_r rad/s²):
        # circle      all (5.9e-4, 7.4e-4), after 0.1 s (4.3e-7, 8.1e-6);
        # figure8     all (9.5e-4, 2.5e-3), after 0.1 s (8.2e-6, 3.4e-5).
        # The largest sit at the first cycles, where η̇ ~ 10² rad/s² and the torque steps.
        (Circle(), 2e-3, 5e-5),
        (FigureEight(), 5e-3, 1e-4),
    ],
    ids=["circle", "figure8"],
)
@pytest.mark.slow
def test_samson_derivative_matches_central_difference_in_closed_loop(
    trajectory, tol_all: float, tol_after: float
) -> None:
    """(v̇_r, ω̇_r) of `samson` uses the measured v, ω, v_lat; (v_r, ω_r) depend on the
    pose only, which is C¹ along the motion, so a central difference of the recorded
    (v_r, ω_r) over ±1 cycle at 2000 Hz must match it (O(h) from the torque steps)."""
    rate = 2000.0
    a = closed_loop(trajectory, rate, 4.0)
    h = 1.0 / rate
    fd = (a[2:, 7:9] - a[:-2, 7:9]) / (2 * h)
    analytic = a[1:-1, 9:11]
    err = np.abs(fd - analytic)
    assert np.abs(analytic).max() > 0.3  # the derivative is not trivially small
    assert err.max() < tol_all
    settled = slice(round(0.1 * rate), None)
    assert err[settled].max() < tol_after
    # The comparison is sharp enough to see the lateral-slip term of ė_y: the same
    # derivative with v_lat = 0 misses by more than 10× the tolerance.
    r = Config().platform.r
    no_slip = []
    for t, x, y, phi, e1, e2, _, *_rest in a[1:-1]:
        err_xi = tracking_error(x, y, phi, trajectory.at(t))
        no_slip.append(samson(err_xi, trajectory.at(t), 1.0, 1.0, r * e1, r * e2, 0.0).omega_r_dot)
    assert np.abs(fd[:, 1] - np.array(no_slip))[settled].max() > 10 * tol_after


def test_errata_the_printed_law_9_lost_a_cosine() -> None:
    """(9) prints v_r = v_d·e_φ − e_x. On the trajectory (zero error) that asks for
    v_r = 0 instead of v_d, and V = k2/2 (e_x² + e_y²) + e_φ²/2 can grow; Samson's
    v_r = v_d·cos e_φ − e_x (ours) gives v_r = v_d and V̇ = −k2 e_x² − k1 e_φ² ≤ 0."""
    k1 = k2 = 1.0
    v_d, w_d = 2.0, 0.1
    d = desired(v=v_d, omega=w_d)
    ours = samson(TrackingError(0.0, 0.0, 0.0), d, k1, k2, 0.0, 0.0, 0.0)
    assert ours.v_r == v_d
    assert v_d * 0.0 - 0.0 == 0.0  # the print's v_r at zero error: the platform stops

    def v_dot(e_x: float, e_y: float, e_phi: float, v_r: float) -> float:
        w = w_d - k1 * e_phi - k2 * (math.sin(e_phi) / e_phi if e_phi else 1.0) * v_d * e_y
        ex_dot = w * e_y + v_r - v_d * math.cos(e_phi)
        ey_dot = -w * e_x + v_d * math.sin(e_phi)
        return k2 * (e_x * ex_dot + e_y * ey_dot) + e_phi * (w - w_d)

    e = (-1.0, 0.0, 0.0)  # behind the reference point, heading right
    printed = v_dot(*e, v_r=v_d * e[2] - e[0])
    samsons = v_dot(*e, v_r=samson(TrackingError(*e), d, k1, k2, 0.0, 0.0, 0.0).v_r)
    assert printed == pytest.approx(k2 * (v_d - 1.0)) and printed > 0.0  # V grows
    assert samsons == pytest.approx(-k2 * e[0] ** 2)

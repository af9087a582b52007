"""The one metrics function (`ssmp_ctrl.core.record.tracking_figures`) on hand-computed rows."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ssmp_ctrl.core.record import METRICS, tracking_figures
from ssmp_ctrl.params import Platform

P = Platform()


def test_figures_of_two_rows_computed_by_hand() -> None:
    eta = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])  # straight ahead, no slip
    tau = np.array([[1.0] * 4, [2.0] * 4])
    f = tracking_figures(np.array([3.0, 4.0]), np.array([0.1, -0.2]), eta, tau, 0.01, P)
    assert set(f) == set(METRICS)
    assert f["rms_position_error_m"] == pytest.approx(math.sqrt(12.5))
    assert f["final_position_error_m"] == 4.0  # last 10 % of 2 rows: the last one
    assert f["max_position_error_m"] == 4.0
    assert f["final_abs_heading_error_rad"] == pytest.approx(0.2)
    assert f["final_abs_course_error_rad"] == pytest.approx(0.2)  # no slip: course = heading
    assert f["max_abs_torque_Nm"] == 2.0
    assert f["energy_J"] == pytest.approx((4 * 1.0 + 4 * 2.0) * 0.01)  # every θ̇_i = 1 rad/s
    assert f["max_abs_lateral_slip_mps"] == 0.0


def test_course_error_subtracts_the_slip_angle_and_slip_is_r_eta3() -> None:
    eta = np.array([[1.0, 0.0, 1.0]])  # sliding sideways as fast as forwards: 45°
    f = tracking_figures(np.array([0.0]), np.array([math.pi / 4]), eta, np.zeros((1, 4)), 0.01, P)
    assert f["final_abs_course_error_rad"] == pytest.approx(0.0, abs=1e-12)
    assert f["max_abs_lateral_slip_mps"] == pytest.approx(P.r)


def test_energy_counts_the_turning_wheels_with_their_sign() -> None:
    eta = np.array([[0.0, 2.0, 0.0]])  # turning on the spot: θ̇ = ∓ 2b
    tau = np.array([[-1.0, -1.0, 1.0, 1.0]])
    f = tracking_figures(np.array([0.0]), np.array([0.0]), eta, tau, 0.5, P)
    assert f["energy_J"] == pytest.approx(4 * 2.0 * P.b * 0.5)


def test_a_non_finite_row_makes_its_figures_nan() -> None:
    eta = np.array([[1.0, 0.0, 0.0], [math.nan, 0.0, 0.0]])
    f = tracking_figures(np.array([1.0, 2.0]), np.zeros(2), eta, np.zeros((2, 4)), 0.01, P)
    assert f["max_position_error_m"] == 2.0
    assert math.isnan(f["energy_J"])

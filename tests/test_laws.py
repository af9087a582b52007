"""The three laws of `ssmp_ctrl.core.laws` in lockstep simulation (`simulate`, 500 Hz, Coulomb
friction in plant and controller, start = trajectory start + (0.5, −0.5, 0.2)), with the
figures measured on this code pinned; and the pieces they are made of."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pydantic import ValidationError

from ssmp_ctrl.core.baseline import BaselineController
from ssmp_ctrl.core.controller import Controller, Measurement
from ssmp_ctrl.core.laws import LAWS, make_controller
from ssmp_ctrl.core.record import COLUMNS
from ssmp_ctrl.core.slip_aware import SlipAwareController
from ssmp_ctrl.core.trajectory import Circle, FigureEight, Square, offset_start
from ssmp_ctrl.params import Baseline, Config
from ssmp_ctrl.params import Controller as ControllerParams
from ssmp_ctrl.sim.closed_loop import SimResult, simulate

pytestmark = pytest.mark.slow  # long closed-loop runs of every law


def with_law(law: str, **ctl) -> Config:
    c = Config()
    return dataclasses.replace(c, controller=dataclasses.replace(c.controller, law=law, **ctl))


def run(law: str, traj, duration: float, **ctl) -> SimResult:
    return simulate(with_law(law, **ctl), traj, duration, offset_start(traj))


def col(res: SimResult, name: str) -> np.ndarray:
    return res.series.array()[:, COLUMNS.index(name)]


def position_error(res: SimResult) -> np.ndarray:
    return np.hypot(col(res, "e_x_m"), col(res, "e_y_m"))


def test_make_controller_picks_the_law_and_the_default_is_the_papers() -> None:
    cfg = Config()
    assert cfg.controller.law == "paper"
    kinds = {"paper": Controller, "slip-aware": SlipAwareController, "baseline": BaselineController}
    assert set(kinds) == set(LAWS)
    for law, kind in kinds.items():
        ctl = make_controller(cfg.platform, with_law(law).controller, Circle())
        assert type(ctl) is kind
        assert ctl.eta3_ref == 0.0
    with pytest.raises(ValidationError):
        ControllerParams(law="pure-pursuit")  # type: ignore[arg-type]


def test_slip_aware_is_the_paper_law_when_there_is_no_slip() -> None:
    """With η3 = 0 measured, x̂ stays 0, so δ = 0: torques, η_r, η̇_r equal the paper's
    controller bit for bit (the dynamic part, law (10) + (14), is a copy: this checks it)."""
    rng = np.random.default_rng(11)
    cfg = with_law("slip-aware", torque_limit_Nm=80.0)
    traj = FigureEight()
    paper = Controller(cfg.platform, cfg.controller, traj)
    slip = SlipAwareController(cfg.platform, cfg.controller, traj)
    for k in range(300):
        t = 0.002 * k
        d = traj.at(t)
        m = Measurement(
            d.x + rng.normal(0, 0.3), d.y + rng.normal(0, 0.3), d.phi + rng.normal(0, 0.2),
            (rng.normal(8, 2), rng.normal(0, 2), 0.0),
        )  # fmt: skip
        a, b = paper.step(m, t, 0.002), slip.step(m, t, 0.002)
        assert a.tau == b.tau and a.eta_r == b.eta_r and a.eta_r_dot == b.eta_r_dot
        assert a.error == b.error and a.saturated == b.saturated
        assert paper.eta3_ref == slip.eta3_ref
    assert slip.icr_offset_m == 0.0 and slip.crab == 0.0


@pytest.fixture(scope="module")
def slip_circle() -> tuple[SimResult, SlipAwareController]:
    cfg = with_law("slip-aware")
    holder: list = []
    import ssmp_ctrl.sim.closed_loop as sim

    real = sim.make_controller

    def spy(*args):
        holder.append(real(*args))
        return holder[-1]

    sim.make_controller = spy
    try:
        res = simulate(cfg, Circle(), 60.0, offset_start(Circle()))
    finally:
        sim.make_controller = real
    return res, holder[0]


def test_slip_aware_circle_error_well_below_the_papers(slip_circle) -> None:
    """Circle, 60 s. Measured: final (mean over the last 6 s) position error 0.59 cm
    (the paper's law: 5.7 cm, tests/test_closed_loop.py); at most 4.2 cm after t = 30 s,
    below 1 cm from t = 52.1 s on (x̂ converges with T_x = 10 s); rms 10.85 cm (paper
    11.9 cm); x̂ = 0.57 m ≈ v_lat/ω; crab angle 0.057 rad; the direction of the velocity
    (course) is on the path's within 10 mrad over the last 6 s."""
    res, ctl = slip_circle
    s, e, t = res.summary, position_error(res), col(res, "t_s")
    assert not s["diverged"]
    assert s["final_position_error_m"] == pytest.approx(0.0059, abs=0.0008)
    assert s["final_position_error_m"] < 0.0571 / 5
    assert e[t >= 30.0].max() == pytest.approx(0.042, abs=0.002)
    assert e[t >= 53.0].max() < 0.01
    assert s["rms_position_error_m"] == pytest.approx(0.1085, abs=0.002)
    tail = t >= 54.0
    v_lat, w = col(res, "v_lat_mps")[tail], 0.127 * col(res, "eta2_rad_s")[tail]
    assert ctl.icr_offset_m == pytest.approx(float(np.mean(v_lat / w)), rel=0.02)
    assert ctl.icr_offset_m == pytest.approx(0.57, abs=0.02)
    assert ctl.crab == pytest.approx(math.asin(ctl.icr_offset_m * 0.1 / 1.0), rel=0.01)
    course = col(res, "e_phi_rad")[tail] - np.arctan2(
        col(res, "eta3_rad_s")[tail], col(res, "eta1_rad_s")[tail]
    )
    assert np.abs(course).max() < 0.01
    assert s["max_abs_torque_Nm"] == pytest.approx(219.1, abs=0.5)  # the start from rest


def test_slip_aware_square_is_the_papers_between_corners() -> None:
    """Square, 25 s (one corner at 20 s): ω_d = 0, so δ* = 0 throughout; the run is the
    paper's to within the transient of the start. Measured: error 0.13 mm just before the
    corner, 1.11 m peak after it, as the paper's law (tests/test_closed_loop.py)."""
    res = run("slip-aware", Square(), 25.0)
    e, t = position_error(res), col(res, "t_s")
    assert not res.summary["diverged"]
    assert e[(t >= 19.5) & (t < 20.0)].max() < 1e-3
    assert e[t >= 20.0].max() == pytest.approx(1.11, abs=0.02)


def test_baseline_tracks_the_circle_with_the_papers_standing_error() -> None:
    """Circle, 60 s, default gains (K_p = 10, K_i = 800). Measured: final position error
    5.69 cm and heading error 0.0564 rad (as the paper's law: both rest on law (9), which
    ignores the slip), rms 12.36 cm, peak torque 81.8 N·m, at most 8.1 cm after 30 s."""
    res = run("baseline", Circle(), 60.0)
    s = res.summary
    assert not s["diverged"]
    assert s["final_position_error_m"] == pytest.approx(0.0569, abs=0.002)
    assert s["final_abs_heading_error_rad"] == pytest.approx(0.0564, abs=0.002)
    assert s["rms_position_error_m"] == pytest.approx(0.1236, abs=0.003)
    assert s["max_abs_torque_Nm"] == pytest.approx(81.8, abs=1.0)
    e, t = position_error(res), col(res, "t_s")
    assert e[t >= 30.0].max() < 0.085


def test_baseline_tracks_the_square_leg_and_recovers_from_the_corner() -> None:
    """Square, 30 s (corner at 20 s). Measured: position error at most 0.76 mm in the half
    second before the corner, a peak of 1.10 m after it, 3.0 cm at t = 30 s; peak torque
    101.5 N·m (the paper's law: 556 N·m at the corner)."""
    res = run("baseline", Square(), 30.0)
    e, t = position_error(res), col(res, "t_s")
    assert not res.summary["diverged"]
    assert e[(t >= 19.5) & (t < 20.0)].max() < 1e-3
    assert e[t >= 20.0].max() == pytest.approx(1.10, abs=0.02)
    assert e[-1] < 0.05
    assert res.summary["max_abs_torque_Nm"] == pytest.approx(101.5, abs=1.5)


def test_baseline_wheel_speeds_are_diff_drive_controllers() -> None:
    """θ̇_L,R = (v ∓ ω·s/2)/r with s = multiplier·2b; the PI output clips to the limit and
    its integral does not wind up while clipped."""
    cfg = with_law("baseline", torque_limit_Nm=5.0)
    p = cfg.platform
    ctl = BaselineController(p, cfg.controller, Circle())
    left, right = ctl.wheel_targets(1.0, 0.5)
    assert left == pytest.approx((1.0 - 0.5 * p.b) / p.r)
    assert right == pytest.approx((1.0 + 0.5 * p.b) / p.r)
    wide = dataclasses.replace(cfg.controller, baseline=Baseline(wheel_separation_multiplier=2.0))
    assert BaselineController(p, wide, Circle()).wheel_targets(0.0, 1.0)[1] == pytest.approx(
        2 * p.b / p.r
    )
    rest = Measurement(0.0, -1.0, 0.0, (0.0, 0.0, 0.0))  # at rest, 1 m off the circle
    for k in range(100):
        out = ctl.step(rest, 0.002 * k, 0.002)
        assert out.saturated and max(map(abs, out.tau)) == 5.0
    assert max(map(abs, ctl.integral)) < 0.002 * 2  # frozen after the first step
    assert out.eta_r[2] == 0.0  # differential-drive kinematics: no lateral slip


def test_cycle_uses_the_configured_law() -> None:
    """The CAN loop's ControlCycle takes its controller from make_controller."""
    from ssmp_ctrl.protocol.frames import SsmpProtocol
    from ssmp_ctrl.runtime.cycle import ControlCycle
    from ssmp_ctrl.runtime.session import make_driver

    class NoBus:
        def send(self, msg, timeout=None) -> None:
            pass

    cfg = with_law("slip-aware")
    protocol = SsmpProtocol(cfg.frames, cfg.drives.node_ids)
    driver = make_driver(cfg, NoBus(), protocol)
    cycle = ControlCycle(cfg, protocol, driver, Circle(), offset_start(Circle()))
    assert isinstance(cycle.controller, SlipAwareController)

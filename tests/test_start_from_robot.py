"""Start from the robot: the pose comes from the first localization sample (or the
dead-reckoning origin), frames already on the bus never fault the run, and the
trajectory can be anchored where the robot stands (issue 11, point 1)."""

from __future__ import annotations

import csv
import json
import math
import time

import can
import pytest

from hil_sim.node import start_plant_thread
from ssmp_ctrl.cli import main
from ssmp_ctrl.core.kinematic import wrap_angle
from ssmp_ctrl.core.trajectory import SampledPath, anchored, make_trajectory
from ssmp_ctrl.params import Config, Controller, Drives, Sil, load_config
from ssmp_ctrl.protocol.frames import LocPose, LocVelocity, SsmpProtocol
from ssmp_ctrl.runtime.cycle import ControlCycle
from ssmp_ctrl.runtime.replay import check, load_run_info
from ssmp_ctrl.runtime.session import RunSpec, make_driver, run_controller
from tests.can_helpers import (
    free_udp_port,
    run_ssmp,
    ssmp_env,
    ssmp_process,
    udp_args,
    virtual_channel,
)

ROBOT = (1.0, -0.8, 0.5)  # where the robot stands (the case)


# --- the pure part ---------------------------------------------------------------------
@pytest.mark.parametrize("name", ["circle", "square", "figure8", "line"])
def test_anchored_trajectory_starts_at_the_pose_rigidly_moved(name: str) -> None:
    base = make_trajectory(name)
    moved = anchored(base, ROBOT)
    d0 = moved.at(0.0)
    assert (d0.x, d0.y, d0.phi) == pytest.approx(ROBOT)
    turn = ROBOT[2] - base.at(0.0).phi
    for t in (0.5, 7.0, 23.0):
        a, b = base.at(t), moved.at(t)
        # same speeds, heading turned by `turn`, distances to the start kept
        assert (b.v, b.omega, b.v_dot, b.omega_dot) == (a.v, a.omega, a.v_dot, a.omega_dot)
        assert b.phi == pytest.approx(a.phi + turn)
        da = math.hypot(a.x - base.at(0).x, a.y - base.at(0).y)
        assert math.hypot(b.x - ROBOT[0], b.y - ROBOT[1]) == pytest.approx(da)
        # the motion's direction is the heading's (a unicycle path stays one)
        b2 = moved.at(t + 1e-5)
        if name != "square":
            direction = math.atan2(b2.y - b.y, b2.x - b.x)
            assert wrap_angle(direction - b.phi) == pytest.approx(0.0, abs=1e-3)
    assert moved.default_duration_s == base.default_duration_s


def test_a_csv_path_is_anchored_too(tmp_path) -> None:
    path = tmp_path / "p.csv"
    rows = ["t,x,y"] + [f"{t},{5 + t},{3 + 0.1 * t * t}" for t in range(8)]
    path.write_text("\n".join(rows) + "\n")
    base = SampledPath.from_csv(path)
    moved = anchored(base, (0.0, 0.0, 0.0))
    d0 = moved.at(0.0)
    assert (d0.x, d0.y, d0.phi) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    assert moved.at(3.0).v == pytest.approx(base.at(3.0).v)


def _cycle(initial, anchor="robot") -> ControlCycle:
    cfg = Config()
    protocol = SsmpProtocol()
    driver = make_driver(cfg, _NoBus(), protocol)
    return ControlCycle(cfg, protocol, driver, make_trajectory("circle"), initial, anchor=anchor)


class _NoBus:
    def send(self, msg, timeout=None) -> None:
        pass


def _loc(protocol: SsmpProtocol, pose, counter: int) -> tuple[can.Message, can.Message]:
    return protocol.encode_loc(LocPose(*pose, counter), LocVelocity(0.0, 0.0, 0.0, counter))


def test_without_localization_the_run_starts_at_the_dead_reckoning_origin() -> None:
    cyc = _cycle(None)
    m, _ = cyc.update(0.0, 0.002)
    assert (m.x, m.y, m.phi) == (0.0, 0.0, 0.0) == cyc.start_pose


def test_samples_before_the_start_only_move_the_start_pose() -> None:
    """Many samples (the robot pushed by hand) before RUNNING: each is judged against
    the one before it, never against a configured pose; RUNNING starts at the last."""
    cyc = _cycle(None)
    p = cyc.protocol
    for k in range(40):
        pose = (ROBOT[0] + 0.01 * k, ROBOT[1], ROBOT[2])
        for msg in _loc(p, pose, k & 0xF):
            cyc.read(msg, 0.0)
    assert cyc.loc_bad_in_row == 0 and cyc.counts.rejected == 0
    m, _ = cyc.update(0.0, 0.002)
    assert (m.x, m.y, m.phi) == pytest.approx((ROBOT[0] + 0.39, ROBOT[1], ROBOT[2]), abs=1e-3)
    d = cyc.controller.trajectory.at(0.0)  # anchored where the robot stood
    assert (d.x, d.y, d.phi) == pytest.approx(cyc.start_pose)


def test_an_asserted_initial_pose_is_checked_against_the_first_sample() -> None:
    cyc = _cycle((0.0, 0.0, 0.0), anchor="world")
    for msg in _loc(cyc.protocol, ROBOT, 0):
        cyc.read(msg, 0.0)
    assert cyc.loc_bad_in_row == 1 and cyc.loc_received == 0  # 1.3 m away: discarded
    cyc = _cycle(None, anchor="world")
    for msg in _loc(cyc.protocol, ROBOT, 0):
        cyc.read(msg, 0.0)
    assert cyc.loc_bad_in_row == 0 and cyc.loc_received == 1


# --- against the SIL plant, lockstep (deterministic) ------------------------------------
def _robot_run(tmp_path, cfg: Config, anchor: str, duration_s: float = 3.0, lockstep=True):
    """The plant started first at ROBOT with its frames on the bus, then the controller
    with no start pose of its own (as `ssmp run`)."""
    channel = virtual_channel()
    bus = can.Bus(interface="virtual", channel=channel)
    plant_bus = can.Bus(interface="virtual", channel=channel)
    plant = start_plant_thread(cfg, plant_bus, ROBOT, lockstep, idle_timeout_s=None)
    try:
        time.sleep(0.3)  # announcing feedback on the bus before the controller starts
        spec = RunSpec("circle", None, duration_s, None, lockstep, anchor)
        result, summary = run_controller(
            cfg, bus, make_trajectory("circle"), spec, tmp_path, log_channel=channel
        )
    finally:
        plant.stop()
        bus.shutdown()
        plant_bus.shutdown()
    return result, summary


def test_run_starts_where_the_robot_stands_and_tracks_from_there(tmp_path) -> None:
    _, s = _robot_run(tmp_path, Config(), "robot")
    assert (s["final_state"], s["stop_reason"]) == ("STOPPED", "NONE"), s["stop_message"]
    assert s["start_pose"] == pytest.approx(list(ROBOT), abs=1e-3)  # LocPose resolution
    assert s["initial_pose"] == s["start_pose"] and s["anchor"] == "robot"
    with (tmp_path / "timeseries.csv").open() as fh:
        first = next(csv.DictReader(fh))  # the first RUNNING cycle
    pose = [float(first[k]) for k in ("x_m", "y_m", "phi_rad")]
    desired = [float(first[k]) for k in ("x_d_m", "y_d_m", "phi_d_rad")]
    assert pose == desired == pytest.approx(list(ROBOT), abs=1e-3)
    # from zero error, only what the paper's law leaves while the circle speeds it up
    # from rest to 1 m/s and the lateral slip builds (docs/comparison.md)
    assert s["max_position_error_m"] < 0.2
    assert not [e for e in s["events"] if e["kind"] == "discarded"]
    cfg, spec = load_run_info(tmp_path / "run.json")
    assert spec.initial_pose is None and spec.anchor == "robot"
    assert check(tmp_path / "frames.log", cfg, spec).exact  # replay anchors the same way


def test_a_large_initial_error_is_approached_within_the_torque_limit(tmp_path) -> None:
    """The circle where it is (from the origin), the robot 1.35 m and 0.5 rad away."""
    cfg = Config(controller=Controller(torque_limit_Nm=40.0))
    _, s = _robot_run(tmp_path, cfg, "world", duration_s=20.0)
    assert (s["final_state"], s["stop_reason"]) == ("STOPPED", "NONE"), s["stop_message"]
    assert s["start_pose"] == pytest.approx(list(ROBOT), abs=1e-3)
    assert s["max_abs_torque_Nm"] <= 40.0
    assert s["final_position_error_m"] < 0.1 < 1.2 < s["max_position_error_m"]


# --- the procedure: `ssmp plant` first, then `ssmp run`, over udp ---------------
def test_plant_first_then_run_over_udp(tmp_path) -> None:
    """`ssmp plant` at (1.0, -0.8, 0.5) with its frames on the bus for 3 s, then
    `ssmp run --trajectory circle` in its own process: it starts from the robot."""
    port = free_udp_port()
    cfg_file = tmp_path / "robot.toml"
    # a loaded shared machine stalls for tens of ms: watchdogs that survive it
    cfg_file.write_text(
        "[drives]\nfeedback_timeout_s = 0.2\n[safety]\nlocalization_timeout_s = 1.0\n"
        "[sil]\ncommand_timeout_s = 0.5\n"
    )
    out = tmp_path / "out"
    env = ssmp_env()
    plant_args = ["plant", *udp_args(port), "--initial", ",".join(map(str, ROBOT))]
    with ssmp_process([*plant_args, "--config", str(cfg_file)], env) as plant:
        time.sleep(3.0)
        assert plant.poll() is None
        res = run_ssmp(
            ["run", "--i-have-estop", *udp_args(port), "--config", str(cfg_file),
             "--trajectory", "circle", "--duration", "2", "--out", str(out)],
            env,
        )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["start_pose"] == pytest.approx(list(ROBOT), abs=0.01)
    assert s["max_position_error_m"] < 0.2
    latency = startup_latency_s(out / "frames.log", load_config(cfg_file))
    print(f"start-up latency from the first localization sample: {latency * 1e3:.1f} ms")
    assert latency > 0


def startup_latency_s(log, cfg: Config) -> float:
    """From the first localization sample the controller received to its first enabled
    torque command (the first RUNNING cycle), as its log says."""
    p = SsmpProtocol(cfg.frames, cfg.drives.node_ids)
    first_loc = first_cmd = None
    for msg in can.LogReader(str(log)):
        if first_loc is None and msg.is_rx and msg.arbitration_id == cfg.frames.loc_pose:
            first_loc = msg.timestamp
        if not msg.is_rx and msg.arbitration_id in {c.frame_id for c in p.torque}:
            cmd = p.decode(msg)
            if cmd.enable and cmd.torque_Nm != 0.0:
                first_cmd = msg.timestamp
                break
    assert first_loc is not None and first_cmd is not None
    return first_cmd - first_loc


def test_run_shows_only_robot_options(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = capsys.readouterr().out
    for plant_only in ("--plant-friction", "--lockstep", "--fault"):
        assert plant_only not in text
    assert "--anchor" in text and "default: robot" in text


# --- a backlog at the start, real time -------------------------------------------------
@pytest.mark.slow
def test_a_backlog_queued_before_the_first_cycle_never_faults_the_run(tmp_path, monkeypatch):
    """Frames pile up in the receive queue between the start-up and the first cycle (here
    the start of the GC discipline made 0.8 s slow, as a collection is in a slow VM: some
    4800 frames of the real-time plant, 19× what one cycle drains). `ControlLoop.begin`
    reads them before the deadline grid starts (for 0.5 s at most; what is left, ENABLING
    drains 256 a cycle), ENABLING waits for fresh ENABLED feedback, and the watchdogs
    start with RUNNING, so the stale backlog never faults the run (issue 11: frames on
    the bus before the start never fault it)."""
    from ssmp_ctrl.runtime import gc_policy

    start = gc_policy.GcDiscipline.start

    def slow_start(self) -> None:
        start(self)
        time.sleep(0.8)

    monkeypatch.setattr(gc_policy.GcDiscipline, "start", slow_start)
    # watchdogs that a loaded machine's scheduling gaps do not trip, all far below 0.8 s
    cfg = Config(drives=Drives(feedback_timeout_s=0.2), sil=Sil(command_timeout_s=0.3))
    _, summary = _robot_run(tmp_path, cfg, "robot", duration_s=1.0, lockstep=False)
    assert summary["loop"]["frames_in"] > 4000  # the backlog was read (and logged)
    assert summary["stop_reason"] not in ("LOCALIZATION_LOST", "FEEDBACK_TIMEOUT")

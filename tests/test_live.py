"""Live reference sources (issue 15, point 1): streamed paths and twists.

The core (`ssmp_ctrl.core.live`) on explicit times; the transport (`runtime.live_source`)
over loopback UDP and a local socket; whole lockstep SIL runs fed by a scripted source
(deterministic); and `ssmp sil --reference` fed by `ssmp send-path` / `ssmp teleop`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import socket
import subprocess

import numpy as np
import pytest
from can_helpers import (
    run_in_process,
    ssmp_argv,
    ssmp_env,
    ssmp_process,
)

from ssmp_ctrl.core.controller import Controller, Measurement
from ssmp_ctrl.core.live import (
    LiveTrajectory,
    PathUpdate,
    StopUpdate,
    TwistUpdate,
    smoothstep,
    stop_warp,
)
from ssmp_ctrl.errors import InputError
from ssmp_ctrl.params import Config, LiveReference
from ssmp_ctrl.runtime.live_source import (
    LiveFeed,
    MessageError,
    ScriptedSource,
    SocketSource,
    decode,
    encode,
    parse_address,
    read_updates,
)
from ssmp_ctrl.runtime.replay import check, load_run_info
from ssmp_ctrl.runtime.session import RunSpec, live_trajectory

FIELDS = ("x", "y", "phi", "v", "omega", "v_dot", "omega_dot")


def straight(speed=0.5, seconds=20, y=0.0):
    return PathUpdate(tuple((float(t), speed * t, y) for t in range(seconds + 1)))


def arc(x0, y0, radius=3.0, rate=0.15, seconds=12, step=0.25):
    n = round(seconds / step)
    return PathUpdate(
        tuple(
            (i * step, x0 + radius * math.sin(rate * i * step),
             y0 + radius * (1 - math.cos(rate * i * step)))
            for i in range(n + 1)
        )
    )  # fmt: skip


def sampled(traj: LiveTrajectory, t0: float, t1: float, dt: float, at_t=()):
    """Desired states on a grid, applying `at_t` = [(t, update)] at their cycle."""
    pending = sorted(at_t, key=lambda e: e[0])
    rows = []
    for i in range(round((t1 - t0) / dt) + 1):
        t = t0 + i * dt
        while pending and pending[0][0] <= t + 1e-12:
            assert traj.apply(pending.pop(0)[1], t)
        traj.tick(t)
        d = traj.at(t)
        rows.append([t, *(getattr(d, f) for f in FIELDS)])
    return np.array(rows, dtype=float)


def max_steps(rows: np.ndarray) -> np.ndarray:
    return np.abs(np.diff(rows[:, 1:], axis=0)).max(axis=0)


# --- the pure parts -------------------------------------------------------------------------
def test_smoothstep_and_stop_warp_have_flat_ends():
    assert smoothstep(0.0) == (0.0, 0.0) and smoothstep(1.0) == (1.0, 0.0)
    assert smoothstep(0.5)[0] == pytest.approx(0.5)
    # σ covers half the stop time; σ̇ 1 → 0 with σ̈ = 0 at both ends
    assert stop_warp(0.0, 2.0) == (0.0, 1.0, -0.0)
    gained, sd, sdd = stop_warp(1.0, 2.0)
    assert gained == pytest.approx(1.0) and sd == 0.0 and sdd == 0.0
    # σ̇ is the derivative of σ (finite differences)
    h = 1e-6
    g1, g0 = stop_warp(0.3 + h, 2.0)[0], stop_warp(0.3 - h, 2.0)[0]
    assert (g1 - g0) / (2 * h * 2.0) == pytest.approx(stop_warp(0.3, 2.0)[1], rel=1e-6)


def test_a_path_switched_mid_run_keeps_the_desired_state_continuous():
    """A second path arriving at t = 5 s is blended in: no component of the desired
    state jumps (steps on a 1 ms grid stay O(dt)); switched hard, they would."""
    script = [(0.0, straight()), (5.0, arc(2.0, 1.0))]
    dt = 1e-3
    rows = sampled(LiveTrajectory((0.0, 0.0, 0.0)), 0.0, 8.0, dt, script)
    steps = max_steps(rows)
    # pose and velocities move by at most ~|rate| · dt; accelerations by jerk · dt
    assert steps[:5].max() < 0.01, dict(zip(FIELDS, steps))
    assert steps[5:].max() < 0.05, dict(zip(FIELDS, steps))
    # the same switch without a blend: the pose jumps by the distance between the paths
    hard = LiveTrajectory((0.0, 0.0, 0.0), LiveReference(blend_s=1e-9))
    jumps = max_steps(sampled(hard, 0.0, 8.0, dt, script))
    assert jumps[0] > 0.3 and jumps[1] > 0.9, dict(zip(FIELDS, jumps))
    # after the blend the new path is followed as sent
    d = LiveTrajectory((0.0, 0.0, 0.0))
    rows = sampled(d, 0.0, 6.0, dt, script)
    assert rows[-1][1] == pytest.approx(2.0 + 3.0 * math.sin(0.15), abs=1e-6)


def _eta_r_steps(blend_s: float, dt: float) -> np.ndarray:
    """Largest cycle-to-cycle change of (η1r, η2r, η̇1r, η̇2r) around a path switch at
    t = 5 s, the controller stepping on a measurement held near the desired pose."""
    cfg = Config()
    traj = LiveTrajectory((0.0, 0.0, 0.0), LiveReference(blend_s=blend_s))
    ctl = Controller(cfg.platform, cfg.controller, traj)
    script = [(0.0, straight()), (5.0, arc(2.5, 0.5))]
    etas = []
    for k in range(round(4.5 / dt), round(6.0 / dt)):
        t = k * dt
        if k == round(4.5 / dt):
            traj.apply(script[0][1], 0.0)
        if script[1:] and t >= 5.0 - 1e-12:
            traj.apply(script.pop(1)[1], t)
        traj.tick(t)
        d = traj.at(t)
        r = cfg.platform.r
        m = Measurement(d.x + 0.05, d.y - 0.05, d.phi + 0.02, (d.v / r, d.omega / r, 0.0))
        out = ctl.step(m, t, dt)
        etas.append([*out.eta_r[:2], *out.eta_r_dot[:2]])
    return np.abs(np.diff(np.array(etas), axis=0)).max(axis=0)


def test_eta_r_and_its_derivative_stay_continuous_across_the_switch():
    """Continuity, measured: with the period 4× shorter, the largest step of η_r and
    η̇_r around the switch is ~4× smaller (a jump would stay the same size, as the
    hard switch shows)."""
    ratio = _eta_r_steps(0.5, 0.0005) / _eta_r_steps(0.5, 0.002)
    assert np.all(ratio < 0.4), ratio
    hard = _eta_r_steps(1e-9, 0.0005) / _eta_r_steps(1e-9, 0.002)
    assert np.all(hard > 0.8), hard


def test_a_silent_path_stream_decelerates_along_the_path_to_rest():
    p = LiveReference(stop_s=2.0, path_timeout_s=1.0)
    traj = LiveTrajectory((0.0, 0.0, 0.0), p)
    rows = sampled(traj, 0.0, 6.0, 1e-3, [(0.0, straight())])
    t, y, v = rows[:, 0], rows[:, 2], rows[:, 4]
    assert traj.stats.timeouts == 1
    assert v[t < 1.0].max() == pytest.approx(0.5)  # moving until the time-out
    stopping = (t > 1.0) & (t < 3.0)
    assert np.all(np.diff(v[stopping]) <= 1e-12)  # slowing down monotonically
    rest = t >= 3.002  # the time-out is seen at the first cycle past 1 s
    assert np.all(v[rest] == 0.0) and np.all(rows[rest, 5:] == 0.0)
    # on the path (y = 0), at x = 0.5 m/s · (1 s + 2 s / 2): 1 m (+ the 1 ms cycle)
    assert np.all(np.abs(y) < 1e-9)
    assert rows[-1][1] == pytest.approx(1.0, abs=1e-3)
    # a path that runs out stops exactly at its last point, however long the stream lives
    short = LiveTrajectory((0.0, 0.0, 0.0), LiveReference(path_timeout_s=100.0))
    rows = sampled(short, 0.0, 8.0, 1e-3, [(0.0, straight(seconds=4))])
    assert rows[-1][1] == pytest.approx(2.0, abs=1e-9) and rows[-1][4] == 0.0
    assert short.stats.timeouts == 0


def test_teleop_timeout_brings_the_twist_reference_to_rest():
    """One twist, then silence: the reference follows it (integrated, unicycle) until
    cmd_timeout_s = 0.5 s, then is brought to rest; a stream keeps it going."""
    traj = LiveTrajectory((1.0, 2.0, 0.5))
    rows = sampled(traj, 0.0, 5.0, 1e-3, [(0.0, TwistUpdate(0.6, 0.3))])
    t, v, w = rows[:, 0], rows[:, 4], rows[:, 5]
    assert traj.stats.timeouts == 1
    i_peak = int(np.argmax(v))
    assert 0.5 <= t[i_peak] <= 0.7  # speeding up until the time-out (v̇ is continuous)
    assert v[t >= 4.5].max() < 1e-3 and abs(w[t >= 4.5]).max() < 1e-3
    assert max_steps(rows)[3:].max() < 0.02  # v, ω, v̇, ω̇: steps of jerk · dt, no jumps
    # the pose is the integral of (v, ω): heading gained = ∫ω dt
    assert rows[-1][3] - 0.5 == pytest.approx(np.trapezoid(w, t), abs=1e-4)
    # kept alive at 20 Hz it reaches the command
    alive = LiveTrajectory((0.0, 0.0, 0.0))
    stream = [(k * 0.05, TwistUpdate(0.6, 0.3)) for k in range(100)]
    rows = sampled(alive, 0.0, 5.0, 1e-3, stream)
    assert rows[-1][4] == pytest.approx(0.6, abs=1e-3) and alive.stats.timeouts == 0


def test_stop_message_and_bad_updates():
    traj = LiveTrajectory((0.0, 0.0, 0.0))
    still = tuple((float(t), 1.0, 0.0) for t in range(5))
    assert not traj.apply(PathUpdate(still), 0.0)
    assert "stops" in traj.stats.last_error  # zero speed: the heading is undefined
    assert not traj.apply(PathUpdate(((0.0, 0.0, 0.0), (1.0, 1.0, 0.0))), 0.0)
    assert "needs 4" in traj.stats.last_error
    backwards_in_time = tuple((float(-t), t, 0.0) for t in range(5))
    assert not traj.apply(PathUpdate(backwards_in_time), 0.0)
    assert not traj.apply(PathUpdate(((0.0, 0.0, float("nan")),) * 5), 0.0)
    assert traj.stats.rejected == 4 and traj.mode == "rest"
    rows = sampled(traj, 0.0, 3.0, 1e-3, [(0.0, TwistUpdate(0.4, 0.0)), (1.0, StopUpdate())])
    assert rows[-1][4] < 0.01 and traj.stats.stops == 1


def test_a_path_with_headings_against_its_tangent_is_driven_backwards():
    back = PathUpdate(tuple((float(t), -0.5 * t, 0.0, 0.0) for t in range(11)))
    traj = LiveTrajectory((0.0, 0.0, 0.0), LiveReference(path_timeout_s=10.0))
    rows = sampled(traj, 0.0, 3.0, 1e-3, [(0.0, back)])
    assert rows[-1][4] == pytest.approx(-0.5) and rows[-1][3] == pytest.approx(0.0, abs=1e-9)
    assert rows[-1][1] == pytest.approx(-1.5)  # on the path at t = 3 s (the blend is over)


# --- the transport ------------------------------------------------------------------------
def test_message_format_round_trip_and_errors():
    for u in (straight(seconds=3), TwistUpdate(0.5, -0.25), StopUpdate()):
        assert decode(encode(u)) == u
    for bad, why in (
        (b"\xff", "JSON"),
        (b"[]", "not an ssmp"),
        (b'{"ssmp": 2, "type": "stop"}', "not an ssmp"),
        (b'{"ssmp": 1, "type": "fly"}', "unknown"),
        (b'{"ssmp": 1, "type": "twist", "v": "1", "omega": 0}', "finite"),
        (b'{"ssmp": 1, "type": "path", "points": 3}', "list"),
    ):
        with pytest.raises(MessageError, match=why):
            decode(bad)
    assert parse_address("udp:4000").port == 4000
    assert str(parse_address("udp:127.0.0.2:4000")) == "udp:127.0.0.2:4000"
    assert parse_address("unix:/tmp/x.sock").kind == "unix"
    for bad in ("udp:", "udp:0", "tcp:4000", "udp:x:y"):
        with pytest.raises(InputError):
            parse_address(bad)


@pytest.mark.parametrize("kind", ["udp", "unix"])
def test_socket_source_polls_without_blocking(tmp_path, kind):
    where = f"unix:{tmp_path / 'ref.sock'}" if kind == "unix" else f"udp:{_free_port()}"
    address = parse_address(where)
    src = SocketSource(address)
    try:
        assert src.poll() == []  # nothing there: returns at once
        family = socket.AF_UNIX if kind == "unix" else socket.AF_INET
        target = address.host if kind == "unix" else (address.host, address.port)
        with socket.socket(family, socket.SOCK_DGRAM) as tx:
            tx.sendto(encode(TwistUpdate(0.1, 0.2)), target)
            tx.sendto(b"garbage", target)
            tx.sendto(encode(StopUpdate()), target)
        got = []
        for _ in range(100):  # loopback delivery is immediate; bounded anyway
            got += src.poll()
            if len(got) == 2:
                break
        assert got == [TwistUpdate(0.1, 0.2), StopUpdate()]
        assert src.received == 3 and src.malformed == 1 and "JSON" in src.last_error
    finally:
        src.close()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# --- whole lockstep runs ------------------------------------------------------------------
def _live_run(tmp_path, script, duration_s, start=(0.0, 0.0, 0.0), **reference):
    cfg = dataclasses.replace(Config(), reference=LiveReference(**reference))
    spec = RunSpec("live", None, duration_s, start, True, reference="scripted")
    traj = live_trajectory(cfg, start)
    feed = LiveFeed(ScriptedSource(script), traj)
    run = run_in_process(cfg, spec, tmp_path, trajectory=traj, feed=feed)
    return run.result, run.summary, traj


def test_lockstep_sil_follows_a_switched_stream_and_ends_at_rest(tmp_path):
    """Path A from rest, path B from t = 3 s, then silence (path_timeout_s = 4 s): the
    platform tracks both, is brought to rest on B, and `replay --check` recomputes the
    run exactly from frames.log + references.jsonl."""
    script = [(0.0, straight()), (3.0, arc(1.5, 0.0, radius=10.0, rate=0.05))]
    result, summary, traj = _live_run(tmp_path, script, 11.0, path_timeout_s=4.0)
    assert result.state.name == "STOPPED", result.message
    ref = summary["reference"]
    assert (ref["paths"], ref["timeouts"], ref["rejected"]) == (2, 1, 0)
    final = traj.current()
    assert final.v == 0.0 and final.omega == 0.0  # the reference is at rest
    assert _final_speeds(tmp_path) < 0.01  # and so is the platform
    # the paper law's lag after the start from rest, and its lateral slip on the arc
    # (README: known limitations): 4.9 cm at rest, measured
    assert summary["final_position_error_m"] < 0.06
    assert summary["max_position_error_m"] < 0.12
    # the updates of the run, recorded at the cycles they took effect
    assert [u for _, u in read_updates(tmp_path / "references.jsonl")] == [s[1] for s in script]
    cfg, spec = load_run_info(tmp_path / "run.json")
    res = check(tmp_path / "frames.log", cfg, spec)
    assert res.cycles > 5000 and res.exact, (res.cycles, res.max_diff_Nm)


def test_lockstep_sil_follows_teleop_and_stops_after_the_cmd_timeout(tmp_path):
    """Twists at 20 Hz for 4 s, then none: Samson's law tracks the integrated reference,
    which comes to rest after the 0.5 s timeout; the platform stops with it."""
    script = [(k * 0.05, TwistUpdate(0.5, 0.1)) for k in range(80)]
    result, summary, traj = _live_run(tmp_path, script, 9.0)
    assert result.state.name == "STOPPED", result.message
    assert summary["reference"]["timeouts"] == 1
    assert summary["reference"]["twists"] == 80
    assert traj.current().v < 1e-3
    assert _final_speeds(tmp_path) < 0.01
    # the paper law drifts sideways in the turn (lateral slip, 19 cm measured), and
    # Samson's law cannot remove a lateral error at rest: bounded, not small
    assert summary["max_position_error_m"] < 0.25


def _final_speeds(out) -> float:
    """|v| and |ω| of the platform (m/s, rad/s) in the last logged cycle."""
    import csv

    with (out / "timeseries.csv").open() as fh:
        last = list(csv.DictReader(fh))[-1]
    r = Config().platform.r
    return max(abs(float(last["eta1_rad_s"]) * r), abs(float(last["eta2_rad_s"]) * r))


# --- the CLI ------------------------------------------------------------------------------
def _wait_line(proc: subprocess.Popen, prefix: str) -> str:
    for line in proc.stdout:  # bounded by the process' own --duration
        if line.startswith(prefix):
            return line
    raise AssertionError(f"no line {prefix!r}; stderr: {proc.stderr.read()}")


def test_sil_with_a_reference_follows_send_path(tmp_path):
    csv = tmp_path / "path.csv"
    csv.write_text("t,x,y\n" + "".join(f"{t},{0.4 * t},0\n" for t in range(11)))
    port = _free_port()
    out = tmp_path / "run"
    # lockstep: the path arrives at some simulated time, and the run is as fast as it can be
    args = ["sil", "--bus", "virtual", "--lockstep", "--reference", f"udp:{port}"]
    args += ["--duration", "20"]
    with ssmp_process([*args, "--out", str(out)], ssmp_env()) as proc:
        assert "listening on udp:127.0.0.1:" in _wait_line(proc, "reference:")
        sent = subprocess.run(
            ssmp_argv("send-path", str(csv), "--to", f"udp:{port}"),
            env=ssmp_env(), capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert sent.returncode == 0, sent.stderr
        assert "11 waypoints" in sent.stdout
        rest, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, rest + err
    assert "1 paths" in rest
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reference"]["paths"] == 1
    assert summary["reference"]["timeouts"] == 1
    x_final = summary.get("final_position_error_m")
    assert x_final is not None and x_final < 0.05


def test_teleop_stdin_reaches_the_controller(tmp_path):
    port = _free_port()
    src = SocketSource(parse_address(f"udp:{port}"))
    try:
        sent = subprocess.run(
            ssmp_argv("teleop", "--to", f"udp:{port}", "--stdin", "--rate", "50"),
            input="0.3 0.1 0.2\n# comment\n0 0\n", env=ssmp_env(),
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert sent.returncode == 0, sent.stderr
        got = src.poll()
        assert got[0] == TwistUpdate(0.3, 0.1) and got[-1] == TwistUpdate(0.0, 0.0)
        assert 5 <= len(got) <= 14  # 0.2 s at 50 Hz, then the last line once
        bad = subprocess.run(
            ssmp_argv("teleop", "--to", f"udp:{port}", "--stdin"),
            input="fast\n", env=ssmp_env(), capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert bad.returncode == 2 and "stdin line 1" in bad.stderr
    finally:
        src.close()


def test_bad_reference_and_path_files_are_one_line_errors(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y\n" + "".join(f"{t},1,0\n" for t in range(5)))
    for argv, why in (
        (["send-path", str(bad), "--to", "udp:9"], "stops"),
        (["send-path", str(tmp_path / "none.csv"), "--to", "udp:9"], "cannot read"),
        (["sil", "--bus", "virtual", "--reference", "tcp:1", "--out", str(tmp_path)], "udp:PORT"),
        (
            [
                "sil",
                "--bus",
                "virtual",
                "--reference",
                "udp:9",
                "--time-scaling",
                "--torque-limit",
                "50",
                "--out",
                str(tmp_path),
            ],
            "time-scaled",
        ),
    ):
        r = subprocess.run(ssmp_argv(*argv), env=ssmp_env(), capture_output=True, text=True)
        assert r.returncode == 2 and why in r.stderr and len(r.stderr.splitlines()) == 1, r


# --- anchored to the robot, as --trajectory runs are (`--anchor robot`) ------------------
ROBOT = (1.0, -0.8, 0.5)  # where the robot stands, not where the stream starts


def _in_world(pose, x, y, phi):
    """A stream-frame pose moved by the transform of the stream's start (0, 0, 0) to `pose`."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return (pose[0] + c * x - s * y, pose[1] + s * x + c * y, phi + pose[2])


def test_an_anchored_stream_is_moved_by_its_first_pose_to_the_robots():
    """The transform is fixed when anchored: updates later (which change the live
    trajectory at t = 0 too) are moved by the same rigid motion."""
    from ssmp_ctrl.core.trajectory import anchored

    traj = LiveTrajectory((0.0, 0.0, 0.0))
    moved = anchored(traj, ROBOT)
    d = moved.at(0.0)
    assert (d.x, d.y, d.phi) == pytest.approx(ROBOT)
    traj.apply(straight(), 1.0)
    for t in (0.0, 1.0, 2.0, 6.0):
        s, w = traj.at(t), moved.at(t)
        assert (w.x, w.y, w.phi) == pytest.approx(_in_world(ROBOT, s.x, s.y, s.phi), abs=1e-12)
        assert (w.v, w.omega, w.v_dot, w.omega_dot) == (s.v, s.omega, s.v_dot, s.omega_dot)
    assert traj.at(0.0) != traj.at(6.0)  # the path (blended from t = 1) moved the stream


@pytest.mark.slow
def test_lockstep_run_with_a_reference_starts_from_the_robot_and_follows_the_moved_path(
    tmp_path,
):
    """As `ssmp run --reference` (no start pose of its own, --anchor robot): the plant
    stands at ROBOT; the stream's straight path along its x axis from its origin is
    followed from the robot along the robot's heading, and replay recomputes it exactly."""
    cfg = dataclasses.replace(Config(), reference=LiveReference(path_timeout_s=30.0))
    spec = RunSpec("live", None, 8.0, None, True, anchor="robot", reference="scripted")
    traj = live_trajectory(cfg, (0.0, 0.0, 0.0))
    feed = LiveFeed(ScriptedSource([(0.5, straight(speed=0.3))]), traj)
    run = run_in_process(cfg, spec, tmp_path, trajectory=traj, feed=feed, plant_pose=ROBOT)
    result, summary = run.result, run.summary
    assert result.state.name == "STOPPED", result.message
    assert summary["start_pose"] == pytest.approx(list(ROBOT), abs=1e-3)
    assert summary["anchor"] == "robot" and summary["reference"]["paths"] == 1
    import csv

    with (tmp_path / "timeseries.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    first, last = rows[0], rows[-1]
    desired0 = [float(first[k]) for k in ("x_d_m", "y_d_m", "phi_d_rad")]
    assert desired0 == pytest.approx(list(ROBOT), abs=1e-3)  # no jump at the start
    s = traj.at(float(last["t_s"]))  # the stream's own frame
    expected = _in_world(summary["start_pose"], s.x, s.y, s.phi)
    got = [float(last[k]) for k in ("x_d_m", "y_d_m", "phi_d_rad")]
    assert got == pytest.approx(list(expected), abs=1e-9)
    assert s.x > 1.5  # it went somewhere: along the robot's heading, not the world's x
    along = math.hypot(got[0] - ROBOT[0], got[1] - ROBOT[1])
    assert math.atan2(got[1] - ROBOT[1], got[0] - ROBOT[0]) == pytest.approx(ROBOT[2], abs=1e-3)
    assert along == pytest.approx(s.x, abs=1e-3)
    assert summary["max_position_error_m"] < 0.1  # from zero error, tracked
    cfg2, spec2 = load_run_info(tmp_path / "run.json")
    assert spec2.initial_pose is None and spec2.anchor == "robot"
    res = check(tmp_path / "frames.log", cfg2, spec2)
    assert res.exact, (res.cycles, res.max_diff_Nm)


@pytest.mark.parametrize(("robot", "initial"), [(True, None), (False, (0.0, 0.0, 0.0))])
def test_run_with_a_reference_starts_from_the_robot_and_sil_from_the_origin(robot, initial):
    """`ssmp run --reference` asserts no start pose (it is the robot's; the stream, at
    rest at its origin, is anchored there); `ssmp sil` puts its plant at the origin."""
    import argparse
    import contextlib

    from ssmp_ctrl.cli.controller import live_setup, spec_of

    args = argparse.Namespace(
        reference=f"udp:{_free_port()}", initial=None, trajectory="circle",
        trajectory_file=None, duration=5.0, anchor="robot" if robot else "world",
    )  # fmt: skip
    with contextlib.ExitStack() as stack:
        traj, _ = live_setup(args, Config(), stack, robot)
        spec = spec_of(args, traj, False, robot)
    assert spec.initial_pose == initial and spec.reference == args.reference
    d = traj.at(0.0)
    assert (d.x, d.y, d.phi, d.v) == (0.0, 0.0, 0.0, 0.0)

"""The SIL plant: the drive model, and the node over `virtual` (thread) and UDP (process).

The node is checked against a direct `Plant.advance` computation with the torque lag
written out here from its definition; a tiny master speaks the protocol through
`SsmpProtocol` directly. Every wait is bounded; nothing asserts wall-clock speed.
"""

from __future__ import annotations

import dataclasses
import gc
import itertools
import math
import socket
import threading
import time
import uuid
from collections.abc import Iterator

import can
import pytest

from hil_sim.motor import Motor, MotorParams, encoder_count
from hil_sim.node import (
    EXIT_CONTROLLER_STOPPED,
    EXIT_IDLE,
    EXIT_START_TIMEOUT,
    EXIT_STOP_EVENT,
    PlantNode,
    PlantThread,
    spawn_plant,
    start_plant_thread,
)
from ssmp_ctrl.params import Config, Sil
from ssmp_ctrl.protocol.frames import (
    ControllerState,
    DriveFault,
    DriveState,
    LocPose,
    LocVelocity,
    SsmpProtocol,
    WheelFeedback,
)
from ssmp_ctrl.runtime.bus import UDP_GROUP
from ssmp_ctrl.sim.plant import Plant, PlantState

pytestmark = pytest.mark.slow  # the SIL plant over buses and across processes

TWO_PI = 2 * math.pi
WAIT_S = 3.0  # bound of every wait for a frame or a thread


# --- the drive model ------------------------------------------------------------------------
def test_lag_step_response_is_the_exponential_and_its_mean_the_exact_impulse() -> None:
    T, dt, u = 0.003, 0.002, 10.0
    m = Motor(MotorParams(torque_limit_Nm=100.0, torque_lag_s=T))
    m.command(u, True)
    impulse = 0.0
    for k in range(1, 21):
        impulse += m.step(dt) * dt
        t = k * dt
        assert m.torque_Nm == pytest.approx(u * (1 - math.exp(-t / T)), rel=1e-12)
        # ∫₀ᵗ u(1 − e^(−s/T)) ds = u(t − T(1 − e^(−t/T)))
        assert impulse == pytest.approx(u * (t - T * (1 - math.exp(-t / T))), rel=1e-12)


def test_no_lag_applies_the_command_at_once() -> None:
    m = Motor(MotorParams(torque_lag_s=0.0))
    m.command(-7.5, True)
    assert m.step(0.002) == -7.5
    assert m.torque_Nm == -7.5


def test_torque_is_limited() -> None:
    m = Motor(MotorParams(torque_limit_Nm=20.0, torque_lag_s=0.0))
    m.command(500.0, True)
    assert m.step(0.002) == 20.0
    m.command(-500.0, True)
    assert m.step(0.002) == -20.0
    m.command(math.nan, True)
    assert m.step(0.002) == 0.0


def test_enable_disable() -> None:
    T, dt = 0.001, 0.002
    m = Motor(MotorParams(torque_lag_s=T))
    assert m.state == DriveState.DISABLED
    m.command(5.0, False)
    assert m.state == DriveState.DISABLED
    assert m.step(dt) == 0.0
    m.command(5.0, True)
    assert m.state == DriveState.ENABLED
    for _ in range(50):
        m.step(dt)
    assert m.torque_Nm == pytest.approx(5.0, rel=1e-12)
    m.command(5.0, False)  # power stage off: the torque decays to zero
    assert m.state == DriveState.DISABLED
    m.step(dt)
    assert m.torque_Nm == pytest.approx(5.0 * math.exp(-dt / T), rel=1e-12)
    for _ in range(50):
        m.step(dt)
    assert abs(m.torque_Nm) < 1e-15
    m0 = Motor(MotorParams(torque_lag_s=0.0))
    m0.command(5.0, True)
    m0.step(dt)
    m0.command(0.0, False)
    assert m0.step(dt) == 0.0


def test_fault_ignores_commands_until_cleared() -> None:
    m = Motor(MotorParams(torque_lag_s=0.0))
    m.command(5.0, True)
    m.step(0.002)
    m.set_fault(DriveFault.OVERTEMP)
    assert (m.state, m.fault) == (DriveState.FAULT, DriveFault.OVERTEMP)
    m.command(5.0, True)
    assert m.state == DriveState.FAULT
    assert m.step(0.002) == 0.0
    m.clear_fault()
    assert (m.state, m.fault) == (DriveState.DISABLED, DriveFault.NONE)
    m.command(5.0, True)
    assert m.state == DriveState.ENABLED


def test_params_from_config() -> None:
    cfg = Config(sil=Sil(motor_torque_limit_Nm=40.0, torque_lag_s=0.002))
    assert MotorParams.from_config(cfg) == MotorParams(40.0, 0.002, 4096, 0.05)


@pytest.mark.parametrize(
    ("angle_counts", "count"),
    [
        (0.0, 0),
        (1 - 1e-9, 0),
        (1 + 1e-9, 1),
        (4095.5, 4095),
        (-1e-9, 16383),  # floor, not truncation
        (-1.5, 16382),
        (16383.5, 16383),
        (16384.0 + 3.5, 3),  # 4 revolutions of 4096 counts wrap to 0 (14-bit EncoderCount)
        (-16384.0 - 0.5, 16383),
    ],
)
def test_encoder_quantisation_and_wrap(angle_counts: float, count: int) -> None:
    assert encoder_count(angle_counts * TWO_PI / 4096, 4096, 16384) == count


def test_encoder_other_resolution() -> None:
    assert encoder_count(TWO_PI * 0.5004, 1000, 16384) == 500
    assert encoder_count(3 * TWO_PI + 1e-6, 1000, 16384) == 3000


# --- a tiny master and the reference computation -------------------------------------------
@dataclasses.dataclass
class Reply:
    feedback: list[WheelFeedback]
    pose: LocPose
    velocity: LocVelocity


class Master:
    """Sends torque commands and SYNC, collects the plant's answer to each SYNC."""

    def __init__(self, bus: can.BusABC, cfg: Config):
        self.bus = bus
        self.protocol = SsmpProtocol(cfg.frames, cfg.drives.node_ids)
        self.counter = 0
        self.cycle = 0

    def torques(self, tau: tuple[float, float, float, float], enable: bool = True) -> None:
        for w in range(4):
            self.bus.send(self.protocol.encode_torque(w, tau[w], enable, self.counter))
        self.counter = (self.counter + 1) & 0xF

    def wait_boot(self) -> list[WheelFeedback]:
        """Feedback of all four drives before the first SYNC, then drain the queue."""
        seen: dict[int, WheelFeedback] = {}
        deadline = _now() + WAIT_S
        while len(seen) < 4 and _now() < deadline:
            frame = self._recv(deadline)
            if isinstance(frame, WheelFeedback):
                seen[frame.wheel] = frame
        assert len(seen) == 4, "no boot feedback from the plant"
        while self.bus.recv(0.0) is not None:
            pass
        return [seen[w] for w in range(4)]

    def sync(self) -> Reply:
        """SYNC with the next cycle; the 4 + 2 frames with Counter = (cycle + 1) & 0xF."""
        expected = (self.cycle + 1) & 0xF
        self.bus.send(self.protocol.encode_sync(self.cycle))
        self.cycle = (self.cycle + 1) & 0xFFFF
        fb: dict[int, WheelFeedback] = {}
        pose: LocPose | None = None
        vel: LocVelocity | None = None
        deadline = _now() + WAIT_S
        while (len(fb) < 4 or pose is None or vel is None) and _now() < deadline:
            frame = self._recv(deadline)
            if getattr(frame, "counter", None) != expected:
                continue
            if isinstance(frame, WheelFeedback):
                fb[frame.wheel] = frame
            elif isinstance(frame, LocPose):
                pose = frame
            elif isinstance(frame, LocVelocity):
                vel = frame
        assert len(fb) == 4 and pose is not None and vel is not None, "no reply to SYNC"
        return Reply([fb[w] for w in range(4)], pose, vel)

    def heartbeat(self, state: ControllerState) -> None:
        self.bus.send(self.protocol.encode_heartbeat(int(state), 0))

    def _recv(self, deadline: float) -> object:
        msg = self.bus.recv(max(0.0, min(0.05, deadline - _now())))
        return None if msg is None else self.protocol.decode(msg)


def _now() -> float:
    return time.monotonic()


class Reference:
    """The plant computed directly: first-order lag per wheel, `Plant.advance`."""

    def __init__(self, cfg: Config, pose: tuple[float, float, float] = (0.0, 0.0, 0.0)):
        self.cfg = cfg
        self.plant = Plant(cfg.platform, cfg.plant.friction, cfg.plant.max_step_s)
        self.dt = 1.0 / cfg.controller.rate_hz
        self.state = PlantState(*pose)
        self.tau = [0.0] * 4  # lag state, N·m

    def step(self, target: tuple[float, float, float, float]) -> None:
        T, dt = self.cfg.sil.torque_lag_s, self.dt
        held = []
        for w in range(4):
            u, t0 = target[w], self.tau[w]
            if T == 0:
                held.append(u)
                self.tau[w] = u
            else:  # mean of u + (t0 − u)e^(−t/T) over the period, and its end value
                held.append(u + (t0 - u) * T / dt * (1 - math.exp(-dt / T)))
                self.tau[w] = u + (t0 - u) * math.exp(-dt / T)
        self.state = self.plant.advance(self.state, held[0] + held[1], held[2] + held[3], dt)

    def check(self, reply: Reply) -> None:
        s, p = self.state, self.cfg.platform
        cpr = self.cfg.drives.encoder_counts_per_rev
        angles, speeds = s.wheel_angles(), s.wheel_speeds(p.b)
        for w, fb in enumerate(reply.feedback):  # EncoderCount has 14 bits
            assert fb.encoder_count == math.floor(angles[w] / (TWO_PI / cpr)) % 16384
            assert fb.speed_rad_s == pytest.approx(speeds[w], abs=0.0006)
            assert fb.torque_Nm == pytest.approx(self.tau[w], abs=0.006)
            assert (fb.drive_state, fb.fault_code) == (DriveState.ENABLED, DriveFault.NONE)
        phi = math.remainder(s.phi, TWO_PI)
        assert reply.pose.x_m == pytest.approx(s.x, abs=0.0006)
        assert reply.pose.y_m == pytest.approx(s.y, abs=0.0006)
        assert reply.pose.phi_rad == pytest.approx(phi, abs=0.00006)
        assert reply.velocity.v_mps == pytest.approx(p.r * s.eta[0], abs=0.0006)
        assert reply.velocity.omega_rad_s == pytest.approx(p.r * s.eta[1], abs=0.00006)
        assert reply.velocity.v_lat_mps == pytest.approx(p.r * s.eta[2], abs=0.0006)


def _decoded(protocol: SsmpProtocol, tau: tuple[float, ...]) -> tuple[float, float, float, float]:
    """The torques as the plant decodes them (0.01 N·m resolution)."""
    frames = [protocol.decode(protocol.encode_torque(w, t, True, 0)) for w, t in enumerate(tau)]
    out = [f.torque_Nm for f in frames]  # type: ignore[union-attr]
    return (out[0], out[1], out[2], out[3])


TAU = (8.0, 8.0, 11.37, 11.37)  # a left turn


def drive(master: Master, ref: Reference, n: int, tau: tuple[float, ...] = TAU) -> None:
    """Enable, then n cycles of constant torques; every reply checked against `ref`."""
    target = _decoded(master.protocol, tau)
    for _ in range(n):
        master.torques(tau)  # type: ignore[arg-type]
        reply = master.sync()
        ref.step(target)
        ref.check(reply)


# --- the node over `virtual`, in a thread --------------------------------------------------
@pytest.fixture
def channel() -> str:
    return f"ssmp-test-{uuid.uuid4().hex}"


@pytest.fixture
def master_bus(channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="virtual", channel=channel)
    yield bus
    bus.shutdown()


@pytest.fixture
def plant_bus(channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="virtual", channel=channel)
    yield bus
    bus.shutdown()


@pytest.fixture
def running(plant_bus: can.BusABC) -> Iterator[list[PlantThread]]:
    """Threads started by a test, always stopped after it."""
    threads: list[PlantThread] = []
    yield threads
    for t in threads:
        t.stop(WAIT_S)
        assert not t.is_alive()


def _start(running: list[PlantThread], bus: can.BusABC, cfg: Config, **kw: object) -> PlantThread:
    pose = kw.pop("initial_pose", (0.0, 0.0, 0.0))
    lockstep = kw.pop("lockstep", True)
    kw.setdefault("idle_timeout_s", None)  # a slow machine must not end a test early
    t = start_plant_thread(cfg, bus, pose, lockstep, **kw)  # type: ignore[arg-type]
    running.append(t)
    return t


def test_lockstep_matches_direct_plant_computation(
    master_bus: can.BusABC, plant_bus: can.BusABC, running: list[PlantThread]
) -> None:
    cfg = Config()  # default lag 1 ms, 500 Hz
    pose = (1.0, -2.0, 4.0)  # φ beyond π: LocPose reports it wrapped
    t = _start(running, plant_bus, cfg, initial_pose=pose, idle_timeout_s=None)
    m = Master(master_bus, cfg)
    boot = m.wait_boot()
    assert all(fb.drive_state == DriveState.DISABLED and fb.counter == 0 for fb in boot)
    ref = Reference(cfg, pose)
    drive(m, ref, 150)
    assert ref.state.x != pose[0] and ref.state.phi > pose[2]  # it moved, turning left
    assert -math.pi < m.sync().pose.phi_rad < 0  # (one more step with the same torques)
    stats = t.stop(WAIT_S)
    assert stats is not None
    assert stats.exit_reason == EXIT_STOP_EVENT
    assert (stats.steps, stats.syncs, stats.torque_cmds, stats.rejected) == (151, 151, 600, 0)
    assert stats.sim_time_s == pytest.approx(151 / cfg.controller.rate_hz)


def test_lockstep_without_lag_and_with_a_torque_limit(
    master_bus: can.BusABC, plant_bus: can.BusABC, running: list[PlantThread]
) -> None:
    cfg = Config(sil=Sil(torque_lag_s=0.0, motor_torque_limit_Nm=9.0))
    _start(running, plant_bus, cfg)
    m = Master(master_bus, cfg)
    m.wait_boot()
    ref = Reference(cfg)
    target = (9.0, 9.0, -9.0, 5.0)  # commanded (30, 30, −30, 5): limited to ±9
    for _ in range(20):
        m.torques((30.0, 30.0, -30.0, 5.0))
        reply = m.sync()
        ref.step(target)
        ref.tau = list(target)
        ref.check(reply)


def test_malformed_and_unknown_frames_are_counted_and_change_nothing(
    master_bus: can.BusABC, plant_bus: can.BusABC, running: list[PlantThread]
) -> None:
    cfg = Config()
    t = _start(running, plant_bus, cfg)
    m = Master(master_bus, cfg)
    m.wait_boot()
    ref = Reference(cfg)
    drive(m, ref, 10)
    good = m.protocol.encode_torque(0, 100.0, True, 3)
    tid = good.arbitration_id
    bad_sum = can.Message(arbitration_id=tid, data=bytearray(good.data), is_extended_id=False)
    bad_sum.data[3] ^= 0x5A
    short = can.Message(arbitration_id=tid, data=good.data[:3], is_extended_id=False)
    long = can.Message(arbitration_id=tid, data=bytes(good.data) + b"\0", is_extended_id=False)
    bad_sync = can.Message(arbitration_id=cfg.frames.sync, data=b"\x01", is_extended_id=False)
    foreign = can.Message(arbitration_id=0x123, data=good.data, is_extended_id=False)
    extended = can.Message(arbitration_id=tid, data=good.data, is_extended_id=True)
    for msg in (bad_sum, short, long, bad_sync, foreign, extended):
        for _ in range(2):
            master_bus.send(msg)
    drive(m, ref, 10)  # as if those frames never came
    stats = t.stop(WAIT_S)
    assert stats is not None
    assert stats.rejected == 8
    assert stats.ignored == 4
    assert (stats.steps, stats.torque_cmds) == (20, 80)


def test_idle_timeout_after_the_first_sync(
    master_bus: can.BusABC, plant_bus: can.BusABC, running: list[PlantThread]
) -> None:
    cfg = Config()
    t = _start(running, plant_bus, cfg, idle_timeout_s=0.2)
    m = Master(master_bus, cfg)
    m.wait_boot()
    m.torques((1.0, 1.0, 1.0, 1.0))
    m.sync()
    stats = t.join(WAIT_S)
    assert not t.is_alive()
    assert stats is not None and stats.exit_reason == EXIT_IDLE and stats.steps == 1


def test_start_timeout_and_stop_event(plant_bus: can.BusABC, running: list[PlantThread]) -> None:
    t = _start(running, plant_bus, Config(), start_timeout_s=0.15)
    stats = t.join(WAIT_S)
    assert stats is not None and stats.exit_reason == EXIT_START_TIMEOUT and stats.steps == 0
    assert stats.frames_out >= 4  # the boot feedback
    own = can.Bus(interface="virtual", channel=f"ssmp-test-{uuid.uuid4().hex}")
    t2 = _start(running, own, Config(), lockstep=False, shutdown_bus=True)
    stats2 = t2.stop(WAIT_S)
    assert stats2 is not None and stats2.exit_reason == EXIT_STOP_EVENT
    assert own._is_shutdown


def test_exits_after_controller_stopped_and_drives_disabled(
    master_bus: can.BusABC, plant_bus: can.BusABC, running: list[PlantThread]
) -> None:
    cfg = Config()
    t = _start(running, plant_bus, cfg, idle_timeout_s=None, grace_s=0.05)
    m = Master(master_bus, cfg)
    m.wait_boot()
    drive(m, Reference(cfg), 5)
    m.heartbeat(ControllerState.STOPPED)
    m.torques(TAU)  # drives still enabled: the plant keeps serving
    reply = m.sync()
    assert all(fb.drive_state == DriveState.ENABLED for fb in reply.feedback)
    assert t.is_alive()
    m.torques((0.0, 0.0, 0.0, 0.0), enable=False)
    reply = m.sync()
    assert all(fb.drive_state == DriveState.DISABLED for fb in reply.feedback)
    stats = t.join(WAIT_S)
    assert stats is not None and stats.exit_reason == EXIT_CONTROLLER_STOPPED
    assert stats.steps == 7


def test_fault_injection_and_estop(
    master_bus: can.BusABC, plant_bus: can.BusABC, running: list[PlantThread]
) -> None:
    cfg = Config(sil=Sil(torque_lag_s=0.0))
    t = _start(running, plant_bus, cfg)
    m = Master(master_bus, cfg)
    m.wait_boot()
    drive(m, Reference(cfg), 3)
    t.node.inject_fault(2, DriveFault.OVERCURRENT)
    m.torques(TAU)
    fb = m.sync().feedback
    assert (fb[2].drive_state, fb[2].fault_code, fb[2].torque_Nm) == (
        DriveState.FAULT,
        DriveFault.OVERCURRENT,
        0.0,
    )
    assert fb[0].drive_state == DriveState.ENABLED
    t.node.clear_fault(2)
    master_bus.send(m.protocol.encode_estop(True, 0))
    m.torques(TAU)  # ignored while the E-stop is active
    fb = m.sync().feedback
    assert all(f.drive_state == DriveState.DISABLED and f.torque_Nm == 0.0 for f in fb)
    master_bus.send(m.protocol.encode_estop(False, 1))
    m.torques(TAU)
    assert all(f.drive_state == DriveState.ENABLED for f in m.sync().feedback)


def test_realtime_mode_rolls_counters_and_stops_on_heartbeat(
    master_bus: can.BusABC, plant_bus: can.BusABC, running: list[PlantThread]
) -> None:
    cfg = Config(sil=Sil(feedback_rate_hz=200.0, localization_rate_hz=100.0))
    t = _start(running, plant_bus, cfg, lockstep=False, idle_timeout_s=None, grace_s=0.05)
    m = Master(master_bus, cfg)
    counters: list[int] = []
    loc: list[tuple[str, int]] = []
    enabled = False
    deadline = _now() + WAIT_S
    while _now() < deadline and (len(counters) < 40 or not enabled):
        m.torques((2.0, 2.0, 2.0, 2.0))
        frame = m._recv(deadline)
        if isinstance(frame, WheelFeedback) and frame.wheel == 0:
            counters.append(frame.counter)
            enabled = frame.drive_state == DriveState.ENABLED
        elif isinstance(frame, LocPose | LocVelocity):
            loc.append((type(frame).__name__, frame.counter))
    assert enabled and len(counters) >= 40
    assert all((b - a) & 0xF == 1 for a, b in itertools.pairwise(counters))
    pairs = [loc[i : i + 2] for i in range(0, len(loc) - 1, 2) if loc[i][0] == "LocPose"]
    assert pairs and all(p[0][1] == p[1][1] for p in pairs)
    m.heartbeat(ControllerState.FAULT)
    m.torques((0.0, 0.0, 0.0, 0.0), enable=False)
    stats = t.join(WAIT_S)
    assert stats is not None and stats.exit_reason == EXIT_CONTROLLER_STOPPED
    assert stats.steps > 0 and stats.state.eta[0] > 0  # it drove forward


# --- across processes over UDP multicast ---------------------------------------------------
def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


def test_lockstep_across_processes_over_udp_multicast() -> None:
    cfg = Config()
    port = _free_udp_port()  # a port of its own: no cross-talk with other runs
    bus_kwargs: dict[str, object] = {
        "interface": "udp_multicast",
        "channel": UDP_GROUP,
        "port": port,
    }
    proc = spawn_plant(
        cfg,
        bus_kwargs,
        (0.5, -0.5, 0.2),
        True,
        start_timeout_s=15.0,
        idle_timeout_s=15.0,
        grace_s=0.05,
    )
    bus = can.Bus(**bus_kwargs)  # type: ignore[arg-type]
    try:
        assert proc.wait_ready(15.0), proc.join(1.0) or proc.error
        m = Master(bus, cfg)
        m.wait_boot()
        ref = Reference(cfg, (0.5, -0.5, 0.2))
        drive(m, ref, 100)
        m.heartbeat(ControllerState.STOPPED)
        m.torques((0.0, 0.0, 0.0, 0.0), enable=False)
        m.sync()
        stats = proc.join(WAIT_S)
        assert proc.error is None
        assert stats is not None and stats.exit_reason == EXIT_CONTROLLER_STOPPED
        assert (stats.steps, stats.rejected) == (101, 0)
        ref.step((0.0, 0.0, 0.0, 0.0))
        got, want = dataclasses.astuple(stats.state), dataclasses.astuple(ref.state)
        assert got[:5] == pytest.approx(want[:5], rel=1e-9, abs=1e-12)
        assert got[5] == pytest.approx(want[5], rel=1e-9, abs=1e-12)
    finally:
        proc.stop(WAIT_S)
        bus.shutdown()
    assert not proc.is_alive()


def test_a_plant_in_a_process_of_its_own_keeps_the_gc_discipline(plant_bus: can.BusABC) -> None:
    """`run(own_process=True)` in real time (the CLI's and `spawn_plant`'s plant): automatic
    collection off while it serves, no full collection, the pauses in its statistics, and
    automatic collection back on afterwards; a plant thread beside a controller leaves the
    collector to the loop (no statistics)."""
    node = PlantNode(plant_bus, Config(), lockstep=False)
    stop, seen = threading.Event(), []

    def watch() -> None:  # what the collector does while the node serves
        give_up = time.monotonic() + WAIT_S
        while node.stats.steps < 50 and time.monotonic() < give_up:
            time.sleep(0.01)
        seen.append(gc.isenabled())
        stop.set()

    threading.Thread(target=watch, daemon=True).start()
    assert gc.isenabled()
    stats = node.run(stop, idle_timeout_s=None, own_process=True)
    assert seen == [False] and gc.isenabled()
    assert stats.exit_reason == EXIT_STOP_EVENT and stats.steps > 0
    assert stats.gc is not None and stats.gc["gen2_collections"] == 0
    assert "gc pauses" in stats.summary()
    other = PlantNode(plant_bus, Config(), lockstep=False)
    stop2 = threading.Event()
    threading.Timer(0.1, stop2.set).start()
    assert other.run(stop2, idle_timeout_s=None).gc is None

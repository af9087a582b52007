"""Helpers of the bus-level tests (test_dbc, test_loop, test_sil, test_replay).

* in-process runs: controller and plant on a `virtual` channel of their own;
* `ssmp` subprocesses on `--bus udp` (udp_multicast over loopback), each test on a
  port of its own (``--port N``; the default 43113 is left to people); every
  subprocess is in a session of its own and killed with it;
* frame-log reading and the shutdown assertion (the last four torque frames disable);
* `FakeDrives`: a bus peer that answers like four drives in a given state.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import can

from hil_sim.node import PlantNode, PlantThread
from ssmp_ctrl.core.trajectory import make_trajectory, offset_start
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import (
    DriveFault,
    DriveState,
    Frame,
    FrameError,
    Heartbeat,
    LocPose,
    LocVelocity,
    SsmpProtocol,
    Sync,
    TorqueCommand,
    WheelFeedback,
)
from ssmp_ctrl.runtime.bus import UDP_GROUP
from ssmp_ctrl.runtime.loop import LoopResult
from ssmp_ctrl.runtime.session import RunSpec, run_controller

DEFAULT_POSE = offset_start(make_trajectory("circle"))  # (0.5, -0.5, 0.2) from the circle
WAIT_S = 30.0  # bound of every wait for a subprocess (start-up imports included)


# --- buses ---------------------------------------------------------------------------------
def virtual_channel() -> str:
    """A `virtual` channel no other test shares."""
    return f"test-{uuid.uuid4().hex[:12]}"


def free_udp_port() -> int:
    """A UDP port nothing on this machine is bound to right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


def udp_args(port: int) -> list[str]:
    """`ssmp` bus options: `--bus udp` on a port of the test's own."""
    return ["--bus", "udp", "--port", str(port)]


def ssmp_env() -> dict[str, str]:
    """The environment of an `ssmp` subprocess: python-can's own config cannot interfere."""
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    for key in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        env.pop(key, None)
    return env


def udp_bus(port: int) -> can.BusABC:
    return can.Bus(interface="udp_multicast", channel=UDP_GROUP, port=port)


# --- ssmp subprocesses ---------------------------------------------------------------------
def ssmp_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "ssmp_ctrl.cli", *args]


@contextlib.contextmanager
def ssmp_process(args: Sequence[str], env: dict[str, str]) -> Iterator[subprocess.Popen]:
    """`ssmp ARGS` in a new session; on exit whatever is left of it (plant child
    included) is killed by its process-group ID."""
    proc = subprocess.Popen(
        ssmp_argv(*args),
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=WAIT_S)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # a plant child that outlived its parent


def run_ssmp(
    args: Sequence[str], env: dict[str, str], timeout_s: float = 120.0
) -> subprocess.CompletedProcess:
    """Run `ssmp ARGS` to its end (killed with its session after `timeout_s`)."""
    with ssmp_process(args, env) as proc:
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, err = proc.communicate()
            raise AssertionError(f"ssmp {' '.join(args)} hung; stderr: {err}") from None
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover - a reused ID of another user
        return False
    return True


# --- in-process runs -----------------------------------------------------------------------
def spec_for(
    duration_s: float,
    lockstep: bool = True,
    initial_pose: tuple[float, float, float] = DEFAULT_POSE,
    trajectory: str = "circle",
) -> RunSpec:
    return RunSpec(trajectory, None, duration_s, initial_pose, lockstep)


@dataclass
class InProcessRun:
    result: LoopResult
    summary: dict
    out: Path
    log: Path
    plant: PlantThread | None


def run_in_process(
    cfg: Config,
    spec: RunSpec,
    out: Path,
    *,
    node_cls: type[PlantNode] | None = PlantNode,
    channel: str | None = None,
    log_path: Path | None = None,
    peer=None,
    trajectory=None,
    feed=None,
    plant_pose: tuple[float, float, float] | None = None,
) -> InProcessRun:
    """`run_controller` against a plant thread (or none) on a fresh virtual channel.

    `peer(channel)` may return a context manager started before the controller (e.g.
    `FakeDrives`); `node_cls=None` runs without a plant. `trajectory` (default: the
    spec's by name), `feed` (a live reference) and `plant_pose` (where the robot stands;
    default the spec's initial pose) are passed on."""
    channel = channel or virtual_channel()
    bus = can.Bus(interface="virtual", channel=channel)
    plant_bus = can.Bus(interface="virtual", channel=channel)
    plant = None
    traj = trajectory if trajectory is not None else make_trajectory(spec.trajectory)
    try:
        with contextlib.ExitStack() as stack:
            if peer is not None:
                stack.enter_context(peer(channel))
            if node_cls is not None:
                pose = plant_pose if plant_pose is not None else spec.initial_pose
                node = node_cls(plant_bus, cfg, pose, spec.lockstep)
                plant = PlantThread(node, idle_timeout_s=None)
                node.plant_thread = plant  # type: ignore[attr-defined]  # for HookedNode
                plant.start()
                stack.callback(plant.stop, 5.0)
            result, summary = run_controller(
                cfg, bus, traj, spec, out, log_path=log_path, feed=feed
            )
    finally:
        bus.shutdown()
        plant_bus.shutdown()
    return InProcessRun(result, summary, out, log_path or out / "frames.log", plant)


@contextlib.contextmanager
def lockstep_master(cfg: Config, decode) -> Iterator:
    """A master on a fresh `virtual` channel with the lockstep SIL plant (a thread) on
    it, for tests that play the controller frame by frame. Yields `(master, sync)`:
    `sync(frame, done)` sends the SYNC `frame` and returns the frames `decode`d from
    what comes back until `done(frames)` (3 s for each, else an assertion)."""
    channel = virtual_channel()
    master = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    node = PlantNode(can.Bus(interface="virtual", channel=channel), cfg, lockstep=True)
    plant = PlantThread(node, shutdown_bus=True, idle_timeout_s=None).start()

    def sync(frame: can.Message, done) -> list:
        master.send(frame)
        got: list = []
        while not done(got):
            msg = master.recv(3.0)
            assert msg is not None, "no answer to SYNC"
            got.append(decode(msg))
        return got

    try:
        yield master, sync
    finally:
        plant.stop(3.0)
        master.shutdown()


class HookedNode(PlantNode):
    """The SIL plant, calling `on_step(node)` after each physics step (in its thread);
    `node.plant_thread` is its `PlantThread` (set by `run_in_process`)."""

    plant_thread: PlantThread

    def on_step(self) -> None:
        pass

    def step(self) -> None:
        super().step()
        self.on_step()


def hooked_node(on_step) -> type[PlantNode]:
    """A `HookedNode` class whose hook is `on_step(node)`."""
    return type("Hooked", (HookedNode,), {"on_step": lambda self: on_step(self)})


# --- logs ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Logged:
    msg: can.Message
    frame: Frame | None  # decoded, None for foreign IDs
    error: str | None = None  # FrameError of one of our IDs


def read_frames(path: Path, protocol: SsmpProtocol | None = None) -> list[Logged]:
    """Every frame of a log (python-can's LogReader, format by suffix), decoded."""
    protocol = protocol or SsmpProtocol()
    rows = []
    for msg in can.LogReader(str(path)):
        try:
            rows.append(Logged(msg, protocol.decode(msg)))
        except FrameError as exc:
            rows.append(Logged(msg, None, str(exc)))
    return rows


def tx_frames(rows: list[Logged], kind: type) -> list:
    return [r.frame for r in rows if not r.msg.is_rx and isinstance(r.frame, kind)]


def assert_ends_disabled(path: Path, protocol: SsmpProtocol | None = None) -> list[Logged]:
    """The last four torque frames of the log: one per wheel, Enable = 0, Torque = 0;
    and the last heartbeat comes after the last enabled torque frame."""
    rows = read_frames(path, protocol)
    torques = tx_frames(rows, TorqueCommand)
    assert len(torques) >= 4, f"{path}: {len(torques)} torque frames"
    last = torques[-4:]
    assert sorted(f.wheel for f in last) == [0, 1, 2, 3], last
    assert all(not f.enable and f.torque_Nm == 0.0 for f in last), last
    # every torque frame after the final heartbeat disables too
    idx = max(i for i, r in enumerate(rows) if not r.msg.is_rx and isinstance(r.frame, Heartbeat))
    after = [r.frame for r in rows[idx:] if isinstance(r.frame, TorqueCommand)]
    assert after and all(not f.enable and f.torque_Nm == 0.0 for f in after)
    return rows


def heartbeats(rows: list[Logged]) -> list[Heartbeat]:
    return tx_frames(rows, Heartbeat)


def read_summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


# --- a fake bus peer -----------------------------------------------------------------------
class FakeDrives:
    """Four drives (and a pose source) that never change state: `states[w]` is what
    wheel w reports (None = it never answers).

    lockstep: answer each SYNC c with Counter (c + 1) & 0xF, like the lockstep plant;
    otherwise send every `period_s` with rolling counters. Records every torque
    command it receives (`commands[w]`)."""

    def __init__(
        self,
        channel: str,
        cfg: Config,
        states: Sequence[DriveState | None],
        lockstep: bool,
        period_s: float = 0.002,
        fault: DriveFault = DriveFault.NONE,
    ):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.protocol = SsmpProtocol(cfg.frames, cfg.drives.node_ids)
        self.states = list(states)
        self.lockstep = lockstep
        self.period_s = period_s
        self.fault = fault
        self.commands: list[list[TorqueCommand]] = [[], [], [], []]
        self.syncs = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name="fake-drives", daemon=True)
        self._counter = 0

    def _answer(self, counter: int) -> None:
        for w, state in enumerate(self.states):
            if state is None:
                continue
            fault = self.fault if state == DriveState.FAULT else DriveFault.NONE
            fb = WheelFeedback(w, 0, 0.0, 0.0, int(state), int(fault), counter & 0xF)
            self.bus.send(self.protocol.encode_feedback(fb))
        pose = LocPose(*DEFAULT_POSE, counter & 0xF)
        vel = LocVelocity(0.0, 0.0, 0.0, counter & 0xF)
        for msg in self.protocol.encode_loc(pose, vel):
            self.bus.send(msg)

    def _main(self) -> None:
        next_send = time.monotonic()
        while not self._stop.is_set():
            timeout = 0.05 if self.lockstep else max(0.0, next_send - time.monotonic())
            msg = self.bus.recv(timeout)
            if msg is not None:
                self._take(msg, answer=True)
            if not self.lockstep and time.monotonic() >= next_send:
                self._answer(self._counter)
                self._counter += 1
                next_send += self.period_s
        while (msg := self.bus.recv(0.0)) is not None:  # what was sent before the stop
            with contextlib.suppress(FrameError):
                frame = self.protocol.decode(msg)
                if isinstance(frame, TorqueCommand):
                    self.commands[frame.wheel].append(frame)

    def _take(self, msg: can.Message, answer: bool) -> None:
        try:
            frame = self.protocol.decode(msg)
        except FrameError:
            frame = None
        if isinstance(frame, TorqueCommand):
            self.commands[frame.wheel].append(frame)
        elif isinstance(frame, Sync):
            self.syncs += 1
            if self.lockstep and answer:
                self._answer(frame.cycle + 1)

    def __enter__(self) -> FakeDrives:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)
        while (msg := self.bus.recv(0.0)) is not None:  # what came after the last read:
            self._take(msg, answer=False)  # the controller's final disable frames
        self.bus.shutdown()

"""Property-based fuzzing (hypothesis) of every decoder and of the loop's frame handling.

Random frames: our IDs, foreign 11-bit and 29-bit IDs, remote and error frames, DLC
0–8 (and CAN FD lengths) with random payloads, and near-valid frames (a real encoded
frame with one byte changed, cut, extended, or with its checksum recomputed over random
bytes). Properties: no exception escapes but the documented `FrameError` of
`SsmpProtocol.decode`, and every counter adds up to the frames fed.
"""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.generic import GenericDriver
from hil_sim.faults import FaultInjector, FaultSpecError, parse_fault, parse_faults
from hil_sim.node import NodeStats, PlantNode
from ssmp_ctrl.core.trajectory import Circle, offset_start
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import (
    ControllerState,
    DriveState,
    EStop,
    FrameError,
    Heartbeat,
    LocPose,
    LocVelocity,
    SimStep,
    SsmpProtocol,
    Sync,
    TorqueCommand,
    WheelFeedback,
    checksum,
)
from ssmp_ctrl.runtime.cycle import ControlCycle
from ssmp_ctrl.runtime.framelog import FrameLog
from ssmp_ctrl.runtime.loop import MAX_DRAIN, ControlLoop, TxTap
from ssmp_ctrl.runtime.session import make_driver

pytestmark = pytest.mark.slow  # hypothesis: hundreds of examples a test

CFG = Config()
PROTOCOL = SsmpProtocol(CFG.frames, CFG.drives.node_ids)
CODECS = PROTOCOL.codecs
OUR_IDS = sorted(c.frame_id for c in CODECS)
FEEDBACK_IDS = {c.frame_id for c in PROTOCOL.feedback}
FRAME_TYPES = (TorqueCommand, WheelFeedback, LocPose, LocVelocity, Sync, SimStep, Heartbeat, EStop)
FUZZ = settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


# --- frames ----------------------------------------------------------------------------------
@st.composite
def near_valid(draw) -> can.Message:
    """One of our frames with random content and a valid checksum, then maybe damaged."""
    codec = draw(st.sampled_from(CODECS))
    data = bytearray(draw(st.binary(min_size=codec.length, max_size=codec.length)))
    if codec.checksum_byte is not None:
        data[codec.checksum_byte] = checksum(codec.frame_id, data, codec.checksum_byte)
    damage = draw(st.sampled_from(["none", "none", "byte", "cut", "extend"]))
    if damage == "byte" and data:
        data[draw(st.integers(0, len(data) - 1))] ^= draw(st.integers(1, 255))
    elif damage == "cut":
        data = data[: draw(st.integers(0, max(0, len(data) - 1)))]
    elif damage == "extend":
        data += draw(st.binary(min_size=1, max_size=max(1, 8 - len(data))))
    return can.Message(arbitration_id=codec.frame_id, data=bytes(data), is_extended_id=False)


@st.composite
def raw(draw) -> can.Message:
    """Any frame at all: standard or extended ID, data/remote/error, DLC 0–8 or FD."""
    ext = draw(st.booleans())
    ids = [st.sampled_from(OUR_IDS), st.integers(0, 0x7FF)]
    if ext:
        ids.append(st.integers(0, 0x1FFFFFFF))
    fid = draw(st.one_of(*ids))
    kind = draw(st.sampled_from(["data"] * 6 + ["remote", "error", "fd"]))
    size = 64 if kind == "fd" else 8
    data = draw(st.binary(max_size=size))
    if kind == "remote":
        return can.Message(arbitration_id=fid, is_extended_id=ext, is_remote_frame=True,
                           dlc=draw(st.integers(0, 8)), check=False)  # fmt: skip
    return can.Message(
        arbitration_id=fid, is_extended_id=ext, data=data, is_error_frame=kind == "error",
        is_fd=kind == "fd", check=False,
    )  # fmt: skip


frames = st.one_of(raw(), near_valid())
frame_lists = st.lists(frames, max_size=60)


def _is_standard_data(msg: can.Message) -> bool:
    return not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame)


# --- SsmpProtocol.decode ---------------------------------------------------------------------
@FUZZ
@given(frames)
def test_decode_returns_a_frame_or_none_or_raises_frame_error(msg: can.Message) -> None:
    ours = _is_standard_data(msg) and msg.arbitration_id in OUR_IDS
    try:
        frame = PROTOCOL.decode(msg)
    except FrameError as exc:
        assert ours, f"FrameError for a frame that is not ours: {msg}"
        assert "\n" not in str(exc)
        return
    if not ours:
        assert frame is None
        return
    assert isinstance(frame, FRAME_TYPES)
    codec = PROTOCOL.codec(msg.arbitration_id)
    assert codec is not None and len(msg.data) == codec.length
    for name in ("x_m", "y_m", "phi_rad", "speed_rad_s", "torque_Nm", "v_mps", "v_lat_mps"):
        assert math.isfinite(getattr(frame, name, 0.0))


@FUZZ
@given(near_valid())
def test_valid_frames_round_trip(msg: can.Message) -> None:
    codec = PROTOCOL.codec(msg.arbitration_id)
    assert codec is not None
    try:
        frame = PROTOCOL.decode(msg)
    except FrameError:
        return  # damaged
    assert isinstance(frame, FRAME_TYPES)


# --- GenericDriver.handle --------------------------------------------------------------------
class _NullBus:
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass


@FUZZ
@given(frame_lists)
def test_generic_driver_never_raises_and_counts_add_up(msgs: list[can.Message]) -> None:
    drv = make_driver(CFG, _NullBus(), PROTOCOL)
    assert isinstance(drv, GenericDriver)
    taken = 0
    for i, msg in enumerate(msgs):
        if drv.handle(msg, i * 0.002):
            taken += 1
            assert msg.arbitration_id in FEEDBACK_IDS
    assert drv.rejected + sum(w.frames for w in drv.wheels) == taken
    assert len(drv.rejections) == drv.rejected
    assert all(0 <= w <= 3 and "\n" not in why for w, why in drv.rejections)
    for w in drv.wheels:
        assert math.isfinite(w.speed_rad_s) and abs(w.speed_rad_s) <= 30.0
        assert math.isfinite(w.angle_rad) and math.isfinite(w.torque_Nm)


@pytest.mark.parametrize("flag", ["is_extended_id", "is_remote_frame", "is_error_frame"])
def test_generic_driver_ignores_frames_that_are_not_standard_data(flag: str) -> None:
    valid = PROTOCOL.encode_feedback(WheelFeedback(0, 10, 1.0, 0.5, 1, 0, 3))
    msg = can.Message(
        arbitration_id=valid.arbitration_id, data=valid.data, check=False, **{flag: True}
    )
    drv = make_driver(CFG, _NullBus(), PROTOCOL)
    assert drv.handle(msg, 0.0) is False
    assert drv.rejected == 0 and drv.wheels[0].frames == 0


# --- ControlCycle.read -----------------------------------------------------------------------
def _cycle() -> tuple[ControlCycle, GenericDriver]:
    drv = make_driver(CFG, _NullBus(), PROTOCOL)
    traj = Circle()
    return ControlCycle(CFG, PROTOCOL, drv, traj, offset_start(traj)), drv  # type: ignore[return-value]


@FUZZ
@given(frame_lists)
def test_control_cycle_read_never_raises_and_counts_add_up(msgs: list[can.Message]) -> None:
    cyc, drv = _cycle()
    for i, msg in enumerate(msgs):
        cyc.read(msg, i * 0.002)
    c = cyc.counts
    assert c.accepted + c.rejected + c.unknown == len(msgs)
    assert drv.rejected <= c.rejected  # the driver's rejects are counted as rejected
    foreign = sum(m.arbitration_id not in OUR_IDS for m in msgs)
    not_ours = sum(not (_is_standard_data(m) and m.arbitration_id in OUR_IDS) for m in msgs)
    assert foreign <= c.unknown <= not_ours
    cyc.update(0.1, 0.002)  # whatever was read: no exception (finiteness is the loop's check)


# --- the loop's frame handling ---------------------------------------------------------------
class _QueueBus:
    """recv() pops the frames given; send() keeps what the loop sends."""

    def __init__(self, msgs: list[can.Message]):
        self.queue = deque(msgs)
        self.sent: list[can.Message] = []

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.queue.popleft() if self.queue else None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)


@FUZZ
@given(st.lists(frames, max_size=MAX_DRAIN + 20))
def test_loop_read_and_watchdogs_never_raise_and_count_every_frame(msgs) -> None:
    enabled = [
        PROTOCOL.encode_feedback(WheelFeedback(w, 0, 0.0, 0.0, DriveState.ENABLED, 0, 1))
        for w in range(4)
    ]
    bus = _QueueBus(enabled)
    tap = TxTap(bus, None)  # type: ignore[arg-type]
    drv = make_driver(CFG, tap, PROTOCOL)
    traj = Circle()
    cyc = ControlCycle(CFG, PROTOCOL, drv, traj, offset_start(traj))
    loop = ControlLoop(CFG, bus, tap, PROTOCOL, drv, cyc, 1.0)  # type: ignore[arg-type]
    loop.begin()
    assert loop.step(paced=False) is None  # the drives report enabled: RUNNING
    assert loop.state == ControllerState.RUNNING
    bus.queue.extend(msgs)
    # one RUNNING cycle on the fuzzed frames: drain, decode, every watchdog
    stop = loop.step(paced=False)
    drained = msgs[:MAX_DRAIN]
    own = {c.frame_id for c in PROTOCOL.torque} | {PROTOCOL.sync.frame_id}
    own.add(PROTOCOL.heartbeat.frame_id)
    assert loop.stats.frames_in == 4 + sum(1 for m in drained if m.arbitration_id not in own)
    c = cyc.counts
    assert c.accepted + c.rejected + c.unknown == loop.stats.frames_in
    assert len(bus.queue) == len(msgs) - len(drained)  # a flood cannot stall the cycle
    assert stop is None or stop.message
    assert all(e.wheel in (1, 2, 3, 4) and e.kind == "discarded" for e in loop.events)


# --- the plant's frame handling --------------------------------------------------------------
NODE = PlantNode(_QueueBus([]), CFG)  # type: ignore[arg-type]


@FUZZ
@given(frame_lists)
def test_plant_node_handle_never_raises_and_counts_add_up(msgs: list[can.Message]) -> None:
    node = NODE
    node.stats = NodeStats(state=node.state)
    used = sum(node.handle(m) is not None for m in msgs)
    st_ = node.stats
    assert st_.frames_in == len(msgs)
    assert st_.rejected + st_.ignored + used == len(msgs)
    node.step()
    assert all(math.isfinite(v) for v in (node.state.x, node.state.y, node.state.phi))


# --- the frame log ---------------------------------------------------------------------------
@settings(FUZZ, max_examples=60)
@given(st.lists(st.one_of(raw(), near_valid()).filter(lambda m: not m.is_fd), max_size=30))
def test_frame_log_round_trips_every_frame(tmp_path_factory, msgs: list[can.Message]) -> None:
    path = Path(tmp_path_factory.mktemp("log")) / "frames.log"
    log = FrameLog(path)
    for i, m in enumerate(msgs):
        m.timestamp = 1000.0 + i * 1e-3
        log.rx(m)
    log.close()
    back = list(can.LogReader(str(path)))
    assert len(back) == len(msgs)
    for a, b in zip(msgs, back):
        assert a.is_error_frame == b.is_error_frame
        if a.is_error_frame:
            continue  # candump keeps the error class in the ID (CAN_ERR_FLAG), not the ID
        assert (a.arbitration_id, a.is_extended_id) == (b.arbitration_id, b.is_extended_id)
        assert a.is_remote_frame == b.is_remote_frame
        if not (a.is_remote_frame or a.is_error_frame):
            assert bytes(a.data) == bytes(b.data)


# --- the fault specs and the injector --------------------------------------------------------
SPEC_ALPHABET = st.sampled_from([
    *"abcdefghilmnoprstuvwxyz0123456789.,:@+=-x ",
    "drop", "delay", "corrupt", "flood", "w1", "fb", "loc", "all", "p=", "seed=", "0x", "@",
])  # fmt: skip


@FUZZ
@given(st.one_of(st.text(max_size=40), st.lists(SPEC_ALPHABET, max_size=12).map("".join)))
def test_parse_fault_raises_only_fault_spec_error(text: str) -> None:
    try:
        spec = parse_fault(text)
    except FaultSpecError as exc:
        assert "\n" not in str(exc).replace(repr(text), "")
        return
    assert spec.start_s >= 0 and (spec.duration_s is None or spec.duration_s > 0)


ALL_FRAME_FAULTS = parse_faults(
    [
        "corrupt:3,p=0.3@0", "dlc:p=0.2@0", "range:w2@0", "drive-fault:w3@0", "freeze:w4@0",
        "drop:0.2@0", "duplicate:0.3@0", "delay:4@0", "reorder@0", "flood:2,ext@0",
        "flood:1@0", "estop@0",
    ]
)  # fmt: skip


@settings(FUZZ, max_examples=100)
@given(st.lists(st.tuples(st.booleans(), frames), max_size=80))
def test_injector_never_raises_on_any_frame(steps) -> None:
    """Every frame fault at once on random frames, sent (plant) or received (SYNCs)."""
    bus = _QueueBus([])
    inj = FaultInjector(bus, ALL_FRAME_FAULTS, CFG, lockstep=True)  # type: ignore[arg-type]
    cycle = 0
    for is_sync, msg in steps:
        if is_sync:
            bus.queue.append(PROTOCOL.encode_sync(cycle))
            cycle += 1
            while inj.recv(0.0) is not None:
                pass
        inj.send(msg)
    inj.send(PROTOCOL.encode_sim_step(cycle))
    assert bus.sent[-1].arbitration_id == PROTOCOL.sim_step.frame_id  # never held or dropped
    assert inj.sent == len(bus.sent)

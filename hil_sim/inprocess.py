"""Lockstep SIL in one thread: the plant stepped in the controller's thread.

`LockstepBus` is a python-can bus for the controller whose other end is a lockstep
`PlantNode` in the same thread (`SyncPlant`, `attach_plant`). `send` queues a copy of
the frame for the plant; the controller's next `recv` first lets the node consume what
is queued, in order (`PlantNode.lockstep_frame`: its `handle`; a SYNC makes it `step`
and send its answer), and then reads the node's frames from a deque. So the plant runs
where the threaded plant's thread would, while the controller waits for its answer,
and the answer comes after every frame of the cycle that asked for it. No thread
hand-off, no deepcopy, no wait: the first receive after a SYNC finds the whole answer.

The node is the same as over `virtual` or udp (`handle`, `step`, `send_feedback`,
`send_localization`, the emulated drives), on a bus of its own (`PlantPort`), which a
`hil_sim.faults.FaultInjector` may wrap as ever; only the transport differs. No other
bus sees these frames (a third node on the `virtual` channel, e.g. `ssmp check`, sees
nothing). Frames from the plant to the controller are handed over by reference (the
node builds each frame afresh; python-can's periodic tasks, which resend one message
object from their own thread, are copied); the controller's are copied, since its
drivers reuse their messages.

Time goes on only for what the threaded plant does on the clock too: the boot feedback
every BOOT_FEEDBACK_PERIOD_S before the first SYNC and the emulated drives' `tick`
(ODrive heartbeats), run when the controller receives. A `recv` with a timeout and
nothing queued sleeps until a frame comes or the timeout passes, as on a real bus.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque

import can

from ssmp_ctrl.params import Config

from .node import (
    EXIT_BUS_ERROR,
    EXIT_CONTROLLER_STOPPED,
    EXIT_STOP_EVENT,
    NodeStats,
    PlantBusGoneError,
    PlantNode,
    Pose,
)

IDLE_POLL_S = 0.001  # longest sleep of a waiting `recv` (frames from periodic tasks' threads)


def _copy(msg: can.Message) -> can.Message:
    """A snapshot of a sent frame, which the plant reads later (at the controller's next
    receive): the drivers reuse their message objects, a new payload per send, and the
    stop path sends one several times before a receive. The payload as `bytes`, not
    `copy.copy(msg)`: python-can's `Message.__copy__` shares the payload's `bytearray`,
    which a sender may still change in place. Cheaper than the `deepcopy` python-can's
    `virtual` makes of every frame."""
    return can.Message(
        timestamp=msg.timestamp,
        arbitration_id=msg.arbitration_id,
        data=bytes(msg.data),
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        dlc=msg.dlc,
        is_fd=msg.is_fd,
        bitrate_switch=msg.bitrate_switch,
        error_state_indicator=msg.error_state_indicator,
    )


class LockstepBus(can.BusABC):
    """The controller's end: `send` queues for the attached plant, `recv` lets it serve
    what is queued and reads its answers. Software ID filters (python-can's) as on
    `virtual`; without a plant attached, frames sent go nowhere."""

    def __init__(self, channel: str = "lockstep", **kwargs: object):
        self.channel_id = channel
        self.channel_info = f"in-process lockstep bus {channel}"
        self.rx: deque[can.Message] = deque()  # frames for the controller
        self.tx: deque[can.Message] = deque()  # frames for the plant, not yet served
        self._serve = None  # the plant's receive of `tx` (`SyncPlant.serve`)
        self._timers = None  # the plant's clock work; returns the next time it is due
        self._owner = threading.get_ident()  # the thread the plant runs in
        super().__init__(channel, **kwargs)

    def attach(self, serve, timers) -> None:
        self._serve, self._timers = serve, timers

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError("the lockstep bus is shut down")
        if self._serve is not None:
            self.tx.append(_copy(msg))  # drivers reuse their message objects

    def put(self, msg: can.Message) -> None:
        """A frame for the controller (the plant's send)."""
        if threading.get_ident() != self._owner:
            msg = _copy(msg)  # a periodic task's: it resends this very object
        msg.timestamp = time.time()  # python-can's virtual stamps at send too
        msg.channel = self.channel_id
        self.rx.append(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.tx and self._serve is not None:
            self._serve()
        rx = self.rx
        if rx and self._filters is None:
            return rx.popleft()
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        rx = self.rx
        if not rx:
            self._wait(timeout)
        return (rx.popleft() if rx else None), False

    def _wait(self, timeout: float | None) -> None:
        """Until a frame is queued or `timeout` passed; the plant's work meanwhile (frames
        a periodic task sent from its thread, the plant's clock)."""
        rx = self.rx
        end = math.inf if timeout is None else time.monotonic() + timeout
        while True:
            serve, timers = self._serve, self._timers
            if self.tx and serve is not None:
                serve()
            now = time.monotonic()
            due = timers(now) if timers is not None else math.inf
            if rx or now >= end:
                return
            time.sleep(max(0.0, min(due - now, end - now, IDLE_POLL_S)))

    def shutdown(self) -> None:
        self._serve = self._timers = None
        super().shutdown()


class PlantPort(can.BusABC):
    """The plant's end: what the node sends goes to the controller's `LockstepBus`;
    it reads the controller's frames (the bus's `tx`), as `SyncPlant.serve` lets it."""

    def __init__(self, peer: LockstepBus, **kwargs: object):
        self.peer = peer
        self.channel_id = peer.channel_id
        self.channel_info = f"in-process lockstep bus {peer.channel_id} (plant)"
        self.inbox = peer.tx
        super().__init__(peer.channel_id, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError("the plant's end of the lockstep bus is shut down")
        self.peer.put(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        inbox = self.inbox
        if inbox and self._filters is None:
            return inbox.popleft()
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        inbox = self.inbox
        return (inbox.popleft() if inbox else None), False


class SyncPlant:
    """A lockstep `PlantNode` served by its `LockstepBus` (at the controller's receives),
    in the controller's thread; the interface of `hil_sim.node.PlantThread` that
    `ssmp sil` uses (`stop`, `join`, `is_alive`, `stats`)."""

    def __init__(self, node: PlantNode, port: PlantPort):
        if not node.lockstep:
            raise ValueError("SyncPlant: the node must run lockstep")
        self.node, self.port = node, port
        self.stats: NodeStats | None = None
        self._t0 = time.monotonic()
        self._next_boot = self._t0  # before the first SYNC: boot feedback (`boot_feedback`)
        self._synced = False
        self._next_tick = self._t0 if node.drives is not None else math.inf
        self._gone = False  # receives kept failing (bus-error faults): the plant is off
        port.peer.attach(self.serve, self.timers)
        self.timers(self._t0)  # what the thread's first iteration sends

    def serve(self) -> None:
        """The node consumes what the controller sent (and what a fault injector holds
        for it), in order; a SYNC steps the plant and queues the answer."""
        node, inbox = self.node, self.port.inbox
        if self._gone:
            inbox.clear()
            return
        try:
            while inbox:
                m = node.receive(0.0)
                if m is not None and node.lockstep_frame(m):
                    self._synced = True
        except PlantBusGoneError:
            self._gone = True
            inbox.clear()
            node.stats.exit_reason = EXIT_BUS_ERROR
        if self._next_tick != math.inf:
            self.timers(time.monotonic())

    def timers(self, now: float) -> float:
        """The plant's clock work due at `now` (boot feedback, the drives' `tick`); the
        next time any is due."""
        if self._gone:
            return math.inf
        node, due = self.node, math.inf
        if not self._synced:
            self._next_boot = due = node.boot_feedback(now, self._next_boot)
        if now >= self._next_tick:
            self._next_tick = node.drives.tick(now)  # type: ignore[union-attr]
        return min(due, self._next_tick)

    def is_alive(self) -> bool:
        return self.stats is None

    def stop(self, timeout_s: float = 2.0) -> NodeStats:
        """Serve what the controller sent last, detach from the bus and close the
        drives; the node's statistics."""
        if self.stats is None:
            node = self.node
            self.serve()
            self.port.peer.attach(None, None)
            if node.drives is not None:
                node.drives.close()
            st = node.stats
            if not self._gone:
                st.exit_reason = (
                    EXIT_CONTROLLER_STOPPED if node.controller_stopped else EXIT_STOP_EVENT
                )
            st.wall_time_s = time.monotonic() - self._t0
            st.state = node.state
            self.port.shutdown()
            self.stats = st
        return self.stats

    join = stop

    def __enter__(self) -> SyncPlant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def attach_plant(
    cfg: Config,
    bus: LockstepBus,
    initial_pose: Pose = (0.0, 0.0, 0.0),
    *,
    faults=None,
    node_cls: type[PlantNode] = PlantNode,
) -> SyncPlant:
    """A lockstep plant on the other end of `bus`, served as the controller receives;
    `faults=` (hil_sim.faults specs) wraps the plant's end in a `FaultInjector` as for the
    threaded plant. `stop()` it when the controller is done."""
    from .faults import with_faults

    port = PlantPort(bus)
    node = node_cls(with_faults(port, faults, cfg, True), cfg, initial_pose, True)
    return SyncPlant(node, port)

"""Fault injection for the SIL: break the bus on purpose, on a schedule.

A `FaultInjector` wraps a python-can bus (the plant's, or the controller's for the
``ctrl-*`` kinds) and is used in its place: it passes frames through unchanged except
while a fault is active, and then drops, delays, duplicates, reorders, corrupts or
rewrites what the plant sends, adds frames of its own (foreign IDs, SSMP_EStop) or
raises `can.CanError`. Deterministic: random choices come from a seeded RNG per fault,
and in lockstep the clock is the SYNC cycle (time = cycle · dt), never the wall.

Spec grammar (``ssmp sil --fault SPEC``, several allowed)::

    SPEC   := KIND [":" ARG ("," ARG)*] "@" START ["+" DURATION]
    ARG    := NUMBER | TARGET | WORD | KEY "=" VALUE
    TARGET := all | fb | loc | w1 | w2 | w3 | w4 | 0xID

START and DURATION are seconds (without DURATION the fault lasts to the end of the
run). Lockstep: plant time, i.e. the answer to SYNC c has time (c + 1) · dt, which is
the controller's cycle c + 1 that reads it; both are rounded to whole cycles.
Real-time: wall time since the plant saw the controller's first SYNC (controller
side: since its first send). TARGET says which of the plant's frames a frame fault
touches: ``all`` (default) = every feedback and localization frame, ``fb`` = the four
SSMP_Feedback, ``loc`` = SSMP_LocPose + SSMP_LocVelocity, ``wN`` = wheel N's feedback,
``0xID`` = one CAN ID. SSMP_SimStep (the lockstep bookkeeping) is never touched.
Keys: ``p=`` probability per frame, ``seed=`` of the fault's RNG, ``id=`` (flood).
See `KINDS` for each kind's number, words and default; `parse_fault` raises
`FaultSpecError` (a `ConfigError`: the CLI prints one line and exits 2).

NaN/inf cannot be injected on the bus: every SSMP signal is an integer, so a frame
carries no NaN; the controller's NaN check is exercised in-process instead. The wheel
targets and the rewriting kinds (range, drive-fault) know the generic drives' frames
(dbc/ssmp.dbc) and, with drives.driver = odrive, the axes' (hil_sim.odrive_axis: a
wheel's Heartbeat, Get_Encoder_Estimates and Get_Torques; ``silent``: everything the
axis sends; ``range`` rewrites Vel_Estimate, ``drive-fault`` the Heartbeat's error and
state), with cia402 the drives' (hil_sim.cia402_drive: a wheel's TPDO1 + TPDO2;
``silent``: everything the drive sends; ``range`` rewrites the velocity actual 0x606C,
``drive-fault`` the statusword, without a code); for other drive protocols target their
frames by ``0xID``.
"""

from __future__ import annotations

import heapq
import math
import random
import re
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import can

from ssmp_ctrl.params import Config, ConfigError
from ssmp_ctrl.protocol.frames import DriveFault, DriveState, protocol_for

PLANT, CONTROLLER = "plant", "controller"
TARGETS = ("all", "fb", "loc", "w1", "w2", "w3", "w4")
ESTOP_PERIOD_S = 0.01  # real-time: SSMP_EStop repeated this often while active
MAX_FAULT_S = 86_400.0  # START and DURATION: within a day (a run is at most an hour)
REORDER_HOLD_S = 0.005  # real-time: a frame held for reordering is sent after this at most


class FaultSpecError(ConfigError):
    """A fault spec that cannot be parsed; the message is one line."""


@dataclass(frozen=True)
class Kind:
    """What a fault kind accepts: its number, targets, words and keys."""

    side: str  # PLANT or CONTROLLER
    summary: str  # what it does, for docs/faults.md
    number: str | None = None  # meaning of the bare number; None: takes none
    default: float | None = None  # the number's default (None with `number`: required)
    low: float = 0.0  # number > low (or >= low when `integer`)
    high: float = math.inf  # number <= high
    integer: bool = False
    targets: str = "any"  # "any", "wheel" (wN required), "none"
    words: tuple[str, ...] = ()
    keys: tuple[str, ...] = ()


_FAULT_NAMES = tuple(f.name.lower() for f in DriveFault if f != DriveFault.NONE)

KINDS: dict[str, Kind] = {
    "drop": Kind(
        PLANT, "drop target frames with probability FRACTION", "fraction", 1.0, 0.0, 1.0,
        keys=("seed",),
    ),
    "delay": Kind(PLANT, "hold target frames back for MS milliseconds", "ms", None, 0.0),
    "duplicate": Kind(
        PLANT, "send target frames twice (with probability FRACTION)", "fraction", 1.0, 0.0,
        1.0, keys=("seed",),
    ),
    "reorder": Kind(
        PLANT, "send each target frame after the next frame (not past SSMP_SimStep)"
    ),
    "corrupt": Kind(
        PLANT, "flip BITS random payload bits of target frames", "bits", 1, 1, 64, True,
        keys=("p", "seed"),
    ),
    "dlc": Kind(
        PLANT, "cut or zero-pad target frames to DLC (default: one byte short)", "dlc", None,
        0, 8, True, keys=("p",),
    ),
    "flood": Kind(
        PLANT, "COUNT frames of foreign IDs after each plant frame (ext: 29-bit IDs equal "
        "to ours)", "count", 10, 1, 10_000, True, "none", ("ext",), ("id", "seed"),
    ),
    "freeze": Kind(PLANT, "resend the last target frame seen before the fault (stale counter)"),
    "range": Kind(
        PLANT, "WheelSpeed of the wheel set to RAD_S (default the DBC maximum 32.767)",
        "rad/s", 32.767, -math.inf, targets="wheel",
    ),
    "drive-fault": Kind(
        PLANT, "feedback of the wheel says DriveState FAULT with FaultCode CODE", "code", 3,
        1, max(DriveFault), True, "wheel", _FAULT_NAMES,
    ),
    "silent": Kind(PLANT, "every frame of the wheel's drive dropped", targets="wheel"),
    "loc-lost": Kind(PLANT, "SSMP_LocPose and SSMP_LocVelocity dropped", targets="none"),
    "bus-error": Kind(
        PLANT, "the plant's bus raises CanError on send (target frames) or recv, with "
        "probability FRACTION", "fraction", 1.0, 0.0, 1.0, words=("send", "recv", "both"),
        keys=("seed",),
    ),
    "estop": Kind(PLANT, "SSMP_EStop(active) sent on the bus each cycle", targets="none"),
    "ctrl-send-error": Kind(
        CONTROLLER, "the controller's bus raises CanError on COUNT sends in a row (in a "
        "window: every send)", "count", 2, 1, 1_000_000, True, "none",
    ),
    "ctrl-recv-error": Kind(
        CONTROLLER, "the controller's bus raises CanError on COUNT receives in a row",
        "count", 1, 1, 1_000_000, True, "none",
    ),
}  # fmt: skip


@dataclass(frozen=True)
class FaultSpec:
    """One parsed ``--fault``; `text` is the spec as written."""

    text: str
    kind: str
    start_s: float
    duration_s: float | None  # None: to the end of the run
    value: float | None = None  # the kind's number
    target: str = "all"
    word: str | None = None  # bus-error: send/recv/both; flood: ext; drive-fault: a name
    p: float = 1.0
    seed: int = 0
    frame_id: int | None = None  # flood id=

    @property
    def side(self) -> str:
        return KINDS[self.kind].side

    def active(self, t: float) -> bool:
        if t < self.start_s:
            return False
        return self.duration_s is None or t < self.start_s + self.duration_s


_SPEC = re.compile(r"^\s*([a-z][a-z-]*)(?::([^@]*))?@([^+]+)(?:\+(.+))?\s*$")


def parse_fault(text: str) -> FaultSpec:
    """`KIND[:ARGS]@START[+DURATION]` → `FaultSpec`, or `FaultSpecError` (one line)."""

    def fail(why: str) -> FaultSpecError:
        return FaultSpecError(f"--fault {text!r}: {why}")

    if not isinstance(text, str):
        raise FaultSpecError(f"--fault {text!r}: not a string")
    m = _SPEC.match(text.lower())
    if m is None:
        raise fail("expected KIND[:ARGS]@START[+DURATION], e.g. drop:0.01@0.5+2")
    name, args, start, duration = m.groups()
    kind = KINDS.get(name)
    if kind is None:
        raise fail(f"unknown kind {name!r} (kinds: {', '.join(KINDS)})")
    start_s = _seconds(start, "START", fail)
    duration_s = None if duration is None else _seconds(duration, "DURATION", fail)
    if duration_s is not None and duration_s <= 0:
        raise fail(f"DURATION must be > 0 s (got {duration.strip()})")
    fields: dict = {}
    for arg in [] if args is None else [a.strip() for a in args.split(",")]:
        if not arg:
            raise fail("empty argument")
        if "=" in arg:
            key, _, val = (s.strip() for s in arg.partition("="))
            attr = "frame_id" if key == "id" else key
            if key not in kind.keys or attr in fields:
                allowed = ", ".join(kind.keys) or "none"
                raise fail(f"key {key!r} not allowed or repeated (keys of {name}: {allowed})")
            fields[attr] = _key_value(key, val, fail)
        elif arg in TARGETS or re.fullmatch(r"0x[0-9a-f]{1,3}", arg):
            if kind.targets == "none" or "target" in fields:
                raise fail(f"target {arg!r} not allowed or repeated for {name}")
            if kind.targets == "wheel" and not arg.startswith("w"):
                raise fail(f"{name} needs a wheel target w1..w4 (got {arg!r})")
            if arg.startswith("0x") and int(arg, 16) > 0x7FF:
                raise fail(f"CAN ID {arg} is not an 11-bit ID")
            fields["target"] = arg
        elif arg in kind.words:
            if "word" in fields:
                raise fail(f"more than one of {', '.join(kind.words)}")
            fields["word"] = arg
            if arg in _FAULT_NAMES:
                fields["value"] = float(DriveFault[arg.upper()])
        else:
            if kind.number is None or "value" in fields:
                raise fail(f"unexpected argument {arg!r} for {name}")
            fields["value"] = _number(arg, kind, fail)
    if kind.targets == "wheel" and "target" not in fields:
        raise fail(f"{name} needs a wheel target w1..w4, e.g. {name}:w2@0.5")
    if kind.number is not None and "value" not in fields:
        if kind.default is None and name != "dlc":
            raise fail(f"{name} needs {kind.number.upper()}, e.g. {name}:50@0.5")
        fields["value"] = kind.default
    spec = FaultSpec(text, name, start_s, duration_s, **fields)
    if name == "bus-error" and spec.word == "recv" and "target" in fields:
        raise fail("bus-error recv takes no target (a receive error is not of one frame)")
    return spec


def parse_faults(texts: Iterable[str] | None) -> tuple[FaultSpec, ...]:
    """Every ``--fault`` of the command line (None: none)."""
    return tuple(parse_fault(t) for t in texts or ())


def _seconds(text: str, what: str, fail: Callable[[str], FaultSpecError]) -> float:
    try:
        v = float(text)
    except ValueError:
        raise fail(f"{what} must be seconds (got {text.strip()!r})") from None
    if not (math.isfinite(v) and 0 <= v <= MAX_FAULT_S):
        raise fail(f"{what} must be seconds, 0 to {MAX_FAULT_S:g} (got {text.strip()})")
    return v


def _number(text: str, kind: Kind, fail: Callable[[str], FaultSpecError]) -> float:
    try:
        v = float(text)
    except ValueError:
        raise fail(f"expected {kind.number.upper()} (a number), got {text!r}") from None  # type: ignore[union-attr]
    finite = math.isfinite(v)
    above = finite and (v == int(v) and v >= kind.low if kind.integer else v > kind.low)
    ok = finite and v <= kind.high and above
    if not ok:
        low = f">= {kind.low:g}" if kind.integer else f"> {kind.low:g}"
        high = "" if math.isinf(kind.high) else f" and <= {kind.high:g}"
        whole = "a whole number " if kind.integer else ""
        raise fail(f"{kind.number.upper()} must be {whole}{low}{high} (got {text})")  # type: ignore[union-attr]
    return v


def _key_value(key: str, text: str, fail: Callable[[str], FaultSpecError]) -> float | int:
    try:
        if key == "p":
            v = float(text)
            if not 0 < v <= 1:
                raise ValueError
            return v
        v = int(text, 0)
        if key == "id" and not 0 <= v <= 0x1FFFFFFF:
            raise ValueError
        if key == "seed" and v < 0:
            raise ValueError
    except ValueError:
        want = {"p": "a probability in (0, 1]", "id": "a CAN ID", "seed": "an integer >= 0"}
        raise fail(f"{key}= must be {want[key]} (got {text!r})") from None
    return v


# --- injection --------------------------------------------------------------------------------
@dataclass
class FaultRecord:
    """What one fault did: frames (or calls) it touched, and when it first touched one."""

    spec: FaultSpec
    hits: int = 0
    first_cycle: int | None = None  # lockstep: the controller cycle that reads the frame
    first_s: float | None = None  # the injector's time of the first hit


@dataclass
class _Active:
    """A fault with its state: RNG, frozen frames, remaining errors."""

    spec: FaultSpec
    record: FaultRecord
    rng: random.Random
    ids: frozenset[int] = frozenset()  # target IDs
    frozen: dict[int, can.Message] = field(default_factory=dict)
    left: int = 0  # ctrl-*-error: failures still to raise
    on: bool = False

    def draw(self, p: float | None) -> bool:
        """True with probability p (always for p >= 1, without using the RNG)."""
        return p is None or p >= 1 or self.rng.random() < p


class FaultInjector:
    """A python-can bus with faults: use it in place of `bus` (the plant's, or the
    controller's for the ``ctrl-*`` kinds); `records` says what each fault did.

    Frame faults act on what the plant sends; ``bus-error recv`` on what it receives.
    Calls not intercepted (fileno, state, filters…) go to the wrapped bus."""

    def __init__(
        self,
        bus: can.BusABC,
        faults: Sequence[FaultSpec | str],
        cfg: Config,
        lockstep: bool,
        side: str = PLANT,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.bus = bus
        self.cfg = cfg
        self.lockstep = lockstep
        self.side = side
        self.clock = clock
        self.protocol = protocol_for(cfg)
        self.dt_s = 1.0 / cfg.controller.rate_hz
        p = self.protocol
        self._fb_ids = [c.frame_id for c in p.feedback]
        # wheel → the feedback frame(s) carrying it (packed, fd: its drive's, both wheels)
        self._wheel_ids = self._silent_ids = [
            frozenset(c.frame_id for c in (*p.feedback, *p.status) if w in c.wheels)
            for w in range(4)
        ]
        drive_ids: frozenset[int] = frozenset()  # IDs of the drives' protocol, not foreign
        if cfg.drives.driver == "odrive":  # the axes' own frames (hil_sim.odrive_axis)
            from .odrive_axis import fault_frame_ids

            self._wheel_ids, self._silent_ids = fault_frame_ids(cfg)
            drive_ids = frozenset(n << 5 | c for n in cfg.drives.node_ids for c in range(32))
        elif cfg.drives.driver == "cia402":  # the drives' own frames (hil_sim.cia402_drive)
            from .cia402_drive import fault_frame_ids as cia402_frame_ids

            self._wheel_ids, self._silent_ids, drive_ids = cia402_frame_ids(cfg)
        self._loc_ids = {p.loc_pose.frame_id, p.loc_velocity.frame_id}
        self._sync_id, self._sim_step_id = p.sync.frame_id, p.sim_step.frame_id
        self._own = frozenset(c.frame_id for c in p.codecs) | drive_ids
        specs = [parse_fault(f) if isinstance(f, str) else f for f in faults]
        self.records = [FaultRecord(s) for s in specs if s.side == side]
        self._faults = [
            _Active(r.spec, r, random.Random(r.spec.seed), self._target_ids(r.spec))
            for r in self.records
        ]
        for f in self._faults:
            f.left = int(f.spec.value or 0)
        self._cycle: int | None = None  # lockstep: unwrapped SYNC cycle of the current step
        self._t0: float | None = None  # real-time: the first SYNC (plant) / first send
        self._held: list[tuple[float, int, can.Message]] = []  # delay: (due, seq, msg)
        self._seq = 0
        self._reorder: can.Message | None = None
        self._reorder_since = 0.0
        self._local_rx: list[can.Message] = []  # frames for the plant itself (SSMP_EStop)
        self._estop_counter = 0
        self._estop_due = -math.inf
        self._estop_cycle: int | None = None
        self._foreign = [i for i in range(0x800) if i not in self._own]
        self.sent = 0  # frames passed to the wrapped bus

    # --- time ---------------------------------------------------------------------------------
    def now(self) -> float | None:
        """The injector's time (s), None before it started (before the first SYNC)."""
        if self.lockstep:
            if self._cycle is None:
                return None if self.side == PLANT else 0.0
            return (self._cycle + 1) * self.dt_s
        return None if self._t0 is None else self.clock() - self._t0

    def _time_cycle(self) -> int | None:
        """Lockstep: the controller cycle that reads what is sent now."""
        if not self.lockstep:
            return None
        return 0 if self._cycle is None else self._cycle + 1

    def _update(self) -> float | None:
        """Switch the faults on and off for the current time; the time."""
        t = self.now()
        for f in self._faults:
            s = f.spec
            if t is None:
                f.on = False
            elif self.lockstep:  # whole cycles: START and DURATION rounded
                k = self._time_cycle() or 0
                k0 = round(s.start_s / self.dt_s)
                f.on = k >= k0 and (
                    s.duration_s is None or k < k0 + round(s.duration_s / self.dt_s)
                )
            else:
                f.on = s.active(t)
        return t

    def _hit(self, f: _Active, t: float | None) -> None:
        r = f.record
        r.hits += 1
        if r.first_s is None:
            r.first_s = t
            r.first_cycle = self._time_cycle()

    def _target_ids(self, s: FaultSpec) -> frozenset[int]:
        fb, loc = set().union(*self._wheel_ids), self._loc_ids
        if s.kind == "silent":
            return self._silent_ids[int(s.target[1]) - 1]
        if s.kind == "loc-lost":
            return frozenset(loc)
        tgt = s.target
        if tgt == "all":
            return frozenset(fb | loc)
        if tgt == "fb":
            return frozenset(fb)
        if tgt == "loc":
            return frozenset(loc)
        if tgt.startswith("w"):
            return self._wheel_ids[int(tgt[1]) - 1]
        return frozenset({int(tgt, 16)})

    # --- the bus API ------------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.side == CONTROLLER:
            self._send_controller(msg, timeout)
            return
        t = self._update()
        self._release(t, timeout)
        self._estop(t, timeout)
        if self._is(msg, self._sim_step_id):
            self._flush_reorder(timeout)
            self._raw_send(msg, timeout)
            return
        for m in self._frame_faults(msg, t):
            self._timing(m, t, timeout)
        self._flood(t, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.side == CONTROLLER:
            return self._recv_controller(timeout)
        if self._local_rx:
            return self._local_rx.pop(0)
        t = self._update()
        for f in self._faults:
            s = f.spec
            if f.on and s.kind == "bus-error" and s.word in ("recv", "both") and f.draw(s.value):
                self._hit(f, t)
                raise can.CanOperationError("injected receive error (hil_sim.faults)")
        if not self.lockstep and timeout is not None:
            if self._held:
                timeout = max(0.0, min(timeout, self._held[0][0] - self.clock()))
            if self._reorder is not None:
                timeout = max(
                    0.0, min(timeout, self._reorder_since + REORDER_HOLD_S - self.clock())
                )
        msg = self.bus.recv(timeout)
        if msg is not None and self._is(msg, self._sync_id):
            self._on_sync(msg)
        t = self._update()
        self._release(t, None)
        self._estop(t, None)
        if self._local_rx and msg is None:
            return self._local_rx.pop(0)
        return msg

    def shutdown(self) -> None:
        self.bus.shutdown()

    def __getattr__(self, name: str):
        if name == "bus":  # not set yet (e.g. while unpickling)
            raise AttributeError(name)
        return getattr(self.bus, name)

    def __enter__(self) -> FaultInjector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    def _is(self, msg: can.Message, frame_id: int) -> bool:
        """`msg` is the SSMP frame `frame_id` (SSMP_Sync/SimStep share ODrive node 1's
        IDs 0x020/0x021: told apart by DLC)."""
        codec = self.protocol.codec(frame_id)
        length = codec.length if codec is not None else len(msg.data)
        return (
            msg.arbitration_id == frame_id
            and not msg.is_extended_id
            and not msg.is_remote_frame
            and len(msg.data) == length
        )

    # --- plant side -------------------------------------------------------------------------------
    def _on_sync(self, msg: can.Message) -> None:
        if len(msg.data) < 2:
            return
        c = int.from_bytes(bytes(msg.data[:2]), "little")
        if self._cycle is None:
            self._cycle = c
        else:
            self._cycle += (c - self._cycle) & 0xFFFF
        if self._t0 is None:
            self._t0 = self.clock()

    def _frame_faults(self, msg: can.Message, t: float | None) -> list[can.Message]:
        """Content faults, then losses, then duplicates: the frames to send."""
        fid = msg.arbitration_id
        frames = [msg]
        for f in self._faults:
            s = f.spec
            if s.kind == "freeze" and fid in f.ids and not msg.is_extended_id:
                if not f.on or fid not in f.frozen:
                    f.frozen[fid] = _copy(msg)
                else:
                    self._hit(f, t)
                    frames = [_copy(f.frozen[fid])]
        for f in self._faults:
            if not f.on or fid not in f.ids or msg.is_extended_id:
                continue
            s, m = f.spec, frames[0]
            if s.kind in ("range", "drive-fault"):
                rewritten = self._rewrite(m, s)
                if rewritten is not None:
                    self._hit(f, t)
                    frames = [rewritten]
            elif s.kind == "corrupt" and f.draw(s.p):
                data = bytearray(m.data)
                if data:
                    nbits = len(data) * 8
                    for bit in f.rng.sample(range(nbits), min(int(s.value or 1), nbits)):
                        data[bit // 8] ^= 1 << (bit % 8)
                    self._hit(f, t)
                    frames = [_with_data(m, data)]
            elif s.kind == "dlc" and f.draw(s.p):
                n = len(m.data) - 1 if s.value is None else int(s.value)
                n = max(0, n)
                data = bytearray(m.data[:n]) + bytearray(max(0, n - len(m.data)))
                self._hit(f, t)
                frames = [_with_data(m, data)]
        for f in self._faults:
            if not f.on or fid not in f.ids or msg.is_extended_id:
                continue
            s = f.spec
            if s.kind in ("silent", "loc-lost") or (s.kind == "drop" and f.draw(s.value)):
                self._hit(f, t)
                return []
            if s.kind == "bus-error" and s.word in (None, "send", "both") and f.draw(s.value):
                self._hit(f, t)
                raise can.CanOperationError("injected send error (hil_sim.faults)")
        for f in self._faults:
            s = f.spec
            dup = f.on and fid in f.ids and s.kind == "duplicate" and not msg.is_extended_id
            if dup and f.draw(s.value):
                self._hit(f, t)
                frames = [*frames, _copy(frames[0])]
        return frames

    def _rewrite(self, msg: can.Message, s: FaultSpec) -> can.Message | None:
        if self.cfg.drives.driver == "odrive":
            from .odrive_axis import rewrite_for_fault

            value = s.value if s.value is not None else float(DriveFault.INTERNAL)
            return rewrite_for_fault(msg, s.kind, value, self.cfg)
        if self.cfg.drives.driver == "cia402":
            from .cia402_drive import rewrite_for_fault as cia402_rewrite

            return cia402_rewrite(msg, s.kind, float(s.value or 0.0), self.cfg)
        codec = self.protocol.codec(msg.arbitration_id)
        if codec is None or codec not in self.protocol.feedback or len(msg.data) != codec.length:
            return None
        values = codec.message.decode(bytes(msg.data), decode_choices=False)
        # every wheel of the frame (packed, fd: both wheels of the drive's frame; packed
        # fast frames carry no FaultCode: the state alone)
        for name in list(values):
            if s.kind == "range" and name.startswith("WheelSpeed"):
                values[name] = s.value
            elif s.kind != "range" and name.startswith("DriveState"):
                values[name] = int(DriveState.FAULT)
            elif s.kind != "range" and name.startswith("FaultCode"):
                values[name] = int(s.value or DriveFault.INTERNAL)
        return codec.encode(values)  # type: ignore[arg-type]

    def _timing(self, msg: can.Message, t: float | None, timeout: float | None) -> None:
        """delay, then reorder, then onto the bus."""
        fid = msg.arbitration_id
        for f in self._faults:
            if f.on and fid in f.ids and f.spec.kind == "delay" and not msg.is_extended_id:
                self._hit(f, t)
                delay_s = float(f.spec.value) / 1e3  # type: ignore[arg-type]
                if self.lockstep:
                    due = float((self._time_cycle() or 0) + max(1, round(delay_s / self.dt_s)))
                else:
                    due = self.clock() + delay_s
                heapq.heappush(self._held, (due, self._seq, msg))
                self._seq += 1
                return
        self._reordered(msg, t, timeout)

    def _reordered(self, msg: can.Message, t: float | None, timeout: float | None) -> None:
        fid = msg.arbitration_id
        hold = any(
            f.on and fid in f.ids and f.spec.kind == "reorder" and not msg.is_extended_id
            for f in self._faults
        )
        held = self._reorder
        if held is not None:
            self._reorder = None
            self._raw_send(msg, timeout)
            self._raw_send(held, timeout)
        elif hold:
            for f in self._faults:
                if f.on and f.spec.kind == "reorder" and fid in f.ids:
                    self._hit(f, t)
            self._reorder = msg
            self._reorder_since = self.clock()
        else:
            self._raw_send(msg, timeout)

    def _flush_reorder(self, timeout: float | None) -> None:
        if self._reorder is not None:
            held, self._reorder = self._reorder, None
            self._raw_send(held, timeout)

    def _release(self, t: float | None, timeout: float | None) -> None:
        """Send the delayed frames that are due, and a reorder hold that waited too long."""
        if self._held:
            now = float(self._time_cycle() or 0) if self.lockstep else self.clock()
            while self._held and self._held[0][0] <= now:
                self._reordered(heapq.heappop(self._held)[2], t, timeout)
        if (
            not self.lockstep
            and self._reorder is not None
            and self.clock() - self._reorder_since >= REORDER_HOLD_S
        ):
            self._flush_reorder(timeout)

    def _estop(self, t: float | None, timeout: float | None) -> None:
        for f in self._faults:
            if not (f.on and f.spec.kind == "estop"):
                continue
            if self.lockstep:
                k = self._time_cycle()
                if k == self._estop_cycle:
                    return
                self._estop_cycle = k
            else:
                now = self.clock()
                if now < self._estop_due:
                    return
                self._estop_due = now + ESTOP_PERIOD_S
            msg = self.protocol.encode_estop(True, self._estop_counter)
            self._estop_counter = (self._estop_counter + 1) & 0xF
            self._hit(f, t)
            self._raw_send(msg, timeout)
            self._local_rx.append(_copy(msg))  # the drives are receivers of SSMP_EStop too
            return

    def _flood(self, t: float | None, timeout: float | None) -> None:
        for f in self._faults:
            if not (f.on and f.spec.kind == "flood"):
                continue
            s, rng = f.spec, f.rng
            own = sorted(self._own)
            for _ in range(int(s.value or 1)):
                ext = s.word == "ext"
                if s.frame_id is not None:
                    fid = s.frame_id
                    ext = ext or fid > 0x7FF
                elif ext:
                    fid = rng.choice(own)
                else:
                    fid = rng.choice(self._foreign)
                data = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 8)))
                self._hit(f, t)
                self._raw_send(
                    can.Message(arbitration_id=fid, data=data, is_extended_id=ext), timeout
                )

    def _raw_send(self, msg: can.Message, timeout: float | None) -> None:
        self.bus.send(msg, timeout)
        self.sent += 1

    # --- controller side --------------------------------------------------------------------------
    def _ctrl_time(self) -> float | None:
        if self._t0 is None:
            self._t0 = self.clock()
        self._update()
        return self.now()

    def _send_controller(self, msg: can.Message, timeout: float | None) -> None:
        t = self._ctrl_time()
        try:
            for f in self._faults:
                if f.on and f.spec.kind == "ctrl-send-error" and (f.left > 0 or f.spec.duration_s):
                    f.left -= 1
                    self._hit(f, t)
                    raise can.CanOperationError("injected send error (hil_sim.faults)")
            self._raw_send(msg, timeout)
        finally:  # after SYNC c the controller is in cycle c + 1, whether it got out or not
            if msg.arbitration_id == self._sync_id and not msg.is_extended_id:
                self._on_sync(msg)

    def _recv_controller(self, timeout: float | None) -> can.Message | None:
        t = self._ctrl_time()
        for f in self._faults:
            if f.on and f.spec.kind == "ctrl-recv-error" and (f.left > 0 or f.spec.duration_s):
                f.left -= 1
                self._hit(f, t)
                raise can.CanOperationError("injected receive error (hil_sim.faults)")
        return self.bus.recv(timeout)


def _copy(msg: can.Message) -> can.Message:
    return can.Message(
        arbitration_id=msg.arbitration_id,
        data=bytes(msg.data),
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        dlc=msg.dlc,
    )


def _with_data(msg: can.Message, data: bytes | bytearray) -> can.Message:
    return can.Message(
        arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=msg.is_extended_id
    )


def with_faults(
    bus: can.BusABC,
    faults: Sequence[FaultSpec | str] | None,
    cfg: Config,
    lockstep: bool,
    side: str = PLANT,
) -> can.BusABC:
    """`bus` wrapped in a `FaultInjector` for the faults of `side`; `bus` itself if none."""
    specs = [parse_fault(f) if isinstance(f, str) else f for f in faults or ()]
    if not any(s.side == side for s in specs):
        return bus
    return FaultInjector(bus, specs, cfg, lockstep, side)  # type: ignore[return-value]


def wrap_controller_bus(
    bus: can.BusABC, faults: Sequence[FaultSpec | str] | None, cfg: Config, lockstep: bool
) -> can.BusABC:
    """The controller's bus with the ``ctrl-*`` faults (itself if there are none)."""
    return with_faults(bus, faults, cfg, lockstep, CONTROLLER)

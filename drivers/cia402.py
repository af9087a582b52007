"""CANopen CiA 402 drives in cyclic synchronous torque mode, on the `canopen` package.

Set-up (`start_up`, blocking, before the control loop, bounded by
``drives.cia402.setup_timeout_s``), per node with canopen's SDO client and NMT master:

1. wait for the node to answer SDO (it may still be booting), read the device type
   0x1000 (profile 402) and the supported drive modes 0x6502 (cyclic synchronous torque);
2. NMT enter PRE-OPERATIONAL; controlword 0x6040 = 0 (disable voltage: nothing enabled);
3. mode of operation 0x6060 = 10 (CST), confirmed by 0x6061; rated torque 0x6076 and
   max torque 0x6072 written when configured, then read; communication cycle period
   0x1006; producer heartbeat time 0x1017 written when configured, then read;
4. PDO mapping with canopen's `PdoMap.save`: RPDO2 (COB-ID 0x300 + node) = controlword +
   target torque 0x6071, TPDO1 (0x180 + node) = statusword 0x6041 + position actual 0x6064
   + torque actual 0x6077, TPDO2 (0x280 + node) = velocity actual 0x606C, all
   synchronous (transmission type 1: applied / sampled at every SYNC), RPDO deadline
   0x1401:5; every other PDO disabled;
5. statusword by SDO, NMT start, and every node's heartbeat reporting OPERATIONAL.

Loss of the controller (CiA 301 / 402): where the EDS has the objects, each drive's
heartbeat consumer 0x1016:1 watches the controller's heartbeat (node
``drives.cia402.master_node_id``, for ``consumer_heartbeat_ms``), the RPDO event
timer 0x1401:5 is ``rpdo_timeout_ms`` and 0x6007 is ``abort_connection_option``.
Objects the EDS lacks are skipped and named once (`EdsWarning`); with
``require_master_monitoring`` a drive that would watch neither heartbeat nor RPDO is
refused. The cyclic path sends the controller's NMT heartbeat (COB-ID 0x700 +
master_node_id, OPERATIONAL) every ``master_heartbeat_ms``: it stops when the loop stops,
however it dies. Set-up answers (SDO, heartbeats, EMCY) go into the frame log.

The cyclic path never blocks and sends nothing through canopen: per cycle `enable()` or
`write()` sends the four RPDOs and one CANopen SYNC (0x080); the drives latch the RPDOs
at that SYNC and answer it with their TPDOs, which `handle()` decodes with `struct`
layouts compiled from the canopen PDO maps configured above. Heartbeats, EMCY and SDO
answers go to canopen's own consumers (`Network.notify`).

`enable()` walks the CiA 402 state machine one transition per cycle: SWITCH ON DISABLED
→ shutdown 0x06 → READY TO SWITCH ON → switch on 0x07 → SWITCHED ON → enable operation
0x0F → OPERATION ENABLED; FAULT → fault reset (0x80, a rising edge every second cycle);
QUICK STOP ACTIVE → disable voltage 0x00. `disable()` sends shutdown 0x06 (power stage
off) with zero torque; `quick_stop()` sends 0x02.

Units at the edge: target and actual torque are per mille of the drive's rated torque
at the motor, position in increments and velocity in drive units at the motor; the gear
ratio maps them to the wheel (N·m, rad, rad/s).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path

import can
import canopen
import cantools
from canopen.emcy import EmcyError
from canopen.nmt import NMT_STATES
from canopen.objectdictionary import datatypes
from canopen.pdo import PdoMap
from canopen.profiles.p402 import OperationMode, State402
from canopen.sdo import SdoAbortedError, SdoCommunicationError
from cantools.database.conversion import BaseConversion

from ssmp_ctrl.core.controller import WheelTorques
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.codec import CompiledMessage, compile_message

from .base import (
    DriveStartupError,
    MotorDriver,
    NodeReport,
    PeriodMeter,
    Probe,
    Sender,
)

CST = OperationMode.CYCLIC_SYNCHRONOUS_TORQUE  # 10
OE = "OPERATION ENABLED"
FAULT_STATES = ("FAULT", "FAULT REACTION ACTIVE")
CW_DISABLE_VOLTAGE, CW_QUICK_STOP = State402.CW_DISABLE_VOLTAGE, State402.CW_QUICK_STOP
CW_SHUTDOWN, CW_ENABLE = State402.CW_SHUTDOWN, State402.CW_OPERATION_ENABLED
CW_FAULT_RESET = State402.CW_SWITCH_ON_DISABLED  # 0x80
SYNC_ID = canopen.sync.SyncProducer.cob_id  # 0x080
NMT_OPERATIONAL = 5

NMT_MASTER_STATE = NMT_OPERATIONAL  # what the controller's heartbeat says of itself

# Objects of loss-of-master monitoring an EDS may lack (CiA 301 / 402: all optional).
HEARTBEAT_CONSUMER, RPDO_EVENT_TIMER, ABORT_CONNECTION = (
    "0x1016 (consumer heartbeat time)", "0x1401:5 (RPDO event timer)",
    "0x6007 (abort connection option code)",
)  # fmt: skip

# The PDOs configured at set-up: (number, predefined COB-ID base, mapped objects).
RPDO = (2, 0x300, (0x6040, 0x6071))
TPDOS = ((1, 0x180, (0x6041, 0x6064, 0x6077)), (2, 0x280, (0x606C,)))


class EdsWarning(UserWarning):
    """An optional object the drives' EDS lacks: not configured (said once per run)."""


def eds_path() -> Path:
    """The EDS of the SIL plant's emulated drive, shipped in drivers/eds/."""
    return Path(str(files("drivers") / "eds" / "ssmp_cia402_drive.eds"))


def state_name(statusword: int) -> str:
    """The CiA 402 state a statusword reports (canopen's State402 masks), or UNKNOWN."""
    for name, (mask, bits) in State402.SW_MASK.items():
        if statusword & mask == bits:
            return name
    return "UNKNOWN"


def next_controlword(state: str | None, last_cw: int) -> int:
    """The controlword that moves a drive in `state` one step towards OPERATION ENABLED
    (canopen's State402 transition table); FAULT alternates 0x00 / 0x80 for rising edges."""
    if state == OE:
        return CW_ENABLE
    if state == "FAULT":
        return CW_DISABLE_VOLTAGE if last_cw & CW_FAULT_RESET else CW_FAULT_RESET
    if state is None or state not in State402.SW_MASK:
        return CW_DISABLE_VOLTAGE
    nxt = State402.next_state_indirect(state)
    return State402.TRANSITIONTABLE.get((state, nxt), CW_DISABLE_VOLTAGE)


# CiA 301's predefined connection set: function code base → name (+ node ID).
COB_BASES = {
    0x080: "EMCY",
    **{0x180 + 0x100 * k: f"TPDO{k + 1}" for k in range(4)},
    **{0x200 + 0x100 * k: f"RPDO{k + 1}" for k in range(4)},
    0x580: "SDO server→client",
    0x600: "SDO client→server",
    0x700: "heartbeat (NMT error control)",
}


def address_space(cfg: Config) -> dict[int, str]:
    """CAN ID → its CANopen use for the configured nodes: NMT 0x000, SYNC 0x080, and per
    node EMCY, TPDO1–4, RPDO1–4, both SDO channels and the heartbeat (CiA 301)."""
    ids = {0x000: "CANopen NMT", SYNC_ID: "CANopen SYNC"}
    for n in cfg.drives.node_ids:
        for base, name in COB_BASES.items():
            ids[base + n] = f"CANopen node {n} {name}"
    return ids


# CANopen basic data types as DBC signals: (signed, float); BOOLEAN is a 1-bit field.
_PDO_TYPES = {
    datatypes.BOOLEAN: (False, False),
    datatypes.INTEGER8: (True, False), datatypes.UNSIGNED8: (False, False),
    datatypes.INTEGER16: (True, False), datatypes.UNSIGNED16: (False, False),
    datatypes.INTEGER32: (True, False), datatypes.UNSIGNED32: (False, False),
    datatypes.INTEGER64: (True, False), datatypes.UNSIGNED64: (False, False),
    datatypes.REAL32: (False, True), datatypes.REAL64: (False, True),
}  # fmt: skip


def pdo_message(pdo: PdoMap) -> cantools.database.Message:
    """A canopen PDO map as a cantools message: one little-endian signal per mapped
    object at its bit offset and length (CiA 301 packs them LSB first), signed or float
    by the object's data type, named ``O6041_0`` (index, subindex). So the PDO goes
    through the one codec (`ssmp_ctrl.protocol.codec`), with canopen's mapping as the
    source of truth."""
    signals = []
    for var in pdo.map:
        kind = _PDO_TYPES.get(var.od.data_type)
        if kind is None:
            raise ValueError(f"{pdo.name}: 0x{var.index:04X} is not a basic numeric type")
        signed, is_float = kind
        conversion = BaseConversion.factory(scale=1, offset=0, is_float=is_float)
        name = f"O{var.index:04X}_{var.subindex}"
        signals.append(
            cantools.database.can.Signal(
                name, var.offset, var.length, "little_endian", signed, conversion=conversion
            )
        )
    assert pdo.cob_id is not None
    length = (sum(var.length for var in pdo.map) + 7) // 8
    return cantools.database.can.Message(pdo.cob_id, pdo.name, length, signals, strict=True)


@dataclass(frozen=True)
class PdoLayout:
    """A PDO compiled (`pdo_message` → `compile_message`): `codec.encode(*values)` and
    `codec.decode(data)` in the order of `indices`; `size` bytes."""

    cob_id: int
    codec: CompiledMessage
    indices: tuple[int, ...]
    size: int

    @classmethod
    def of(cls, pdo: PdoMap) -> PdoLayout:
        """Compile a canopen PDO map (any bit layout of basic numeric objects)."""
        message = pdo_message(pdo)
        names = tuple(s.name for s in message.signals)
        indices = tuple(var.index for var in pdo.map)
        return cls(message.frame_id, compile_message(message, order=names), indices, message.length)


@dataclass
class _Drive:
    """What the driver tracks of one node besides its `WheelState`."""

    node: canopen.RemoteNode
    rated_Nm: float = 0.0  # 0x6076 / 1000
    max_permille: int = 32767
    statusword: int | None = None
    state: str | None = None
    controlword: int = 0
    raw: dict[int, int] = field(default_factory=dict)  # last TPDO values by index
    mask: int = 0  # TPDOs of the current SYNC received (bit per TPDO)
    answers: int = 0  # complete TPDO sets received
    last_position: int | None = None
    heartbeat_mono: float | None = None  # time.monotonic() of the last heartbeat
    nmt_state: int | None = None
    state_since: float | None = None  # loop time the current state was first seen (enabling)
    heartbeat_fault: str | None = None
    nmt_fault: str | None = None
    emcy_fault: str | None = None
    state_fault: str | None = None  # what the statusword says is wrong
    stuck_fault: str | None = None  # enabling: a state held past the transition time-out


class Cia402Driver(MotorDriver):
    """Four CiA 402 drives (node IDs `drives.node_ids`) in cyclic synchronous torque."""

    def __init__(self, cfg: Config, bus: Sender, reserved: Iterable[int] = ()):
        super().__init__(bus)
        d, c = cfg.drives, cfg.drives.cia402
        self.cfg = cfg
        self.c = c
        self.gear = d.gear_ratio
        self.max_speed_rad_s = cfg.safety.max_wheel_speed_rad_s
        self.rad_per_count = 2 * math.pi / (c.counts_per_motor_rev * self.gear)
        vel_units = c.velocity_units_per_rev_s or float(c.counts_per_motor_rev)
        self.rad_s_per_unit = 2 * math.pi / (vel_units * self.gear)
        self.period_s = 1.0 / cfg.controller.rate_hz
        self.node_ids = d.node_ids
        if c.master_node_id in d.node_ids:
            raise DriveStartupError(
                f"drives.cia402.master_node_id = {c.master_node_id} is also a drive's node ID "
                f"({d.node_ids}): the controller's heartbeat would be that drive's"
            )
        own = self.cob_ids()
        clash = sorted(own & set(reserved))  # a mapping: its keys, the frame IDs
        if clash:
            ids = ", ".join(f"0x{i:03X}" for i in clash)
            raise DriveStartupError(
                f"drives.driver = cia402: CANopen COB-IDs {ids} of nodes {d.node_ids} are "
                "also ssmp frames: move [frames] or drives.node_ids"
            )
        self.network = canopen.Network(bus)  # type: ignore[arg-type]  # sends via the TxTap
        eds = c.eds or str(eds_path())
        try:
            ods = [canopen.import_od(eds, nid) for nid in d.node_ids]
        except Exception as exc:  # canopen's parsers raise their own (OSError, KeyError…)
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
            raise DriveStartupError(
                f"drives.cia402.eds = {eds!r}: cannot read the EDS: {why}"
            ) from None
        self.drives: list[_Drive] = []
        for i, nid in enumerate(d.node_ids):
            node = canopen.RemoteNode(nid, ods[i])
            node.sdo.RESPONSE_TIMEOUT = c.sdo_timeout_s
            self.network.add_node(node)
            node.nmt.add_heartbeat_callback(lambda st, i=i: self._on_heartbeat(i, st))
            node.emcy.add_callback(lambda e, i=i: self._on_emcy(i, e))
            self.drives.append(_Drive(node))
        self._node_wheel = {n: i for i, n in enumerate(d.node_ids)}
        self._notify_ids = {0x580 + n for n in d.node_ids} | {0x700 + n for n in d.node_ids}
        self._notify_ids |= {0x80 + n for n in d.node_ids}
        self._echo_ids = {0x000, SYNC_ID} | {0x600 + n for n in d.node_ids}
        self._echo_ids |= {RPDO[1] + n for n in d.node_ids} | {0x700 + c.master_node_id}
        self._heartbeat_msg = can.Message(
            arbitration_id=0x700 + c.master_node_id, data=[NMT_MASTER_STATE], is_extended_id=False
        )
        self._heartbeat_period_s = c.master_heartbeat_ms / 1000.0
        self._next_heartbeat: float | None = None  # monotonic time the next one is due
        self.absent = self._absent_objects(canopen.import_od(eds, d.node_ids[0]))
        self._tpdo: dict[int, tuple[int, int, PdoLayout]] = {}  # COB-ID → wheel, bit, layout
        self._rpdo: list[PdoLayout] = []
        self._full_mask = (1 << len(TPDOS)) - 1
        self._sync_msg = can.Message(arbitration_id=SYNC_ID, data=b"", is_extended_id=False)
        self._syncs = 0  # SYNCs sent
        self._running = False
        self._enabling_started = False
        self._clock: float | None = None  # loop time of the last frame handled

    def cob_ids(self) -> frozenset[int]:
        """Every CAN ID this driver's CANopen traffic uses (NMT, SYNC, EMCY, PDOs, SDO, HB)."""
        ids = {0x000, SYNC_ID, 0x700 + self.c.master_node_id}  # NMT, SYNC, our heartbeat
        for n in self.node_ids:
            ids |= {0x80 + n, 0x580 + n, 0x600 + n, 0x700 + n, RPDO[1] + n}
            ids |= {base + n for _, base, _ in TPDOS}
        return frozenset(ids)

    @staticmethod
    def _absent_objects(od: canopen.ObjectDictionary) -> list[str]:
        """The loss-of-master objects the EDS lacks (the same EDS for all four drives)."""
        absent = []
        if 0x1016 not in od or 1 not in od[0x1016].subindices:  # (an array "has" any)
            absent.append(HEARTBEAT_CONSUMER)
        if 0x1401 not in od or 5 not in od[0x1401]:
            absent.append(RPDO_EVENT_TIMER)
        if 0x6007 not in od:
            absent.append(ABORT_CONNECTION)
        return absent

    def _check_monitoring(self) -> None:
        """Say once what the EDS lacks; refuse drives that would not notice a dead
        controller when `require_master_monitoring` demands it."""
        c, absent = self.c, self.absent
        eds = c.eds or "the SIL drive's EDS"
        if absent:
            warnings.warn(
                f"drives.cia402: {eds} has no {', no '.join(absent)}: not configured "
                f"(nodes {', '.join(map(str, self.node_ids))})",
                EdsWarning,
                stacklevel=3,
            )
        heartbeat = c.consumer_heartbeat_ms > 0 and HEARTBEAT_CONSUMER not in absent
        rpdo = c.rpdo_timeout_ms > 0 and RPDO_EVENT_TIMER not in absent
        if c.require_master_monitoring and not (heartbeat or rpdo):
            raise DriveStartupError(
                f"drives.cia402.require_master_monitoring: the drives ({eds}) would not notice "
                f"a dead controller: no {HEARTBEAT_CONSUMER} and no {RPDO_EVENT_TIMER} in the "
                "EDS, or both set to 0 (set require_master_monitoring = false to run anyway)"
            )

    # --- set-up (blocking) -----------------------------------------------------------------
    def start_up(self, rx_bus: can.BusABC) -> None:
        """Configure all four drives and start them (NMT OPERATIONAL), reading `rx_bus`
        in a canopen listener meanwhile; raises `DriveStartupError` naming the node.
        What the drives answer meanwhile (SDO, heartbeats, EMCY) goes into the frame log
        of the `TxTap` this driver sends through, if any."""
        self._check_monitoring()
        listeners: list[can.Listener] = [canopen.network.MessageListener(self.network)]
        log = getattr(self.bus, "log", None)
        if log is not None:
            listeners.append(_SetupLog(log, self._echo_ids))
        notifier = can.Notifier(rx_bus, listeners, 0.02)
        deadline = time.monotonic() + self.c.setup_timeout_s
        try:
            for i in range(4):
                self._configure(i, deadline)
            for dr in self.drives:
                dr.node.nmt.send_command(0x01)  # start remote node
            self._wait_operational(deadline)
        except DriveStartupError:
            for dr in self.drives:  # PDOs off again; every controlword was 0 already
                dr.node.nmt.send_command(0x80)
            raise
        finally:
            notifier.stop(1.0)
            if log is not None:
                log.write_cycle()

    def _configure(self, i: int, deadline: float) -> None:
        dr, nid = self.drives[i], self.node_ids[i]
        node, sdo = dr.node, dr.node.sdo
        step = "SDO upload 0x1000 (device type)"
        try:
            device_type = self._first_answer(i, deadline)
            if device_type & 0xFFFF != 402:
                raise DriveStartupError(
                    f"node {nid}: device type 0x{device_type:08X} is not a CiA 402 drive"
                )
            if 0x6502 in node.object_dictionary:
                step = "SDO upload 0x6502 (supported drive modes)"
                modes = sdo[0x6502].raw
                if not modes & OperationMode.SUPPORTED["CYCLIC SYNCHRONOUS TORQUE"]:
                    raise DriveStartupError(
                        f"node {nid}: no cyclic synchronous torque mode (0x6502 = 0x{modes:08X})"
                    )
            node.nmt.send_command(0x80)  # enter PRE-OPERATIONAL
            step = "SDO download 0x6040 = 0 (disable voltage)"
            sdo[0x6040].raw = CW_DISABLE_VOLTAGE
            step = "SDO download 0x6060 = 10 (cyclic synchronous torque)"
            sdo[0x6060].raw = CST
            step = "SDO upload 0x6061 (mode display)"
            self._poll(i, lambda: sdo[0x6061].raw == CST, deadline, "mode display 0x6061 ≠ 10")
            if self.c.rated_torque_Nm is not None:
                step = "SDO download 0x6076 (rated torque)"
                sdo[0x6076].raw = round(self.c.rated_torque_Nm * 1000)
            step = "SDO upload 0x6076 (rated torque)"
            dr.rated_Nm = sdo[0x6076].raw / 1000.0
            if not dr.rated_Nm > 0:
                raise DriveStartupError(f"node {nid}: rated torque 0x6076 is 0")
            if self.c.max_torque_permille is not None:
                step = "SDO download 0x6072 (max torque)"
                sdo[0x6072].raw = self.c.max_torque_permille
            step = "SDO upload 0x6072 (max torque)"
            dr.max_permille = min(int(sdo[0x6072].raw), 32767)
            if 0x1006 in node.object_dictionary:
                step = "SDO download 0x1006 (communication cycle period)"
                sdo[0x1006].raw = round(self.period_s * 1e6)
            if self.c.producer_heartbeat_ms is not None:
                step = "SDO download 0x1017 (producer heartbeat time)"
                sdo[0x1017].raw = self.c.producer_heartbeat_ms
            step = "SDO upload 0x1017 (producer heartbeat time)"
            hb_ms = sdo[0x1017].raw
            if not 0 < hb_ms / 1000 < self.c.heartbeat_timeout_s:
                raise DriveStartupError(
                    f"node {nid}: producer heartbeat time 0x1017 = {hb_ms} ms must be > 0 and "
                    f"below drives.cia402.heartbeat_timeout_s = {self.c.heartbeat_timeout_s:g} s"
                )
            # The drive's reaction to a silent controller, where its EDS has the objects
            # (the RPDO event timer is set with the PDO mapping).
            if HEARTBEAT_CONSUMER not in self.absent:
                ms = self.c.consumer_heartbeat_ms
                entry = (self.c.master_node_id << 16) | ms if ms else 0
                step = f"SDO download 0x1016:1 = 0x{entry:08X} (heartbeat consumer)"
                sdo[0x1016][1].raw = entry
            option = self.c.abort_connection_option
            if ABORT_CONNECTION not in self.absent and option is not None:
                step = f"SDO download 0x6007 = {option} (abort connection option code)"
                sdo[0x6007].raw = option
            step = "PDO mapping"
            self._map_pdos(i)
            step = "SDO upload 0x6041 (statusword)"
            self._set_statusword(i, sdo[0x6041].raw)
        except SdoAbortedError as exc:
            raise DriveStartupError(f"node {nid}: {step}: aborted ({exc})") from None
        except SdoCommunicationError as exc:
            raise DriveStartupError(f"node {nid}: {step}: {exc}{self._heard(i)}") from None

    def use_eds_mapping(self) -> None:
        """Take the EDS's default PDO mapping, and its rated and max torque unless
        configured, as the drives' (no bus traffic): for decoding logs or timing the codec
        without drives. The EDS must map what `start_up` would (the SIL drive's does)."""
        for i, dr in enumerate(self.drives):
            od = dr.node.object_dictionary
            dr.node.rpdo.read(from_od=True)
            dr.node.tpdo.read(from_od=True)
            self._rpdo.append(PdoLayout.of(dr.node.rpdo[RPDO[0]]))
            for bit, (number, _, _) in enumerate(TPDOS):
                layout = PdoLayout.of(dr.node.tpdo[number])
                self._tpdo[layout.cob_id] = (i, 1 << bit, layout)
            rated = self.c.rated_torque_Nm
            dr.rated_Nm = rated if rated is not None else od[0x6076].default / 1000.0
            limit = self.c.max_torque_permille
            dr.max_permille = min(int(od[0x6072].default if limit is None else limit), 32767)

    def _first_answer(self, i: int, deadline: float) -> int:
        """Device type 0x1000, asked until the node answers (it may be booting) or time is up."""
        sdo = self.drives[i].node.sdo
        while True:
            try:
                return int(sdo[0x1000].raw)
            except SdoCommunicationError:
                if time.monotonic() + self.c.sdo_timeout_s > deadline:
                    raise

    def _poll(self, i: int, ok, deadline: float, what: str) -> None:
        while not ok():
            if time.monotonic() > deadline:
                raise DriveStartupError(f"node {self.node_ids[i]}: {what}")
            time.sleep(0.005)

    def _map_pdos(self, i: int) -> None:
        node, nid = self.drives[i].node, self.node_ids[i]
        for maps in (node.rpdo.map, node.tpdo.map):
            for pdo in maps.values():
                if pdo.predefined_cob_id is None:
                    pdo.read()  # beyond the 4th: keep its COB-ID, disable it
                pdo.clear()
                pdo.cob_id = pdo.predefined_cob_id or pdo.cob_id
                pdo.enabled, pdo.trans_type, pdo.event_timer = False, None, None
        number, base, objects = RPDO
        rp = node.rpdo[number]
        self._fill(rp, base + nid, objects)
        if RPDO_EVENT_TIMER not in self.absent:
            rp.event_timer = self.c.rpdo_timeout_ms  # RPDO deadline monitoring (CiA 301)
        for number, base, objects in TPDOS:
            self._fill(node.tpdo[number], base + nid, objects)
        node.pdo.save()
        self._rpdo.append(PdoLayout.of(rp))
        for bit, (number, _, _) in enumerate(TPDOS):
            layout = PdoLayout.of(node.tpdo[number])
            self._tpdo[layout.cob_id] = (i, 1 << bit, layout)

    @staticmethod
    def _fill(pdo: PdoMap, cob_id: int, objects: tuple[int, ...]) -> None:
        pdo.cob_id, pdo.enabled, pdo.trans_type = cob_id, True, 1
        for index in objects:
            if pdo.add_variable(index) is None:
                raise DriveStartupError(f"{pdo.name}: object 0x{index:04X} is not in the EDS")

    def _wait_operational(self, deadline: float) -> None:
        """Until every node's heartbeat says OPERATIONAL."""
        while True:
            late = [i for i, dr in enumerate(self.drives) if dr.nmt_state != NMT_OPERATIONAL]
            if not late:
                return
            if time.monotonic() > deadline:
                i = late[0]
                st = self.drives[i].nmt_state
                seen = "no heartbeat" if st is None else f"NMT {NMT_STATES.get(st, st)}"
                raise DriveStartupError(
                    f"node {self.node_ids[i]}: not OPERATIONAL after NMT start ({seen})"
                )
            time.sleep(0.005)

    def _heard(self, i: int) -> str:
        st = self.drives[i].nmt_state
        if st is None:
            return " (no heartbeat seen: powered, on this bus, this node ID and bit rate?)"
        return f" (its heartbeat says {NMT_STATES.get(st, st)})"

    # --- canopen consumers -----------------------------------------------------------------
    def _on_heartbeat(self, i: int, state: int) -> None:
        dr = self.drives[i]
        dr.heartbeat_mono = time.monotonic()
        dr.heartbeat_fault = None
        if self._enabling_started and state != NMT_OPERATIONAL and dr.nmt_state is not None:
            dr.nmt_fault = (
                "rebooted (boot-up message)"
                if state == 0
                else f"NMT state {NMT_STATES.get(state, state)} (expected OPERATIONAL)"
            )
        dr.nmt_state = state
        self._refresh(i)

    def _on_emcy(self, i: int, e: EmcyError) -> None:
        dr = self.drives[i]
        reset = e.code & 0xFF00 == 0
        dr.emcy_fault = None if reset else f"EMCY {e} (error register 0x{e.register:02X})"
        self._refresh(i)

    def _refresh(self, i: int) -> None:
        dr = self.drives[i]
        why = (dr.heartbeat_fault, dr.nmt_fault, dr.state_fault, dr.emcy_fault, dr.stuck_fault)
        self.wheels[i].fault = "; ".join(w for w in why if w) or None

    # --- cyclic path -----------------------------------------------------------------------
    def handle(self, msg: can.Message, now_s: float) -> bool:
        cid = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame:
            return False
        self._clock = now_s
        entry = self._tpdo.get(cid)
        if entry is not None:
            wheel, bit, layout = entry
            if msg.is_remote_frame:
                return True
            if len(msg.data) != layout.size:
                self._reject(wheel, f"TPDO 0x{cid:03X}: DLC {len(msg.data)}")
                return True
            dr = self.drives[wheel]
            dr.raw.update(zip(layout.indices, layout.codec.decode(msg.data)))
            dr.mask |= bit
            if dr.mask == self._full_mask:
                dr.mask = 0
                self._update(wheel, now_s)
            return True
        if cid in self._notify_ids:
            dlc = 1 if cid >= 0x700 else 8  # heartbeat / EMCY, SDO answer
            if msg.is_remote_frame:
                return True
            if len(msg.data) != dlc:  # canopen's consumers would fail on it
                self._reject(self._node_wheel[cid & 0x7F], f"0x{cid:03X}: DLC {len(msg.data)}")
                return True
            self.network.notify(cid, msg.data, msg.timestamp)
            return True
        return cid in self._echo_ids

    def read_ids(self) -> frozenset[int]:
        """The mapped TPDOs, and each node's EMCY, SDO answers and heartbeat."""
        return frozenset(self._tpdo) | frozenset(self._notify_ids)

    def _reject(self, wheel: int, why: str) -> None:
        self.rejected += 1
        self.rejections.append((wheel, why))
        self.wheels[wheel].bad_in_row += 1

    def _update(self, i: int, now_s: float) -> None:
        """A complete answer (all TPDOs) of drive i: units at the edge, state, faults."""
        dr, w, raw = self.drives[i], self.wheels[i], self.drives[i].raw
        speed = raw[0x606C] * self.rad_s_per_unit
        if not abs(speed) <= self.max_speed_rad_s:
            self._reject(i, f"wheel speed {speed:.3f} rad/s is implausible")
            return
        pos = raw[0x6064]
        if dr.last_position is None:
            w.angle_rad = pos * self.rad_per_count
        else:
            delta = (pos - dr.last_position + 0x80000000) % 0x100000000 - 0x80000000
            w.angle_rad += delta * self.rad_per_count
        dr.last_position = pos
        w.speed_rad_s = speed
        w.torque_Nm = raw[0x6077] * dr.rated_Nm * self.gear / 1000.0
        self._set_statusword(i, raw[0x6041])
        dr.answers += 1
        counter = dr.answers & 0xF  # lockstep: one answer per SYNC, so the cycle it answers
        w.stale_in_row = w.stale_in_row + 1 if counter == w.counter else 0
        w.bad_in_row = 0
        w.counter = counter
        w.received_s = now_s
        w.frames += 1

    def _set_statusword(self, i: int, sw: int) -> None:
        dr, w = self.drives[i], self.wheels[i]
        state = state_name(sw)
        if state != dr.state:
            dr.state_since, dr.stuck_fault = self._clock, None
        dr.statusword, dr.state = sw, state
        w.enabled = state == OE
        w.state = state  # the drive's own word, for the loop's messages
        if state in FAULT_STATES:
            dr.state_fault = f"{state} (statusword 0x{sw:04X})"
        elif self._running and state != OE:
            dr.state_fault = f"left OPERATION ENABLED: now {state} (statusword 0x{sw:04X})"
        else:
            dr.state_fault = None
        self._refresh(i)

    def _check_heartbeats(self) -> None:
        now, limit = time.monotonic(), self.c.heartbeat_timeout_s
        for i, dr in enumerate(self.drives):
            seen = dr.heartbeat_mono
            if seen is None or now - seen > limit:
                age = "never" if seen is None else f"{now - seen:.2f} s ago"
                dr.heartbeat_fault = f"heartbeat lost: last {age} (limit {limit:g} s)"
                self._refresh(i)

    def _send_cycle(self, controlwords: list[int], permille: list[int]) -> None:
        send = self.bus.send
        now = time.monotonic()
        due = self._next_heartbeat
        if due is None or now >= due:  # the NMT heartbeat of the controller (CiA 301)
            send(self._heartbeat_msg)
            due = now if due is None else due
            self._next_heartbeat = due + self._heartbeat_period_s
            if self._next_heartbeat <= now:  # late (a long cycle): no burst, a fresh period
                self._next_heartbeat = now + self._heartbeat_period_s
        for i, layout in enumerate(self._rpdo):
            self.drives[i].controlword = controlwords[i]
            data = layout.codec.encode(
                *(controlwords[i] if idx == 0x6040 else permille[i] for idx in layout.indices)
            )
            send(can.Message(arbitration_id=layout.cob_id, data=data, is_extended_id=False))
        send(self._sync_msg)
        self._syncs += 1

    def enable(self) -> None:
        """One step of the state machine towards OPERATION ENABLED, zero torque."""
        self._running = False
        if not self._enabling_started:
            self._enabling_started = True
            for dr in self.drives:
                dr.state_since = self._clock
        cws, now, limit = [], self._clock, self.c.transition_timeout_s
        for i, dr in enumerate(self.drives):
            cws.append(next_controlword(dr.state, dr.controlword))
            since = dr.state_since
            waiting = dr.state != OE and dr.state not in FAULT_STATES
            if waiting and now is not None and since is not None and now - since > limit:
                dr.stuck_fault = (
                    f"did not reach OPERATION ENABLED: stuck in {dr.state} for "
                    f"{now - dr.state_since:.2f} s (statusword 0x{dr.statusword or 0:04X}, "
                    f"controlword 0x{cws[-1]:04X})"
                )
                self._refresh(i)
        self._check_heartbeats()
        self._send_cycle(cws, [0, 0, 0, 0])

    def write(self, tau_Nm: WheelTorques, enable: bool) -> None:
        if not enable:
            self.disable()
            return
        self._running = True
        cws, permille = [], []
        for i, dr in enumerate(self.drives):
            if dr.state != OE:  # dropped out: never re-enable it here; the loop stops
                cws.append(CW_SHUTDOWN)
                permille.append(0)
                continue
            cws.append(CW_ENABLE)
            permille.append(self._permille(i, tau_Nm[i]))
        self._check_heartbeats()
        self._send_cycle(cws, permille)

    def disable(self) -> None:
        """Shutdown 0x06 (OPERATION ENABLED → READY TO SWITCH ON: power stage off), 0 torque."""
        self._running = False
        self._send_cycle([CW_SHUTDOWN] * 4, [0, 0, 0, 0])

    def quick_stop(self) -> None:
        """Quick stop 0x02 (OPERATION ENABLED → QUICK STOP ACTIVE), zero torque."""
        self._running = False
        self._send_cycle([CW_QUICK_STOP] * 4, [0, 0, 0, 0])

    def _permille(self, i: int, tau: float) -> int:
        dr = self.drives[i]
        p = round(tau * 1000.0 / (dr.rated_Nm * self.gear)) if math.isfinite(tau) else 0
        return max(-dr.max_permille, min(dr.max_permille, p))

    def quantised(self, wheel: int, tau_Nm: float) -> float:
        """The wheel torque the drive gets for `tau_Nm` (per mille, clamped), in N·m."""
        return self._permille(wheel, tau_Nm) * self.drives[wheel].rated_Nm * self.gear / 1000

    def setpoint(self, msg: can.Message) -> tuple[int, float] | None:
        """(wheel, N·m) of a logged RPDO that enables (controlword 0x0F), else None."""
        for i, layout in enumerate(self._rpdo):
            if msg.arbitration_id == layout.cob_id and len(msg.data) == layout.size:
                values = dict(zip(layout.indices, layout.codec.decode(msg.data)))
                if values.get(0x6040) != CW_ENABLE:
                    return None
                return i, values[0x6071] * self.drives[i].rated_Nm * self.gear / 1000
        return None

    def states(self) -> list[str | None]:
        """The CiA 402 state of each drive, from its last statusword."""
        return [dr.state for dr in self.drives]


class _SetupLog(can.Listener):
    """Set-up: what the drives send (SDO answers, heartbeats, EMCY) into the frame log;
    our own frames are logged as sent (the TxTap), so their echoes are left out."""

    def __init__(self, log, echo_ids: set[int]):
        self.log = log
        self.echo_ids = echo_ids

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id not in self.echo_ids and not msg.is_error_frame:
            self.log.rx(msg)


class Cia402Probe(Probe):
    """Listens to each node's heartbeat (NMT state, period) and EMCY, and reads by SDO
    upload the device type 0x1000, the identity 0x1018, the error register 0x1001, the
    error code 0x603F and the statusword 0x6041 (its CiA 402 state). Never an NMT command,
    never a download: nothing is started or enabled."""

    def __init__(self, cfg: Config):
        c = cfg.drives.cia402
        self.node_ids = cfg.drives.node_ids
        self.network = canopen.Network()
        eds = c.eds or str(eds_path())
        self.nodes: list[canopen.RemoteNode] = []
        self._nmt: list[int | None] = [None] * 4
        self._period = [PeriodMeter() for _ in range(4)]
        for i, nid in enumerate(self.node_ids):
            node = canopen.RemoteNode(nid, canopen.import_od(eds, nid))
            node.sdo.RESPONSE_TIMEOUT = c.sdo_timeout_s
            self.network.add_node(node)
            node.nmt.add_heartbeat_callback(lambda st, i=i: self._nmt.__setitem__(i, st))
            self.nodes.append(node)
        self._hb_ids = {0x700 + n: i for i, n in enumerate(self.node_ids)}
        self._ids = {0x080 + n for n in self.node_ids} | {0x580 + n for n in self.node_ids}
        self._ids |= set(self._hb_ids)
        self._read: list[dict[str, int]] = [{} for _ in range(4)]
        self._failed: list[str | None] = [None] * 4

    def handle(self, msg: can.Message) -> bool:
        cid = msg.arbitration_id
        if cid not in self._ids or msg.is_remote_frame or msg.is_extended_id:
            return False
        if cid in self._hb_ids:
            if len(msg.data) != 1:
                return True
            self._period[self._hb_ids[cid]].seen(msg.timestamp)
        elif len(msg.data) != 8:
            return True
        self.network.notify(cid, msg.data, msg.timestamp)
        return True

    def ask(self, bus: Sender, timeout_s: float) -> None:
        self.network.bus = bus  # type: ignore[assignment]  # canopen sends through it
        objects = {
            "device_type": (0x1000, None), "error_register": (0x1001, None),
            "vendor": (0x1018, 1), "product": (0x1018, 2), "revision": (0x1018, 3),
            "error_code": (0x603F, None), "statusword": (0x6041, None),
        }  # fmt: skip
        for i, node in enumerate(self.nodes):
            od = node.object_dictionary
            for name, (index, sub) in objects.items():
                if index not in od:
                    continue
                try:
                    var = node.sdo[index] if sub is None else node.sdo[index][sub]
                    self._read[i][name] = int(var.raw)
                except SdoAbortedError:
                    continue  # the drive has no such object
                except SdoCommunicationError as exc:
                    self._failed[i] = f"SDO upload 0x{index:04X}: {exc}"
                    break

    def reports(self) -> list[NodeReport]:
        out = []
        for i, nid in enumerate(self.node_ids):
            r, got, nmt = NodeReport(i, nid), self._read[i], self._nmt[i]
            r.heartbeat_period_s = self._period[i].period_s
            r.answered = bool(got) or nmt is not None
            states = []
            if nmt is not None:
                states.append(f"NMT {NMT_STATES.get(nmt, nmt)}")
            if "statusword" in got:
                states.append(f"{state_name(got['statusword'])} (0x{got['statusword']:04X})")
            r.state = ", ".join(states) or None
            if "device_type" in got:
                dt = got["device_type"]
                r.identity = f"device type 0x{dt:08X}" + (
                    " (CiA 402 drive)" if dt & 0xFFFF == 402 else f" (profile {dt & 0xFFFF})"
                )
                if "vendor" in got:
                    r.identity += (
                        f", vendor 0x{got['vendor']:08X} product 0x{got.get('product', 0):08X}"
                        f" revision 0x{got.get('revision', 0):08X}"
                    )
            errors = [f"EMCY {e}" for e in self.nodes[i].emcy.active]
            if got.get("error_register"):
                errors.append(f"error register 0x{got['error_register']:02X}")
            if got.get("error_code"):
                errors.append(f"error code 0x{got['error_code']:04X}")
            r.errors = "; ".join(errors) or None
            if not r.answered:
                r.problem = "no heartbeat, no SDO answer" + (
                    f" ({self._failed[i]})" if self._failed[i] else ""
                )
            elif "device_type" not in got:
                r.problem = self._failed[i] or "device type 0x1000 not read"
            elif got["device_type"] & 0xFFFF != 402:
                r.problem = "not a CiA 402 drive"
            elif nmt is None:
                r.problem = "no heartbeat (0x1017 producer heartbeat time 0?)"
            elif r.errors:
                r.problem = r.errors
            elif state_name(got.get("statusword", 0)) in FAULT_STATES:
                r.problem = f"in {state_name(got['statusword'])}"
            out.append(r)
        return out

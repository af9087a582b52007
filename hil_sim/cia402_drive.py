"""Four emulated CiA 402 wheel drives for the SIL plant, each a canopen `LocalNode`.

Per drive (object dictionary: drivers/eds/ssmp_cia402_drive.eds):

* NMT (canopen's `NmtSlave`): power-on and reset send the boot-up message and enter
  PRE-OPERATIONAL, with the heartbeat produced from then on every 0x1017 ms (EDS
  default 100 ms; canopen's producer, a python-can periodic task on the wall clock).
  PDOs run only in OPERATIONAL; their mapping is read (canopen's `PdoMap.read` on its
  own dictionary) when the node enters OPERATIONAL, and may not change while it is.
* SDO (canopen's `SdoServer`): expedited and segmented transfers; live objects
  (statusword, actual values, mode display, error code) are served by a read callback,
  written objects (controlword, mode, target torque, limits) act at once.
* SYNC: what canopen's LocalNode does not do. Synchronous RPDOs (transmission type
  0–240) received since the last SYNC are applied at the SYNC (target torque, then the
  controlword); the plant then advances (lockstep) and every enabled TPDO of type n is
  sent at every n-th SYNC (type 0 and 254/255: on a SYNC when its data changed).
* The CiA 402 state machine (statusword 0x6041 / controlword 0x6040), modes of
  operation 0x6060 (only 10, cyclic synchronous torque, and 0), fault reset on a rising
  edge of bit 7 once the cause is gone. Quick stop as 0x605A says: 0 disables the drive
  function at once; 1, 2, 5, 6 take the torque away (no torque slope object) and 3, 4,
  7, 8 brake at the torque limit 0x6072 until the motor stands (< STANDSTILL_RAD_S);
  then 1–4 go to SWITCH ON DISABLED, 5–8 stay in QUICK STOP ACTIVE (enable operation
  resumes). A fault passes FAULT REACTION ACTIVE (zero torque, reported by one TPDO or
  for FAULT_REACTION_S) into FAULT (power stage off).
* Faults (`inject_fault`): EMCY (0x2310 over-current, 0x4310 over-temperature, 0x6100
  internal) with the error register 0x1001, error code 0x603F and the pre-defined error
  field 0x1003 (newest first; writing 0 to sub 0 clears it); the EMCY "error reset"
  (0x0000) when a fault reset succeeds. SSMP_EStop = safe torque off: FAULT with EMCY
  0x9000 at once while active.
* Loss of the master (real-time mode; in lockstep the plant does not move without
  SYNC): the heartbeat consumer 0x1016 (node ID << 16 | ms; monitoring starts with that
  node's first heartbeat) → EMCY 0x8130, the RPDO event timer 0x1401:5 (ms, in
  OPERATIONAL) → EMCY 0x8250, NMT leaving OPERATIONAL → EMCY 0x8100; a powered drive
  then reacts as 0x6007 says (0 none, 1 fault, 2 disable voltage, 3 quick stop).
* The object dictionary is `drives.cia402.eds` when configured (e.g. a vendor's EDS),
  else drivers/eds/ssmp_cia402_drive.eds; objects the EDS lacks take CiA defaults.
* SDO requests with no valid command specifier are aborted (0x05040001) naming their
  own index (canopen's server names the previous transfer's).

Units: target/actual torque per mille of 0x6076 (mN·m) at the motor, position in
increments (`drives.cia402.counts_per_motor_rev`) and velocity in increments/s at the
motor; `drives.gear_ratio` between motor and wheel.
"""

from __future__ import annotations

import math
import time

import can
import canopen
from canopen.sdo import SdoAbortedError

from drivers.cia402 import CST, SYNC_ID, PdoLayout, eds_path
from ssmp_ctrl.protocol.frames import DriveFault

from .emulation import CONSUMED, CONTROL, STEP, DriveFrame, Host

NRTSO, SOD, RTSO, SO = (
    "NOT READY TO SWITCH ON", "SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON",
)  # fmt: skip
OE, QSA, FRA, FAULT = "OPERATION ENABLED", "QUICK STOP ACTIVE", "FAULT REACTION ACTIVE", "FAULT"
STATUS_BITS = {
    NRTSO: 0x0000, SOD: 0x0040, RTSO: 0x0021, SO: 0x0023,
    OE: 0x0027, QSA: 0x0007, FRA: 0x000F, FAULT: 0x0008,
}  # fmt: skip
SUPPORTED_MODES = (0, CST)
ABORT_VALUE_RANGE = 0x06090030
ABORT_DEVICE_STATE = 0x08000022
# EMCY error code and error register (0x1001) of each injected fault.
EMCY_OF = {
    DriveFault.OVERCURRENT: (0x2310, 0x03),
    DriveFault.OVERTEMP: (0x4310, 0x09),
    DriveFault.INTERNAL: (0x6100, 0x01),
}
EMCY_ESTOP = (0x9000, 0x01)  # external error: safe torque off
EMCY_RPDO_TIMEOUT = (0x8250, 0x11)  # communication: RPDO timeout
EMCY_PDO_LENGTH = (0x8210, 0x11)  # communication: PDO not processed, length error
EMCY_PDO_MAPPING = (0x8200, 0x11)  # communication: protocol error (mapping not supported)
EMCY_HEARTBEAT = (0x8130, 0x11)  # communication: life guard error or heartbeat error
EMCY_NMT_LEFT = (0x8100, 0x11)  # communication: NMT left OPERATIONAL while enabled
ABORT_CONNECTION_DEFAULT = 1  # 0x6007 when the EDS has none: fault signal
QUICK_STOP_DEFAULT = 2  # 0x605A when the EDS has none: quick stop ramp → SWITCH ON DISABLED
FAULT_REACTION_S = 0.0  # real-time: FAULT REACTION ACTIVE (zero torque) until the next tick
STANDSTILL_RAD_S = 0.05  # at the motor: a quick stop (options 1–4) has stopped the motor


class _PlantBus:
    """What canopen's Network sends through: the plant's counted send, its bus's periodic."""

    def __init__(self, plant: Host):
        self.plant = plant
        self.tasks: list = []  # python-can's periodic tasks started through here

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.plant._send([msg])

    def send_periodic(self, msg: can.Message, period: float, *args, **kwargs):
        task = self.plant.bus.send_periodic(msg, period, *args, **kwargs)
        self.tasks.append(task)
        return task

    def join_tasks(self, timeout_s: float) -> None:
        """Wait for the stopped periodic tasks' threads: python-can's `stop` does not, and
        a send in flight when the bus shuts down raises in that thread."""
        for task in self.tasks:
            thread = getattr(task, "thread", None)
            if thread is not None and getattr(task, "stopped", False):
                thread.join(timeout_s)
        self.tasks = [t for t in self.tasks if not getattr(t, "stopped", False)]


class EmulatedDrive:
    """One CiA 402 drive on wheel `wheel` (0–3) of `host`'s plant."""

    def __init__(self, host: Cia402Drives, wheel: int, node_id: int):
        self.host = host
        self.plant = host.plant
        self.wheel = wheel
        self.node = canopen.LocalNode(node_id, host.eds)
        host.network.add_node(self.node)  # type: ignore[arg-type]
        self.node.add_read_callback(self._read)
        self.node.add_write_callback(self._write)
        self.motor = self.plant.motors[wheel]
        c = self.plant.cfg.drives
        self.gear = c.gear_ratio
        self.counts_per_rev = c.cia402.counts_per_motor_rev
        self.dc_link_ok = True  # False: switch on is refused (main power missing)
        self.fault_active = False  # the cause of a fault is present (reset refused)
        self._reset_application()
        self.rpdos: dict[int, tuple[PdoLayout, int]] = {}  # COB-ID → layout, trans. type
        self.tpdos: list[list] = []  # [layout, trans type, sync count, last data]
        self._latched: dict[int, bytes] = {}
        self._last_rpdo_s: float | None = None
        self._rpdo_timeout_s = 0.0
        self._bad_length_reported: set[int] = set()
        self._rpdo_timed_out = False
        self._heartbeats: dict[int, float] = {}  # consumed node → monotonic time last seen
        self._consumers: dict[int, float] | None = None  # consumer_times(), cached
        self.errors: list[int] = []  # 0x1003, newest first
        self._stop_braking = False  # QUICK STOP ACTIVE: still stopping (options 1–4, 5–8)
        self._stop_direction = 0.0  # sign of the motor speed when the quick stop began
        self._fra_since = 0.0  # monotonic time FAULT REACTION ACTIVE began
        self._nmt = self.node.nmt.state
        self._getters = {
            0x6041: self.statusword, 0x6061: lambda: self.mode_display,
            0x6064: self.position, 0x606C: self.velocity, 0x6077: self.torque_actual,
            0x603F: lambda: self.error_code, 0x1001: lambda: self.error_register,
            0x6040: lambda: self.controlword, 0x6060: lambda: self.mode,
            0x6071: lambda: self.target,
        }  # fmt: skip

    def _od_default(self, index: int, fallback: int) -> int:
        od = self.node.object_dictionary
        return int(od[index].default) if index in od and od[index].default is not None else fallback

    # --- object dictionary -----------------------------------------------------------------
    def _reset_application(self) -> None:
        od = self.node.object_dictionary
        self.state = SOD  # NOT READY TO SWITCH ON passes at once
        self.controlword = 0
        self.mode = self.mode_display = 0
        self.target = 0
        self.error_code = self.error_register = 0
        self.rated_mNm = int(od[0x6076].default)
        self.max_permille = self._od_default(0x6072, 32767)
        self.quick_stop_option = self._od_default(0x605A, QUICK_STOP_DEFAULT)
        self.errors = []

    def _read(self, index: int, subindex: int, od) -> int | None:
        if index == 0x1003:  # pre-defined error field: sub 0 = how many, 1 = the newest
            if subindex == 0:
                return len(self.errors)
            return self.errors[subindex - 1] if subindex <= len(self.errors) else 0
        get = self._getters.get(index)
        return get() if get is not None and subindex == 0 else None

    def _write(self, index: int, subindex: int, od, data: bytes) -> None:
        if 0x1400 <= index < 0x1C00 and self.node.nmt.state == "OPERATIONAL":
            raise SdoAbortedError(ABORT_DEVICE_STATE)  # PDO set-up only before NMT start
        if index == 0x1003:  # CiA 301: writing 0 to sub 0 clears the field, nothing else
            if subindex != 0 or od.decode_raw(data) != 0:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self.errors = []
            return
        if index == 0x1016 and subindex > 0:  # a new consumer entry: monitoring restarts
            self._heartbeats.clear()
            self._consumers = None
        if subindex != 0 or index < 0x6000:
            return
        value = od.decode_raw(data)
        if index == 0x6040:
            self.apply_controlword(value)
        elif index == 0x6060:
            if value not in SUPPORTED_MODES:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self.mode = self.mode_display = value
            self._apply_motor()
        elif index == 0x6071:
            self.target = value
            self._apply_motor()
        elif index == 0x6072:
            self.max_permille = value
        elif index == 0x6076:
            if value <= 0:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self.rated_mNm = value
        elif index == 0x605A:
            self.quick_stop_option = value

    def value(self, index: int, subindex: int = 0) -> int:
        """An object's current value (live objects computed now)."""
        get = self._getters.get(index)
        if get is not None and subindex == 0:
            return int(get())
        obj = self.node._find_object(index, subindex)
        return obj.decode_raw(self.node.get_data(index, subindex))

    # --- live values -----------------------------------------------------------------------
    def statusword(self) -> int:
        sw = STATUS_BITS[self.state] | 0x0200  # bit 9 remote: the controlword is obeyed
        if self.dc_link_ok and self.state in (RTSO, SO, OE, QSA):
            sw |= 0x0010  # voltage enabled
        if self.state == OE and self.mode_display == CST:
            sw |= 0x1000  # CST: the drive follows the target torque
        return sw

    def position(self) -> int:
        angle = self.host.wheel_angles()[self.wheel]
        counts = math.floor(angle * self.gear / (2 * math.pi) * self.counts_per_rev)
        return (counts + 0x80000000) % 0x100000000 - 0x80000000

    def velocity(self) -> int:
        speed = self.host.wheel_speeds()[self.wheel]
        v = round(speed * self.gear / (2 * math.pi) * self.counts_per_rev)
        return max(-0x80000000, min(0x7FFFFFFF, v))

    def torque_actual(self) -> int:
        p = round(self.motor.torque_Nm / self.gear / self.rated_mNm * 1e6)
        return max(-0x8000, min(0x7FFF, p))

    # --- state machine ---------------------------------------------------------------------
    def apply_controlword(self, cw: int) -> None:
        edge = bool(cw & 0x80) and not self.controlword & 0x80
        self.controlword = cw
        s = self.state
        if s == FAULT:
            if edge and not self.fault_active:
                self.motor.clear_fault()
                self.state, self.error_code, self.error_register = SOD, 0, 0
                self.node.emcy.reset()
        elif s in (NRTSO, FRA) or cw & 0x80:
            pass  # bit 7 set outside FAULT: no command
        elif not cw & 0x02:  # disable voltage
            self.state = SOD
        elif not cw & 0x04:  # quick stop
            if s == OE:
                self._quick_stop()
            elif s != QSA:  # QUICK STOP ACTIVE stays while the command is held
                self.state = SOD
        elif cw & 0x0F == 0x06:  # shutdown
            if s in (SOD, SO, OE):
                self.state = RTSO
        elif cw & 0x0F == 0x07:  # switch on / disable operation
            if (s == RTSO and self.dc_link_ok) or s == OE:
                self.state = SO
        elif cw & 0x0F == 0x0F:  # enable operation (from RTSO: switch on + enable)
            stays = 5 <= self.quick_stop_option <= 8  # quick stop options that may resume
            if (s in (RTSO, SO) and self.dc_link_ok) or (s == QSA and stays):
                self.state = OE
        self._apply_motor()

    def _quick_stop(self) -> None:
        """OPERATION ENABLED → QUICK STOP ACTIVE, as 0x605A says (CiA 402): 0 disables the
        drive function at once (SWITCH ON DISABLED, motor free); 1, 2, 5, 6 ramp the torque
        to zero (no torque slope object: at once) and 3, 4, 7, 8 brake at the torque limit
        until the motor stands; then 1–4 go to SWITCH ON DISABLED, 5–8 stay."""
        if self.quick_stop_option == 0:
            self.state = SOD
        else:
            self.state = QSA
            speed = self._motor_speed_rad_s()
            self._stop_braking = abs(speed) >= STANDSTILL_RAD_S
            self._stop_direction = math.copysign(1.0, speed) if self._stop_braking else 0.0
        self._apply_motor()

    def _motor_speed_rad_s(self) -> float:
        return self.host.wheel_speeds()[self.wheel] * self.gear

    def advance_stop(self, now: float | None = None) -> None:
        """QUICK STOP ACTIVE / FAULT REACTION ACTIVE: one look at the stop (each SYNC, and
        each tick at `now`). A quick stop is over once the motor stands. The fault
        reaction (zero torque) ends in FAULT with the power stage off once a TPDO has
        reported it, or after FAULT_REACTION_S (real-time)."""
        if self.state == FRA:
            if now is not None and now - self._fra_since >= FAULT_REACTION_S:
                self.state = FAULT
                self._apply_motor()
        elif self.state == QSA:
            speed = self._motor_speed_rad_s()
            if self._stop_braking and (
                abs(speed) < STANDSTILL_RAD_S or speed * self._stop_direction <= 0.0
            ):
                self._stop_braking = False  # standing (or just past it: braking ends)
            if not self._stop_braking and 1 <= self.quick_stop_option <= 4:
                self.state = SOD
            self._apply_motor()

    def _apply_motor(self) -> None:
        m, s = self.motor, self.state
        if s == OE:
            if self.mode_display == CST:
                p = max(-self.max_permille, min(self.max_permille, self.target))
                m.command(p * self.rated_mNm * 1e-6 * self.gear, True)
            else:
                m.command(0.0, True)
        elif s == QSA:
            brake = 0.0
            if self._stop_braking and self.quick_stop_option in (3, 4, 7, 8):  # torque limit
                limit = self.max_permille * self.rated_mNm * 1e-6 * self.gear
                brake = -self._stop_direction * limit
            m.command(brake, True)
        elif s == FRA:
            m.command(0.0, True)  # the fault reaction: zero torque, then FAULT (power off)
        else:
            m.disable()

    def emcy(self, code: int, register: int) -> None:
        """Send EMCY `code` and record it: 0x1001, 0x603F, 0x1003 (newest first)."""
        self.error_code, self.error_register = code, register
        od = self.node.object_dictionary
        depth = len(od[0x1003]) - 1 if 0x1003 in od else 0  # its standard error fields
        self.errors = [code, *self.errors][:depth]
        self.node.emcy.send(code, register)

    def fault(
        self, code: int, register: int, cause_active: bool = True, reaction: bool = True
    ) -> None:
        """EMCY `code`, then the fault reaction: FAULT REACTION ACTIVE (zero torque) until
        the next SYNC or tick, then FAULT with the power stage off (see `advance_stop`).
        From a state without power, FAULT already or with `reaction` False (safe torque
        off) straight to FAULT."""
        powered = self.state in (OE, QSA)
        self.state = FRA if powered and reaction else FAULT
        self._fra_since = time.monotonic()
        self.fault_active = cause_active
        self.emcy(code, register)
        self._apply_motor()

    def lost_master(self, emcy: tuple[int, int]) -> None:
        """A communication abort (heartbeat or RPDO timeout): EMCY, then the reaction
        0x6007 selects (CiA 402): 0 none, 1 fault, 2 disable voltage, 3 quick stop
        (negative, manufacturer-specific: fault). Only a powered drive reacts."""
        if self.state not in (OE, QSA):
            self.emcy(*emcy)
            return
        option = self.value(0x6007) if 0x6007 in self.node.object_dictionary else None
        option = ABORT_CONNECTION_DEFAULT if option is None else option
        if option == 0:
            self.emcy(*emcy)
        elif option == 2:
            self.emcy(*emcy)
            self.state = SOD
            self._apply_motor()
        elif option == 3:
            self.emcy(*emcy)
            if self.state == OE:
                self._quick_stop()
        else:
            self.fault(*emcy, cause_active=False)

    # --- NMT, PDOs, SYNC -------------------------------------------------------------------
    def reboot(self, application: bool) -> None:
        """NMT reset node (application=True) or reset communication; also power-on."""
        store = self.node.data_store
        for index in list(store):
            if 0x1000 <= index < 0x2000 or application:
                del store[index]
        if application:
            self._reset_application()
            self.motor.disable()
        self._consumers, self._heartbeats = None, {}
        self.rpdos, self.tpdos, self._latched = {}, [], {}
        self.node.nmt.stop_heartbeat()
        self.node.nmt.send_command(0x81)  # INITIALISING: boot-up message
        self.node.nmt.send_command(0x80)  # PRE-OPERATIONAL, heartbeat from 0x1017
        self._nmt = self.node.nmt.state

    def after_nmt(self, command: int) -> None:
        new, old = self.node.nmt.state, self._nmt
        self._nmt = new
        if new == old:
            return
        if new == "INITIALISING":
            self.reboot(application=command == 0x81)
        elif new == "OPERATIONAL":
            try:
                self._compile_pdos()
            except ValueError:
                self.node.emcy.send(*EMCY_PDO_MAPPING)
                self.node.nmt.send_command(0x80)
                self._nmt = self.node.nmt.state
        elif old == "OPERATIONAL":
            self.rpdos, self.tpdos, self._latched = {}, [], {}
            if self.state in (OE, QSA):  # communication lost while enabled (0x6007)
                self.lost_master(EMCY_NMT_LEFT)

    def _compile_pdos(self) -> None:
        node = self.node
        node.rpdo.read()  # from its own dictionary: no bus traffic
        node.tpdo.read()
        self.rpdos = {
            pdo.cob_id: (PdoLayout.of(pdo), pdo.trans_type)
            for pdo in node.rpdo.map.values()
            if pdo.enabled and pdo.map
        }
        self.tpdos = [
            [PdoLayout.of(pdo), pdo.trans_type, 0, None]
            for pdo in node.tpdo.map.values()
            if pdo.enabled and pdo.map
        ]
        od = node.object_dictionary
        timers = []  # the event timers (0x140n:5) of the enabled RPDOs that have one
        for number, pdo in node.rpdo.map.items():
            com = 0x1400 + number - 1
            if pdo.enabled and pdo.map and com in od and 5 in od[com]:
                timers.append(node.sdo[com][5].raw)
        self._rpdo_timeout_s = min((t for t in timers if t), default=0) / 1000.0
        self._last_rpdo_s = None
        self._rpdo_timed_out = False
        self._latched = {}

    def on_rpdo(self, cob_id: int, data: bytes) -> None:
        layout, trans = self.rpdos[cob_id]
        if len(data) != layout.size:
            if cob_id not in self._bad_length_reported:
                self._bad_length_reported.add(cob_id)
                self.node.emcy.send(*EMCY_PDO_LENGTH)
            return
        self._last_rpdo_s = time.monotonic()
        self._rpdo_timed_out = False
        if trans <= 240:
            self._latched[cob_id] = bytes(data)
        else:
            self._apply_rpdo(layout, data)

    def _apply_rpdo(self, layout: PdoLayout, data: bytes) -> None:
        values = dict(zip(layout.indices, layout.codec.decode(data)))
        if 0x6071 in values:
            self.target = values[0x6071]
        if 0x6060 in values and values[0x6060] in SUPPORTED_MODES:
            self.mode = self.mode_display = values[0x6060]
        if 0x6040 in values:
            self.apply_controlword(values[0x6040])
        else:
            self._apply_motor()

    def on_sync(self) -> None:
        if self._nmt != "OPERATIONAL":
            return
        self.advance_stop()
        latched, self._latched = self._latched, {}
        for cob_id, data in latched.items():
            self._apply_rpdo(self.rpdos[cob_id][0], data)

    def tpdo_messages(self) -> list[can.Message]:
        """The TPDOs due at this SYNC."""
        if self._nmt != "OPERATIONAL":
            return []
        out = []
        for tp in self.tpdos:
            layout, trans = tp[0], tp[1]
            data = bytes(layout.codec.encode(*(self.value(i) for i in layout.indices)))
            if 1 <= trans <= 240:
                tp[2] += 1
                due = tp[2] >= trans
                if due:
                    tp[2] = 0
            else:  # acyclic synchronous / event-driven: when the data changed
                due = data != tp[3]
            if due:
                tp[3] = data
                msg = can.Message(arbitration_id=layout.cob_id, data=data, is_extended_id=False)
                out.append(msg)
        if self.state == FRA:  # the fault reaction ran for this step and was reported
            self.state = FAULT
            self._apply_motor()
        return out

    def consumer_times(self) -> dict[int, float]:
        """0x1016: the consumed node IDs and their heartbeat times (s); 0 = unused entry.
        Read again only after a write to 0x1016 or a reset."""
        if self._consumers is None:
            od, out = self.node.object_dictionary, {}
            subs = od[0x1016].subindices if 0x1016 in od else {}  # as the EDS lists them
            for sub in sorted(s for s in subs if s > 0):
                entry = self.value(0x1016, sub)
                node, ms = (entry >> 16) & 0xFF, entry & 0xFFFF
                if 1 <= node <= 127 and ms:
                    out[node] = ms / 1000.0
            self._consumers = out
        return self._consumers

    def on_heartbeat(self, node: int, now: float) -> None:
        """A heartbeat of `node` (CiA 301: monitoring starts with the first one seen)."""
        if node in self.consumer_times():
            self._heartbeats[node] = now

    def check_deadline(self, now: float) -> None:
        """Real-time mode: the RPDO event timer (0x1401:5, EMCY 0x8250) in OPERATIONAL and
        the heartbeat consumer (0x1016, EMCY 0x8130); each reacts as 0x6007 says, once per
        loss (monitoring restarts with the next RPDO / heartbeat)."""
        self.advance_stop(now)
        last, limit = self._last_rpdo_s, self._rpdo_timeout_s
        late = limit > 0 and last is not None and now - last > limit
        if late and not self._rpdo_timed_out and self._nmt == "OPERATIONAL":
            self._rpdo_timed_out = True
            self.lost_master(EMCY_RPDO_TIMEOUT)
        if self._heartbeats:
            times = self.consumer_times()
            for node, seen in list(self._heartbeats.items()):
                if node in times and now - seen > times[node]:
                    del self._heartbeats[node]  # until its next heartbeat
                    self.lost_master(EMCY_HEARTBEAT)


class Cia402Drives:
    """The `DriveEmulation` of four CiA 402 drives (node IDs `drives.node_ids`)."""

    steps_on_ssmp_sync = False  # lockstep: the CANopen SYNC advances the plant

    def __init__(self, plant: Host):
        self.plant = plant
        self.eds = plant.cfg.drives.cia402.eds or str(eds_path())  # what the drives are
        self._plant_bus = _PlantBus(plant)
        self.network = canopen.Network(self._plant_bus)  # type: ignore[arg-type]
        self.drives = [EmulatedDrive(self, w, n) for w, n in enumerate(plant.cfg.drives.node_ids)]
        ids = plant.cfg.drives.node_ids
        self._sdo_rx = {0x600 + n for n in ids}
        self._own_tx = {base + n for n in ids for base in (0x80, 0x580, 0x700)}
        self._own_tx |= {base + n for n in ids for base in (0x180, 0x280, 0x380, 0x480)}
        self._snapshot: tuple | None = None
        for d in self.drives:
            d.reboot(application=True)  # power on: boot-up, PRE-OPERATIONAL, heartbeat

    def wheel_angles(self) -> tuple[float, ...]:
        snap = self._snapshot
        return snap[0] if snap is not None else self.plant.state.wheel_angles()

    def wheel_speeds(self) -> tuple[float, ...]:
        snap = self._snapshot
        if snap is not None:
            return snap[1]
        return self.plant.state.wheel_speeds(self.plant.cfg.platform.b)

    def _rpdo_owner(self, cob_id: int) -> EmulatedDrive | None:
        for d in self.drives:
            if cob_id in d.rpdos:
                return d
        return None

    def handle(self, msg: can.Message) -> DriveFrame | None:
        """Called by the plant under its lock for every frame."""
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return None
        cid, data = msg.arbitration_id, msg.data
        if cid == SYNC_ID and len(data) <= 1:
            for d in self.drives:
                d.on_sync()
            return STEP
        owner = self._rpdo_owner(cid)
        if owner is not None:
            owner.on_rpdo(cid, data)
            return CONTROL
        if cid == 0x000:
            if len(data) == 2:
                self.network.notify(cid, data, msg.timestamp)
                for d in self.drives:
                    d.after_nmt(data[0])
            return CONTROL
        if cid in self._sdo_rx:
            if len(data) == 8:
                if data[0] & 0xE0 == 0xE0:  # no such command specifier (CiA 301)
                    self._abort_bad_command(cid - 0x600, data)
                else:
                    self.network.notify(cid, data, msg.timestamp)
            return CONTROL
        if 0x701 <= cid <= 0x77F and cid not in self._own_tx and len(data) == 1:
            now = time.monotonic()  # another node's heartbeat: the drives' consumers
            for d in self.drives:
                d.on_heartbeat(cid - 0x700, now)
            return CONTROL
        if cid in self._own_tx or any(cid in (tp[0].cob_id for tp in d.tpdos) for d in self.drives):
            return CONSUMED  # an echo of what the drives send
        return None

    def _abort_bad_command(self, node_id: int, request: bytes) -> None:
        """Abort 0x05040001 naming the request's own index and sub-index (canopen's
        server would name those of the previous transfer)."""
        server = next(d.node.sdo for d in self.drives if d.node.id == node_id)
        server._index = int.from_bytes(request[1:3], "little")
        server._subindex = request[3]
        server.abort(0x05040001)

    def answer(self) -> None:
        """The drives' TPDOs for the SYNC just handled (after the step, in lockstep)."""
        p = self.plant
        with p._lock:
            self._snapshot = (p.state.wheel_angles(), p.state.wheel_speeds(p.cfg.platform.b))
            try:
                msgs = [m for d in self.drives for m in d.tpdo_messages()]
            finally:
                self._snapshot = None
        p._send(msgs)

    def tick(self, now: float) -> float:
        """Real-time: RPDO deadline monitoring; the next time to look again."""
        if self.plant.lockstep:
            return math.inf
        with self.plant._lock:
            for d in self.drives:
                d.check_deadline(now)
        return now + 0.005

    def inject_fault(self, wheel: int, code: DriveFault) -> None:
        self.drives[wheel].fault(*EMCY_OF.get(code, EMCY_OF[DriveFault.INTERNAL]))
        self.plant.motors[wheel].set_fault(code)

    def clear_fault(self, wheel: int) -> None:
        """The cause is gone: a fault reset (controlword bit 7 edge) now succeeds."""
        self.drives[wheel].fault_active = False

    def estop(self, active: bool) -> None:
        for d in self.drives:
            if active and d.state in (RTSO, SO, OE, QSA):
                d.fault(*EMCY_ESTOP, reaction=False)  # safe torque off: power off at once
            elif not active and d.error_code == EMCY_ESTOP[0]:
                d.fault_active = False

    def close(self) -> None:
        for d in self.drives:
            d.node.nmt.stop_heartbeat()
        self._plant_bus.join_tasks(1.0)  # before the caller shuts the bus down


# --- fault injection (hil_sim.faults) on the drives' own frames ----------------------------
STATUSWORD_FAULT = STATUS_BITS[FAULT] | 0x0200  # FAULT, remote
COB_BASES = tuple(range(0x080, 0x800, 0x080))  # EMCY, PDOs, SDO, NMT error control (+ node)


def fault_frame_ids(cfg) -> tuple[list[frozenset[int]], list[frozenset[int]], frozenset[int]]:
    """Per wheel: the frames of its feedback (TPDO1 + TPDO2: ``wN``, ``fb``) and every
    frame its drive sends (``silent``: EMCY, TPDOs, SDO answers, heartbeat); and the
    COB-IDs CANopen uses on this bus, which ``flood`` must not take for foreign."""
    wheel, silent = [], []
    for n in cfg.drives.node_ids:
        wheel.append(frozenset({0x180 + n, 0x280 + n}))
        silent.append(frozenset({0x080 + n, 0x180 + n, 0x280 + n, 0x380 + n, 0x480 + n,
                                 0x580 + n, 0x700 + n}))  # fmt: skip
    used = {0x000, SYNC_ID, 0x100, 0x700 + cfg.drives.cia402.master_node_id}
    used |= {base + n for base in COB_BASES for n in cfg.drives.node_ids}
    return wheel, silent, frozenset(used)


def rewrite_for_fault(msg: can.Message, kind: str, value: float, cfg) -> can.Message | None:
    """``range``: TPDO2's velocity actual 0x606C set to `value` rad/s at the wheel (in the
    drive's units); ``drive-fault``: TPDO1's statusword says FAULT (0x0208). CiA 402
    carries no fault code in these PDOs (it is in 0x603F and the EMCY): the code of the
    spec is not sent. None for other frames."""
    n = msg.arbitration_id & 0x7F
    if n not in cfg.drives.node_ids or msg.is_remote_frame:
        return None
    data = bytearray(msg.data)
    if kind == "range" and msg.arbitration_id == 0x280 + n and len(data) == 4:
        c = cfg.drives.cia402
        units = c.velocity_units_per_rev_s or float(c.counts_per_motor_rev)
        v = round(value * cfg.drives.gear_ratio / (2 * math.pi) * units)
        data[:] = max(-0x80000000, min(0x7FFFFFFF, v)).to_bytes(4, "little", signed=True)
    elif kind == "drive-fault" and msg.arbitration_id == 0x180 + n and len(data) >= 2:
        data[:2] = STATUSWORD_FAULT.to_bytes(2, "little")
    else:
        return None
    return can.Message(
        arbitration_id=msg.arbitration_id, data=data, is_extended_id=False,
        timestamp=msg.timestamp, channel=msg.channel,
    )  # fmt: skip

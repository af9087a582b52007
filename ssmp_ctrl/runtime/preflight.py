"""`ssmp check`: listen to the bus and ask the drives, enabling nothing.

The asking is the driver's (`Probe`: `drivers.generic.GenericProbe`, `drivers.cia402.
Cia402Probe`, `drivers.odrive.OdriveProbe`); here the rest of a pre-flight check: the
localization's rate, traffic nobody in the configuration sends, another controller
already driving the bus, the bus load seen, and the ID plan. Ready means `ssmp run`
can start now: every node answers without an error in a state it can be enabled
from, no other controller is on the bus, localization (when present) comes often
enough, and no ssmp frame collides with the drives' IDs.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import can

from drivers.base import NodeReport, PeriodMeter, Probe
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.busload import frame_bits
from ssmp_ctrl.protocol.frames import FrameError, LocPose, SsmpProtocol, protocol_for
from ssmp_ctrl.runtime.idplan import CANOPEN_HEARTBEAT, collisions, id_map

ASK_TIMEOUT_S = 1.0  # answers to the probe's requests


def make_probe(cfg: Config, protocol: SsmpProtocol) -> Probe:
    kind = cfg.drives.driver
    if kind == "cia402":
        from drivers.cia402 import Cia402Probe

        return Cia402Probe(cfg)
    if kind == "odrive":
        from drivers.odrive import OdriveProbe

        return OdriveProbe(cfg)
    from drivers.generic import GenericProbe

    return GenericProbe(cfg, protocol)


@dataclass
class CheckReport:
    driver: str
    nodes: list[NodeReport]
    listened_s: float
    frames: int  # received
    bits: int  # on the wire, without stuff bits
    bitrate: int | None
    localization_samples: int
    localization_period_s: float | None
    localization_limit_s: float
    foreign: dict[int, int] = field(default_factory=dict)  # CAN ID → frames
    other_controller: dict[str, int] = field(default_factory=dict)  # frame → count
    collisions: list[str] = field(default_factory=list)

    @property
    def localization_hz(self) -> float | None:
        p = self.localization_period_s
        return None if not p else 1.0 / p

    @property
    def problems(self) -> list[str]:
        out = [f"wheel {r.wheel + 1} (node {r.node_id}): {r.problem}" for r in self.nodes
               if not r.ready]  # fmt: skip
        if self.other_controller:
            seen = ", ".join(f"{k} ×{n}" for k, n in self.other_controller.items())
            out.append(f"another controller is driving this bus ({seen})")
        p = self.localization_period_s
        if self.localization_samples and (p is None or p > self.localization_limit_s):
            out.append(
                "localization too slow for safety.localization_timeout_s = "
                f"{self.localization_limit_s:g} s"
            )
        out += [f"ID plan: {c}" for c in self.collisions]
        return out

    @property
    def ready(self) -> bool:
        return not self.problems

    def lines(self) -> list[str]:
        """The report as printed by `ssmp check`."""
        out = [f"drives ({self.driver}):"]
        for r in self.nodes:
            head = f"  wheel {r.wheel + 1} node {r.node_id}: "
            if not r.answered:
                out.append(head + f"MISSING: {r.problem}")
                continue
            hb = r.heartbeat_period_s
            parts = [
                f"state {r.state or '?'}",
                r.identity or "identity unknown",
                f"errors {r.errors or 'none'}",
                f"heartbeat {'?' if hb is None else f'{hb * 1e3:.0f} ms'}",
            ]
            out.append(head + "; ".join(parts) + ("" if r.ready else f"  NOT READY: {r.problem}"))
        hz = self.localization_hz
        if self.localization_samples:
            rate = "?" if hz is None else f"{hz:.1f} Hz"
            out.append(f"localization: present, {rate} ({self.localization_samples} samples)")
        else:
            out.append("localization: absent (run would dead-reckon from 0,0,0)")
        if self.foreign:
            top = sorted(self.foreign.items(), key=lambda kv: -kv[1])[:8]
            ids = ", ".join(f"0x{i:03X} ×{n}" for i, n in top)
            more = f" and {len(self.foreign) - 8} more IDs" if len(self.foreign) > 8 else ""
            out.append(f"foreign traffic: {sum(self.foreign.values())} frames: {ids}{more}")
        else:
            out.append("foreign traffic: none")
        bps = self.bits / self.listened_s if self.listened_s > 0 else 0.0
        load = f", {100 * bps / self.bitrate:.1f} % of {self.bitrate} bit/s" if self.bitrate else ""
        out.append(
            f"bus load seen: {self.frames} frames in {self.listened_s:.2f} s, "
            f"{bps / 1e3:.1f} kbit/s without stuff bits{load}"
        )
        out.append("ID plan: " + ("; ".join(self.collisions) or "no collisions"))
        return out


class _Listener(can.Listener):
    def __init__(self, cfg: Config, protocol: SsmpProtocol, probe: Probe):
        self.protocol = protocol
        self.probe = probe
        self.lock = threading.Lock()
        self.frames = self.bits = 0
        self.loc = PeriodMeter()
        self.foreign: dict[int, int] = {}
        self.other: dict[str, int] = {}
        self.known = {e.frame_id for e in id_map(cfg)}
        f = cfg.frames
        controller = {f.sync: "SSMP_Sync", f.heartbeat: "SSMP_CtrlHeartbeat"}
        if cfg.drives.driver == "generic":
            controller |= {c.frame_id: c.message.name for c in protocol.torque}
        elif cfg.drives.driver == "cia402":
            hb = 0x700 + cfg.drives.cia402.master_node_id  # the ID plan's controller heartbeat
            controller |= {0x000: "CANopen NMT", 0x080: "CANopen SYNC", hb: CANOPEN_HEARTBEAT}
        self.controller = controller
        self.sent: set[tuple[int, bytes]] = set()  # our requests, so their echoes are not counted

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            return
        with self.lock:
            if (msg.arbitration_id, bytes(msg.data)) in self.sent and msg.is_remote_frame:
                return
            self.frames += 1
            self.bits += frame_bits(0 if msg.is_remote_frame else len(msg.data), stuffing=False)
            cid = msg.arbitration_id
            if self.probe.handle(msg):
                return
            name = self.controller.get(cid)
            if name is not None and not msg.is_remote_frame:
                self.other[name] = self.other.get(name, 0) + 1
                return
            if cid == self.protocol.loc_pose.frame_id:
                try:
                    if isinstance(self.protocol.decode(msg), LocPose):
                        self.loc.seen(msg.timestamp)
                except FrameError:
                    pass
            elif cid not in self.known or msg.is_extended_id:
                self.foreign[cid] = self.foreign.get(cid, 0) + 1


class _Tap:
    """The bus for the probe's requests; remembers them (udp_multicast echoes them)."""

    def __init__(self, bus: can.BusABC, listener: _Listener):
        self.bus, self.listener = bus, listener

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        with self.listener.lock:
            self.listener.sent.add((msg.arbitration_id, bytes(msg.data)))
        self.bus.send(msg, timeout)


def preflight(cfg: Config, bus: can.BusABC, listen_s: float = 1.0) -> CheckReport:
    """Listen `listen_s` (and at least until the drives answered or gave up)."""
    protocol = protocol_for(cfg)
    clashes = collisions(cfg)
    probe = make_probe(cfg, protocol)
    listener = _Listener(cfg, protocol, probe)
    start = time.monotonic()
    notifier = can.Notifier(bus, [listener], 0.02)
    try:
        probe.ask(_Tap(bus, listener), ASK_TIMEOUT_S)
        remaining = listen_s - (time.monotonic() - start)
        if remaining > 0:
            time.sleep(remaining)
        elapsed = time.monotonic() - start
    finally:
        notifier.stop(1.0)
    with listener.lock:
        own_echoes = {i for i, _ in listener.sent}
        for cid in own_echoes:  # SDO requests etc. come back on an echoing bus
            listener.foreign.pop(cid, None)
        return CheckReport(
            driver=cfg.drives.driver,
            nodes=probe.reports(),
            listened_s=elapsed,
            frames=listener.frames,
            bits=listener.bits,
            bitrate=cfg.bus.bitrate,
            localization_samples=listener.loc.count,
            localization_period_s=listener.loc.period_s,
            localization_limit_s=cfg.safety.localization_timeout_s,
            foreign=dict(listener.foreign),
            other_controller=dict(listener.other),
            collisions=clashes,
        )

"""Each motor driver's per-cycle encode and decode, and the bus load of its frame set.

(Not named drivers.py: bench/ is first on sys.path when a benchmark runs, and would
shadow the `drivers` package.)"""

from __future__ import annotations

import time

import can
import numpy as np
from common import Row, Settings, median_p99_us

from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol import busload
from ssmp_ctrl.protocol.frames import SsmpProtocol
from ssmp_ctrl.runtime.session import make_driver

GENERIC_PAIR_TARGET_US = 10.0  # issue 14: the generic driver's encode + decode per cycle
ODRIVE_PAIR_ISSUE_US = 4.6 + 2.2  # issue 14's figure for the odrive driver, on its day


def bench_drivers(s: Settings) -> list[Row]:
    """Each motor driver's per-cycle encode and decode, and the bus load of its frame set.

    Timed: `write` (four set-points, plus the CANopen SYNC for cia402) and `handle` of one
    answer of the four drives (generic: 4 SSMP_Feedback; cia402: TPDO1 + TPDO2 of each,
    layouts from the EDS mapping; odrive: 4 Get_Encoder_Estimates), the real drivers
    against a sink that only counts frames. Bus load (`ssmp_ctrl.protocol.busload.frame_bits`,
    worst-case stuffing), drives answering every cycle: per cycle the set-points, the
    SYNC(s) (cia402: CANopen SYNC and SSMP_Sync), one answer and LocPose + LocVelocity;
    at 10 Hz SSMP_CtrlHeartbeat and the drives' heartbeats (CiA 402: DLC 1, ODrive:
    DLC 8); odrive also with the encoder estimates at ODrive's default 10 ms."""
    import dataclasses
    import struct

    from drivers.cia402 import Cia402Driver
    from drivers.odrive import OdriveDriver, OdriveProtocol
    from ssmp_ctrl.protocol.frames import WheelFeedback

    class Sink:
        sent = 0

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            self.sent += 1

    def cfg_for(driver: str) -> Config:
        c = Config()
        return dataclasses.replace(c, drives=dataclasses.replace(c.drives, driver=driver))

    cfg, nodes = Config(), Config().drives.node_ids
    proto = SsmpProtocol(cfg.frames, nodes)
    generic = make_driver(cfg, Sink(), proto)
    fb = [proto.encode_feedback(WheelFeedback(w, 100, 1.5, 2.0, 1, 0, 1)) for w in range(4)]
    cia = Cia402Driver(cfg_for("cia402"), Sink())
    cia.use_eds_mapping()
    tp = []
    for n in nodes:
        tp.append(
            can.Message(
                arbitration_id=0x180 + n,
                data=struct.pack("<Hih", 0x1237, n, 12),
                is_extended_id=False,
            )
        )
        tp.append(
            can.Message(
                arbitration_id=0x280 + n, data=struct.pack("<i", 3000), is_extended_id=False
            )
        )
    for i in range(4):
        cia.handle(tp[2 * i], 0.0)
        cia.handle(tp[2 * i + 1], 0.0)  # statusword OPERATION ENABLED: write() sends 0x0F
    odrive, op = OdriveDriver(cfg_for("odrive"), Sink()), OdriveProtocol()
    for n in nodes:
        odrive.handle(op.heartbeat.message(n, 0, 8, 0, 0), 0.0)  # CLOSED_LOOP_CONTROL
    enc = [op.encoder.message(n, 1.25, 0.75) for n in nodes]
    tau, clock, rows = (12.5, 12.5, -3.25, -3.25), time.perf_counter_ns, []
    drivers = (("generic", generic, fb), ("cia402", cia, tp), ("odrive", odrive, enc))
    n = s.samples
    times = {name: (np.empty(n), np.empty(n)) for name, _, _ in drivers}

    def run(drv, answer, first: int, count: int, out=None) -> None:
        write, handle = drv.write, drv.handle
        for i in range(first, first + count):
            t0 = clock()
            write(tau, True)
            t1 = clock()
            for msg in answer:
                handle(msg, i * 0.002)
            t2 = clock()
            if out is not None:
                out[0][i], out[1][i] = t1 - t0, t2 - t1

    for _, drv, answer in drivers:
        run(drv, answer, -s.warmup, s.warmup)
    for start in range(0, n, s.block):  # interleaved, so that a drift of the load hits all
        for name, drv, answer in drivers:
            run(drv, answer, start, min(s.block, n - start), times[name])
    pair = {}
    for name, drv, answer in drivers:
        w_ns, h_ns = times[name]
        pair[name] = float(np.median(w_ns) + np.median(h_ns)) / 1e3
        sent = drv.bus.sent // (n + s.warmup)  # type: ignore[attr-defined]
        for what, a, note in (
            ("encode (write)", w_ns, f"{sent} frames built and sent to a sink"),
            ("decode (handle)", h_ns, f"{len(answer)} frames: one answer of the 4 drives"),
        ):
            med, p99 = median_p99_us(a)
            rows.append((f"driver {name}: {what}, median", med, "µs", f"p99 {p99:.1f} µs; {note}"))
    met = "met" if pair["generic"] <= GENERIC_PAIR_TARGET_US else "missed"
    rows.append((
        "driver generic: encode + decode, medians", pair["generic"], "µs",
        f"target ≤ {GENERIC_PAIR_TARGET_US:g} µs: {met}",
    ))  # fmt: skip
    rows.append((
        "driver generic / odrive: encode + decode", pair["generic"] / pair["odrive"], "x",
        f"same run, interleaved; issue 14's figures: {GENERIC_PAIR_TARGET_US:g} µs was "
        f"{GENERIC_PAIR_TARGET_US / ODRIVE_PAIR_ISSUE_US:.2f}× the odrive pair then "
        f"({ODRIVE_PAIR_ISSUE_US:g} µs)",
    ))  # fmt: skip
    bits = busload.frame_bits
    loc = [proto.loc_pose.length, proto.loc_velocity.length]
    sync, hb = proto.sync.length, proto.heartbeat.length
    sets = {  # DLCs: (per cycle, at 10 Hz)
        "generic": (
            [proto.torque[0].length] * 4 + [sync] + [proto.feedback[0].length] * 4 + loc,
            [hb],
        ),
        "cia402": ([4] * 4 + [0, sync] + [8, 4] * 4 + loc, [hb] + [1] * 4),
        "odrive": ([8] * 4 + [sync] + [8] * 4 + loc, [hb] + [8] * 4),
    }
    for rate in (500.0, 1000.0):
        for name, (cycle, slow) in sets.items():
            bps = sum(map(bits, cycle)) * rate + sum(map(bits, slow)) * 10.0
            for bitrate in (500_000, 1_000_000):
                rows.append((
                    f"bus load {name} {rate:g} Hz at {bitrate // 1000} kbit/s",
                    100 * busload.load(bps, bitrate), "%",
                    f"{len(cycle)} frames/cycle + {len(slow)} at 10 Hz: {bps / 1e3:.1f} kbit/s",
                ))  # fmt: skip
        cycle, slow = sets["odrive"]
        bps = (sum(map(bits, cycle)) - 4 * bits(8)) * rate + 4 * bits(8) * 100.0
        bps += sum(map(bits, slow)) * 10.0
        rows.append((
            f"bus load odrive {rate:g} Hz at 500 kbit/s, encoder 10 ms",
            100 * busload.load(bps, 500_000), "%", f"{bps / 1e3:.1f} kbit/s",
        ))  # fmt: skip
    return rows

"""Bus load of the frame set of dbc/ssmp.dbc, computed by `ssmp_ctrl.protocol.busload`."""

from __future__ import annotations

from common import Row, Settings

from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol import busload
from ssmp_ctrl.protocol.frames import SsmpProtocol


def bench_bus_load(s: Settings) -> list[Row]:
    """Bus load of the frame set of dbc/ssmp.dbc, computed by `ssmp_ctrl.protocol.busload`.

    Drives and pose source answering once per cycle (as the issue assumes and lockstep
    does), at 500 Hz and 1 kHz on 500 kbit/s and 1 Mbit/s; and 1 kHz with feedback and
    localization at 500 Hz (sil.feedback_rate_hz, sil.localization_rate_hz)."""
    cfg = Config()
    p = SsmpProtocol(cfg.frames, cfg.drives.node_ids)
    per_cycle = busload.cycle_bits(p)
    hb = busload.frame_bits(p.heartbeat.length)
    cases: list[tuple[float, int, float | None, float | None]] = [
        (500.0, 500_000, None, None),
        (500.0, 1_000_000, None, None),
        (1000.0, 500_000, None, None),
        (1000.0, 1_000_000, None, None),
        (1000.0, 1_000_000, 500.0, 500.0),
    ]
    rows: list[Row] = []
    for rate, bitrate, fb, loc in cases:
        bps = busload.bits_per_second(p, rate, fb, loc)
        plain = busload.bits_per_second(p, rate, fb, loc, stuffing=False)
        pct = 100 * busload.load(bps, bitrate)
        name = f"bus load {rate:g} Hz at {bitrate // 1000} kbit/s"
        what = f"{per_cycle} bits/cycle + heartbeat {hb} bits at 10 Hz"
        if fb is not None:
            name += f", answers at {fb:g} Hz"
            what = f"feedback {fb:g} Hz, localization {loc:g} Hz (sil.*_rate_hz)"
        note = (
            f"worst-case stuffing; {what} = {bps / 1e3:.1f} kbit/s; "
            f"no stuffing {100 * busload.load(plain, bitrate):.1f}%"
            + ("; DOES NOT FIT" if pct > 100 else "")
        )
        rows.append((name, pct, "%", note))
    return rows


# issue 14's targets: packed ≤ 80 % at 1 kHz on 1 Mbit/s; fd ≤ 40 % at 1 / 5 Mbit/s
FRAME_SET_TARGETS = {"packed": (1e6, None, 0.80), "fd": (1e6, 5e6, 0.40)}


def bench_frame_set_load(s: Settings) -> list[Row]:
    """Bus load of the packed and fd frame sets (dbc/ssmp-packed.dbc, dbc/ssmp-fd.dbc) at
    1 kHz, computed by `busload.bus_load` (worst-case stuffing, answers every cycle)."""
    rows: list[Row] = []
    for name, (bitrate, data, target) in FRAME_SET_TARGETS.items():
        p = SsmpProtocol(frame_set=name)
        load = busload.bus_load(p, 1000.0, bitrate, data)
        plain = busload.bus_load(p, 1000.0, bitrate, data, stuffing=False)
        rates = f"{bitrate / 1e6:g}" + (f" / {data / 1e6:g}" if data else "") + " Mbit/s"
        met = "met" if load <= target else "missed"
        note = (
            f"target ≤ {100 * target:g} %: {met}; {len(p.torque) + 1 + len(p.feedback) + 2} "
            f"frames/cycle"
            + (f" + {len(p.status)} status every 10th" if p.status else "")
            + f"; no stuffing {100 * plain:.1f} %"
        )
        rows.append((f"bus load {name} set 1 kHz at {rates}", 100 * load, "%", note))
    return rows

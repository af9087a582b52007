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

"""`ssmp send-path FILE` and `ssmp teleop`: senders to a controller's `--reference` source.

Both speak the one message format of `ssmp_ctrl.runtime.live_source` (JSON datagrams).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import socket
import sys
import time
from pathlib import Path

from ssmp_ctrl.errors import InputError


def add_arguments(name: str, p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--to",
        required=True,
        metavar="SOURCE",
        help="the controller's --reference: udp:PORT, udp:HOST:PORT or unix:PATH",
    )
    if name == "send-path":
        p.add_argument("file", type=Path, help="CSV with a header t,x,y or t,x,y,phi (s, m, rad)")
        p.add_argument(
            "--every",
            type=float,
            metavar="S",
            help="send it again every S seconds (each send restarts the path from its first row)",
        )
        p.add_argument("--count", type=int, default=1, help="how many times to send (with --every)")
        p.add_argument("--stop", action="store_true", help="send a stop message instead of a path")
        return
    p.add_argument(
        "--stdin",
        action="store_true",
        help="read lines `V OMEGA [SECONDS]` from stdin instead of keys; at its end the "
        "stream goes silent (the controller's cmd timeout brings the reference to rest)",
    )
    p.add_argument("--rate", type=float, default=20.0, help="messages per second (default 20)")
    p.add_argument("--step-v", type=float, default=0.1, help="m/s per key press (default 0.1)")
    p.add_argument("--step-omega", type=float, default=0.1, help="rad/s per key (default 0.1)")
    p.add_argument("--max-v", type=float, default=1.0, help="|v| limit, m/s (default 1)")
    p.add_argument("--max-omega", type=float, default=1.0, help="|ω| limit, rad/s (default 1)")


def run(name: str, args: argparse.Namespace) -> int:
    from ssmp_ctrl.runtime.live_source import parse_address

    with _Sender(parse_address(args.to)) as send:
        if name == "send-path":
            return _send_path(args, send)
        return _teleop_stdin(args, send) if args.stdin else _teleop_keys(args, send)


class _Sender:
    """A datagram socket aimed at the controller's source."""

    def __init__(self, address):
        family = socket.AF_UNIX if address.kind == "unix" else socket.AF_INET
        self.target = address.host if address.kind == "unix" else (address.host, address.port)
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sent = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.sock.close()

    def __call__(self, update) -> None:
        from ssmp_ctrl.runtime.live_source import encode

        try:
            self.sock.sendto(encode(update), self.target)
        except OSError as exc:
            raise InputError(f"cannot send to {self.target}: {exc.strerror}") from None
        self.sent += 1


def read_waypoints(path: Path) -> list[tuple[float, ...]]:
    """Rows (t, x, y) or (t, x, y, phi) of a CSV with a header; one-line errors."""
    try:
        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read: {exc}") from None
    if not rows or not {"t", "x", "y"} <= set(rows[0]):
        raise InputError(f"{path}: needs a header with columns t,x,y (and optionally phi)")
    cols = ("t", "x", "y", "phi") if "phi" in rows[0] else ("t", "x", "y")
    try:
        return [tuple(float(r[c]) for c in cols) for r in rows]
    except (TypeError, ValueError):
        raise InputError(f"{path}: {', '.join(cols)} must be numbers") from None


def _send_path(args: argparse.Namespace, send) -> int:
    from ssmp_ctrl.core.live import PathUpdate, StopUpdate, WaypointPath, parse_points
    from ssmp_ctrl.params import LiveReference

    if args.stop:
        send(StopUpdate())
        print("sent: stop")
        return 0
    points = read_waypoints(args.file)
    # the controller's own checks, before anything is sent
    WaypointPath(parse_points(points), 0.0, LiveReference(), 0.0)
    update = PathUpdate(tuple(points))
    count = args.count if args.every else 1
    for i in range(count):
        if i:
            time.sleep(args.every)
        send(update)
    print(f"sent: {len(points)} waypoints from {args.file} to {args.to} ({send.sent}×)")
    return 0


def _clip(v: float, limit: float) -> float:
    return max(-limit, min(limit, v))


def _teleop_stdin(args: argparse.Namespace, send) -> int:
    """Lines `V OMEGA [SECONDS]`: each holds its command (sent at --rate) for SECONDS,
    or until the next line arrives when SECONDS is absent."""
    from ssmp_ctrl.core.live import TwistUpdate

    period = 1.0 / args.rate
    for n, line in enumerate(sys.stdin, 1):
        words = line.split("#")[0].split()
        if not words:
            continue
        try:
            values = [float(w) for w in words]
        except ValueError:
            raise InputError(f"stdin line {n}: expected V OMEGA [SECONDS]") from None
        if len(values) not in (2, 3):
            raise InputError(f"stdin line {n}: expected V OMEGA [SECONDS]")
        update = TwistUpdate(_clip(values[0], args.max_v), _clip(values[1], args.max_omega))
        if len(values) == 2:
            send(update)
            continue
        end = time.monotonic() + values[2]
        while time.monotonic() < end:
            send(update)
            time.sleep(min(period, max(0.0, end - time.monotonic())))
    print(f"teleop: {send.sent} twists sent; silent now", file=sys.stderr)
    return 0


KEYS = """keys: w/s faster/slower, a/d turn left/right, space or k stop, q quit"""


def _teleop_keys(args: argparse.Namespace, send) -> int:
    """Keys on a terminal, as teleop_twist_keyboard: the command is re-sent at --rate."""
    import select
    import termios
    import tty

    from ssmp_ctrl.core.live import StopUpdate, TwistUpdate

    if not sys.stdin.isatty():
        raise InputError("teleop: stdin is not a terminal (use --stdin for lines V OMEGA)")
    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    v = w = 0.0
    print(KEYS, file=sys.stderr)
    try:
        tty.setcbreak(fd)
        while True:
            ready, _, _ = select.select([sys.stdin], [], [], 1.0 / args.rate)
            if ready:
                key = sys.stdin.read(1)
                if key == "q":
                    break
                v += {"w": args.step_v, "s": -args.step_v}.get(key, 0.0)
                w += {"a": args.step_omega, "d": -args.step_omega}.get(key, 0.0)
                if key in (" ", "k"):
                    v = w = 0.0
                v, w = _clip(v, args.max_v), _clip(w, args.max_omega)
                print(f"\rv {v:+.2f} m/s  ω {w:+.2f} rad/s   ", end="", file=sys.stderr)
            send(TwistUpdate(v, w))
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)
        with contextlib.suppress(InputError):
            send(StopUpdate())
        print(file=sys.stderr)
    return 0

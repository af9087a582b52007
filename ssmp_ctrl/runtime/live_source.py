"""Reference sources the real-time loop reads without blocking, and their one message format.

Transport: one JSON object per datagram, UTF-8, over UDP (``udp:PORT`` binds
127.0.0.1:PORT, ``udp:HOST:PORT`` another local address) or a local datagram socket
(``unix:PATH``). Messages (`"ssmp"` is the format version, 1):

    {"ssmp": 1, "type": "path",  "points": [[t, x, y], ...]}        t s, x y m
    {"ssmp": 1, "type": "path",  "points": [[t, x, y, phi], ...]}   phi rad
    {"ssmp": 1, "type": "twist", "v": 0.5, "omega": 0.2}            m/s, rad/s
    {"ssmp": 1, "type": "stop"}

A path's times count from its first point, which is where it takes over (blended in
from the current desired state, `ssmp_ctrl.core.live`). A stream that goes silent is
brought to rest: a path decelerates along itself, a twist is zeroed after
`cmd_timeout_s`. `poll()` drains what has arrived (at most `MAX_DRAIN` datagrams) and
never waits; of one cycle's batch only the last update is applied (it supersedes the
others), all are counted.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ssmp_ctrl.core.live import LiveTrajectory, PathUpdate, StopUpdate, TwistUpdate, Update
from ssmp_ctrl.errors import InputError

FORMAT_VERSION = 1
MAX_DRAIN = 64  # datagrams read per cycle at most
MAX_DATAGRAM = 65507


class MessageError(InputError):
    """A reference message that does not follow the format; one line."""


def encode(update: Update) -> bytes:
    """The datagram of one update."""
    if isinstance(update, PathUpdate):
        body = {"type": "path", "points": [list(p) for p in update.points]}
    elif isinstance(update, TwistUpdate):
        body = {"type": "twist", "v": update.v_mps, "omega": update.omega_rad_s}
    else:
        body = {"type": "stop"}
    data = json.dumps({"ssmp": FORMAT_VERSION, **body}, separators=(",", ":")).encode()
    if len(data) > MAX_DATAGRAM:
        raise MessageError(f"message of {len(data)} bytes: more than a datagram holds")
    return data


def decode(data: bytes) -> Update:
    """One datagram → an update, or `MessageError`."""
    try:
        msg = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MessageError(f"not a JSON message: {exc}") from None
    if not isinstance(msg, dict) or msg.get("ssmp") != FORMAT_VERSION:
        raise MessageError(f'not an ssmp message (needs "ssmp": {FORMAT_VERSION})')
    kind = msg.get("type")
    if kind == "twist":
        v, w = msg.get("v"), msg.get("omega")
        if not all(isinstance(a, int | float) and math.isfinite(a) for a in (v, w)):
            raise MessageError("twist: v and omega must be finite numbers")
        return TwistUpdate(float(v), float(w))
    if kind == "path":
        points = msg.get("points")
        if not isinstance(points, list) or not all(isinstance(p, list) for p in points):
            raise MessageError("path: points must be a list of [t, x, y] or [t, x, y, phi]")
        return PathUpdate(tuple(tuple(p) for p in points))
    if kind == "stop":
        return StopUpdate()
    raise MessageError(f"unknown message type {kind!r} (path, twist, stop)")


@dataclass(frozen=True)
class Address:
    """Where a reference source listens: ("udp", host, port) or ("unix", path, 0)."""

    kind: str
    host: str
    port: int = 0

    def __str__(self) -> str:
        return f"udp:{self.host}:{self.port}" if self.kind == "udp" else f"unix:{self.host}"


def parse_address(text: str) -> Address:
    """``udp:PORT``, ``udp:HOST:PORT`` or ``unix:PATH`` → an `Address`."""
    kind, _, rest = text.partition(":")
    if kind == "unix" and rest:
        return Address("unix", rest)
    if kind == "udp" and rest:
        host, _, port = rest.rpartition(":")
        try:
            number = int(port)
        except ValueError:
            number = -1
        if 0 < number < 65536:
            return Address("udp", host or "127.0.0.1", number)
    raise InputError(f"reference source {text!r}: expected udp:PORT, udp:HOST:PORT or unix:PATH")


class SocketSource:
    """Non-blocking datagram reader on a bound socket."""

    def __init__(self, address: Address):
        self.address = address
        self.received = 0
        self.malformed = 0
        self.last_error: str | None = None
        if address.kind == "unix":
            with contextlib.suppress(FileNotFoundError):
                os.unlink(address.host)
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            target: object = address.host
        else:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            target = (address.host, address.port)
        try:
            self.sock.bind(target)
        except OSError as exc:
            self.sock.close()
            raise InputError(f"reference source {address}: cannot bind: {exc.strerror}") from None
        self.sock.setblocking(False)

    def poll(self) -> list[Update]:
        out: list[Update] = []
        for _ in range(MAX_DRAIN):
            try:
                data = self.sock.recv(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            self.received += 1
            try:
                out.append(decode(data))
            except MessageError as exc:
                self.malformed += 1
                self.last_error = str(exc)
        return out

    def close(self) -> None:
        self.sock.close()
        if self.address.kind == "unix":
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.address.host)


class ScriptedSource:
    """Updates at given loop times (lockstep tests, the recorded updates of a run)."""

    def __init__(self, script: Sequence[tuple[float, Update]]):
        self._script = sorted(script, key=lambda e: e[0])
        self._i = 0
        self.received = 0
        self.malformed = 0
        self.last_error: str | None = None
        self.t = 0.0  # set by `LiveFeed` before each poll

    def poll(self) -> list[Update]:
        out = []
        while self._i < len(self._script) and self._script[self._i][0] <= self.t + 1e-9:
            out.append(self._script[self._i][1])
            self._i += 1
        self.received += len(out)
        return out

    def close(self) -> None:
        pass


class LiveFeed:
    """Called by the cycle at each boundary, before the controller step: poll the
    source, apply the newest update, apply the time-outs."""

    def __init__(self, source, trajectory: LiveTrajectory):
        self.source = source
        self.trajectory = trajectory
        self.applied: list[tuple[float, Update]] = []  # what `replay --check` re-applies

    def __call__(self, t: float) -> None:
        if isinstance(self.source, ScriptedSource):
            self.source.t = t
        updates = self.source.poll()
        if updates:
            last = updates[-1]
            if self.trajectory.apply(last, t):
                self.applied.append((t, last))
        self.trajectory.tick(t)

    def summary(self) -> dict:
        s = self.trajectory.stats
        return {
            "source": str(getattr(self.source, "address", "scripted")),
            "received": self.source.received,
            "malformed": self.source.malformed,
            "paths": s.paths,
            "twists": s.twists,
            "stops": s.stops,
            "rejected": s.rejected,
            "timeouts": s.timeouts,
            "last_error": s.last_error or self.source.last_error,
            "final_mode": s.mode,
        }


def write_updates(path: Path, applied: Sequence[tuple[float, Update]]) -> None:
    """references.jsonl: one applied update a line, with the loop time it took effect."""
    with path.open("w") as fh:
        for t, u in applied:
            fh.write(json.dumps({"t": t, "msg": json.loads(encode(u))}) + "\n")


def read_updates(path: Path) -> list[tuple[float, Update]]:
    out = []
    for line in path.read_text().splitlines():
        rec = json.loads(line)
        out.append((float(rec["t"]), decode(json.dumps(rec["msg"]).encode())))
    return out

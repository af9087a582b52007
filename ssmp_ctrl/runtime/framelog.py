"""Recording every frame both ways through python-can's writers, off the hot path.

The writer is chosen by suffix as python-can does (``.log`` candump, ``.asc``,
``.blf``…). During a cycle `rx` and `tx` only keep a reference or a snapshot (a sent
message may be reused by its driver); `write_cycle`, called by the loop in the slack
after the cycle's last send and after its compute time is taken, formats them through
the writer into a large in-memory buffer, and hands that buffer to the OS at most
`flush_interval_s` (50 ms) after the oldest unflushed frame. So a run killed by SIGKILL
leaves a text log readable up to its last flush, whole lines only. (No writer thread:
under the GIL a thread formatting frames would delay the loop itself.) BLF keeps
python-can's own container buffering: readable after a clean stop only.

Each cycle's batch is written in timestamp order, so the log is in timestamp order as
far as the cycles are: a frame that arrived while a cycle computed is read, and written,
with the next cycle (`replay --check` needs each frame with the cycle that read it), so
it can precede the previous cycle's last sent frames by at most that cycle's compute
time. Every frame carries the bus's channel. The times of an `.asc` log are relative
to its first frame throughout: a frame stamped before it (none, unless a flood left the
receive queue full) is written at that time and counted in `clamped`.
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import can
from can.io.logger import MESSAGE_WRITERS

from ssmp_ctrl.errors import SsmpError
from ssmp_ctrl.params import ConfigError

# python-can formats that keep each frame's direction, which `replay --check` needs.
SUFFIXES = (".log", ".asc", ".blf")
TEXT_SUFFIXES = (".log", ".asc")
FLUSH_INTERVAL_S = 0.05
_HEADS = 4096  # `.log`: line prefixes kept, one per (ID, ext, fd, brs)
_BUFFER_BYTES = 1 << 20  # more than 100 ms of frames at 1 kHz (~25 kB), so only flush() writes


def check_log_path(path: Path) -> None:
    """Raise `ConfigError` for a log format that would lose the frames' direction."""
    if path.suffix.lower() not in SUFFIXES:
        formats = ", ".join(SUFFIXES)
        raise ConfigError(f"{path}: a frame log is {formats} (formats that keep the direction)")
    if path.parent != Path() and not path.parent.is_dir():
        raise ConfigError(f"{path}: no directory {path.parent} to write the frame log in")
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, not a frame log")


class FrameLogError(SsmpError):
    """The frame log cannot be written (a full disk, a missing directory); one line."""


class FrameLog:
    """Keep `rx`/`tx` frames during a cycle; `write_cycle` formats them, flushing on a timer.

    A write that fails (OSError) raises `FrameLogError` once and leaves the log off:
    `error` says why, and the frames after it are not kept."""

    def __init__(
        self, path: Path, channel: str = "can0", flush_interval_s: float = FLUSH_INTERVAL_S
    ):
        check_log_path(path)
        self.path = path
        self.channel = _writable_channel(path, channel)
        self.flush_interval_s = flush_interval_s
        self.error: str | None = None
        self._file = None
        try:
            suffix = path.suffix.lower()
            if suffix in TEXT_SUFFIXES:
                self._file = path.open("w", buffering=_BUFFER_BYTES, encoding="utf-8")
                self._writer = MESSAGE_WRITERS[suffix](file=self._file)
            else:
                self._writer = can.Logger(str(path))
        except OSError as exc:
            raise FrameLogError(f"{path}: cannot write the frame log: {_why(exc)}") from None
        # received messages (fresh objects) or snapshots of sent ones:
        # (timestamp, arbitration_id, data, is_extended_id, is_fd, bitrate_switch)
        self._pending: list[can.Message | tuple] = []
        self._scratch = can.Message(is_rx=False, channel=self.channel)  # formats the snapshots
        self._unflushed_since: float | None = None  # monotonic time of the oldest unflushed
        self._closed = False
        # `.log`: formatted by `_write_candump` (the channel as CanutilsLogWriter names it)
        self._candump = path.suffix.lower() == ".log"
        ch = self.channel if self.channel is not None else "vcan0"
        self._candump_channel = f"can{ch}" if ch.isdigit() else ch
        self._heads: dict[tuple, str] = {}  # `.log`: (ID, ext, fd, brs) → its line's middle
        self._first_s: float | None = None  # timestamp of the first frame written
        self.clamped = 0  # frames stamped before the first one, written at its time
        self.flushes = 0

    def rx(self, msg: can.Message) -> None:
        if self.error is None:
            self._pending.append(msg)

    def tx(self, msg: can.Message, timestamp: float) -> None:
        if self.error is None:
            self._pending.append(
                (timestamp, msg.arbitration_id, bytes(msg.data), msg.is_extended_id,
                 msg.is_fd, msg.bitrate_switch)
            )  # fmt: skip

    def write_cycle(self, now_s: float | None = None) -> None:
        """Format what the cycle collected (in timestamp order); flush if the oldest
        unflushed frame is due."""
        if self.error is not None:
            return
        now_s = time.monotonic() if now_s is None else now_s
        pending = self._pending
        try:
            if pending:
                pending.sort(key=_stamp)
                write, scratch = self._writer.on_message_received, self._scratch
                channel = self.channel
                if self._first_s is None:
                    self._first_s = _stamp(pending[0])
                first = self._first_s
                if self._candump:
                    self._write_candump(pending, first)
                    pending = ()
                for item in pending:
                    if isinstance(item, tuple):
                        m = scratch
                        (m.timestamp, m.arbitration_id, m.data, m.is_extended_id,
                         m.is_fd, m.bitrate_switch) = item  # fmt: skip
                        m.dlc = len(m.data)
                    else:
                        m = item
                        m.is_rx = True
                        m.channel = channel
                    if m.timestamp < first:
                        m.timestamp = first
                        self.clamped += 1
                    write(m)
                if self._unflushed_since is None:
                    self._unflushed_since = now_s
            if (
                self._unflushed_since is not None
                and now_s - self._unflushed_since >= self.flush_interval_s
            ):
                self._flush()
        except OSError as exc:
            self.error = f"{self.path}: cannot write the frame log: {_why(exc)}"
            raise FrameLogError(self.error) from None
        finally:
            self._pending.clear()

    def _write_candump(self, pending: list, first: float) -> None:
        """`.log`: the lines python-can's CanutilsLogWriter writes (``(t) channel
        ID#DATA R|T``, FD as ``ID##<flags>DATA``, a time before the first frame's at the
        first frame's), formatted here in one pass and written at once: a third of the
        writer's cost per frame. Error and remote frames go through the writer itself."""
        writer, out, channel, heads = self._writer, [], self._candump_channel, self._heads
        if writer.last_timestamp is None:  # the writer's first-frame time, as it sets it
            writer.last_timestamp = first or 0.0
        first = writer.last_timestamp
        for item in pending:
            if isinstance(item, tuple):
                ts, aid, data, ext, fd, brs = item
                eol = " T\n"
            else:
                item.is_rx = True
                item.channel = self.channel
                if item.is_error_frame or item.is_remote_frame or item.error_state_indicator:
                    if out:
                        self._file.write("".join(out))
                        out.clear()
                    if item.timestamp < first:
                        self.clamped += 1
                    writer.on_message_received(item)
                    continue
                ts, aid, data = item.timestamp, item.arbitration_id, item.data
                ext, fd, brs, eol = item.is_extended_id, item.is_fd, item.bitrate_switch, " R\n"
            if ts < first:
                ts = first
                self.clamped += 1
            key = (aid, ext, fd, brs)
            head = heads.get(key)
            if head is None:  # ") channel ID#", FD "ID##<flags>": once per kind of frame
                head = f"{aid:08X}#" if ext else f"{aid:03X}#"
                if fd:
                    head += "#1" if brs else "#0"
                head = f") {channel} {head}"
                if len(heads) < _HEADS:  # a flood of foreign IDs: formatted, not kept
                    heads[key] = head
            out.append(f"({ts:f}{head}{data.hex().upper()}{eol}")
        if out:
            self._file.write("".join(out))

    def flush(self) -> None:
        """Hand everything written so far to the OS."""
        if self.error is not None:
            return
        try:
            self._flush()
        except OSError as exc:
            self.error = f"{self.path}: cannot write the frame log: {_why(exc)}"
            raise FrameLogError(self.error) from None

    def _flush(self) -> None:
        if self._file is not None:
            self._file.flush()
        self._unflushed_since = None
        self.flushes += 1

    def close(self) -> None:
        """Write what is left and close; never raises (a failure is kept in `error`)."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(FrameLogError):
            self.write_cycle()
            self.flush()
        try:
            self._writer.stop()
        except OSError as exc:
            if self.error is None:
                self.error = f"{self.path}: cannot write the frame log: {_why(exc)}"


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


def _stamp(item: can.Message | tuple) -> float:
    return item[0] if isinstance(item, tuple) else item.timestamp


def _writable_channel(path: Path, channel: str) -> str | None:
    """The channel as the format can hold it: .asc and .blf number channels (python-can
    takes the name's trailing digits, can0 → 1); a name whose number does not fit a
    BLF channel (16 bits) is left to the writer's default channel 1."""
    if path.suffix.lower() in (".asc", ".blf"):
        number = can.util.channel2int(channel)
        if number is None or not 0 <= number < 0xFFFF:
            return None
    return channel

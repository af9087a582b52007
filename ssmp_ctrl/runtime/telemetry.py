"""A bounded, non-blocking channel from the real-time loop to observer processes.

The loop writes one fixed-size record per RUNNING cycle into a ring of `SLOTS` slots
in a memory-mapped file (``/dev/shm`` where it exists): a `struct.pack_into`, no lock,
no system call, no allocation to speak of. Readers in other processes (the ROS 2
bridge, the Foxglove live view) map the same file and read what is new; a reader that
falls more than `SLOTS` records behind loses the oldest (they are overwritten), and
counts them. Nothing a reader does can block or slow the writer. Each slot carries its
sequence number before and after its data (a seqlock), so a slot overwritten while
being read is detected and dropped, never returned torn.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import struct
import tempfile
from pathlib import Path

FIELDS = (
    "t_s", "x_m", "y_m", "phi_rad", "v_mps", "v_lat_mps", "omega_rad_s",
    "x_d_m", "y_d_m", "phi_d_rad", "v_d_mps", "omega_d_rad_s",
    "e_x_m", "e_y_m", "e_phi_rad",
    "tau1_Nm", "tau2_Nm", "tau3_Nm", "tau4_Nm",
    "angle1_rad", "angle2_rad", "angle3_rad", "angle4_rad",
    "speed1_rad_s", "speed2_rad_s", "speed3_rad_s", "speed4_rad_s",
    "state", "cycles", "overruns", "frames_in", "frames_out", "saturated", "wall_time_s",
)  # fmt: skip
SLOTS = 1024
_HEAD = struct.Struct("<qqq")  # records written, closed flag, fields per record
_SEQ = struct.Struct("<q")
_DATA = struct.Struct("<" + "d" * len(FIELDS))
_SLOT = _SEQ.size + _DATA.size + _SEQ.size
_SIZE = _HEAD.size + SLOTS * _SLOT


def _slot(k: int) -> int:
    return _HEAD.size + (k % SLOTS) * _SLOT


class TelemetryWriter:
    """The loop's end: creates the ring file; `path` is what readers are given."""

    def __init__(self, directory: str | None = None):
        directory = directory or ("/dev/shm" if os.path.isdir("/dev/shm") else None)
        fd, name = tempfile.mkstemp(prefix="ssmp-telemetry-", dir=directory)
        self.path = Path(name)
        os.ftruncate(fd, _SIZE)
        self._map = mmap.mmap(fd, _SIZE)
        os.close(fd)
        _HEAD.pack_into(self._map, 0, 0, 0, len(FIELDS))
        self.written = 0

    def write(self, values) -> None:
        k = self.written
        off = _slot(k)
        _SEQ.pack_into(self._map, off, -1)
        _DATA.pack_into(self._map, off + _SEQ.size, *values)
        _SEQ.pack_into(self._map, off + _SEQ.size + _DATA.size, k)
        _SEQ.pack_into(self._map, off, k)
        self.written = k + 1
        _SEQ.pack_into(self._map, 0, self.written)

    def close(self) -> None:
        """Tell the readers the run has ended (a reader started later still reads it all)."""
        if self._map.closed:
            return
        _HEAD.pack_into(self._map, 0, self.written, 1, len(FIELDS))
        self._map.close()

    def remove(self) -> None:
        """Remove the file once no reader is to open it (mapped readers keep theirs)."""
        self.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()


class TelemetryReader:
    """An observer's end: `read_new()` returns the records written since the last call."""

    def __init__(self, path: str | Path):
        with open(path, "rb") as fh:
            self._map = mmap.mmap(fh.fileno(), _SIZE, access=mmap.ACCESS_READ)
        _, _, n = _HEAD.unpack_from(self._map, 0)
        if n != len(FIELDS):
            raise ValueError(f"{path}: {n} fields a record, expected {len(FIELDS)}")
        self.next = 0
        self.dropped = 0

    @property
    def closed(self) -> bool:
        return bool(_HEAD.unpack_from(self._map, 0)[1])

    def read_new(self) -> list[dict[str, float]]:
        head = _SEQ.unpack_from(self._map, 0)[0]
        start = max(self.next, head - SLOTS + 1)
        self.dropped += start - self.next
        out = []
        for k in range(start, head):
            off = _slot(k)
            before = _SEQ.unpack_from(self._map, off)[0]
            values = _DATA.unpack_from(self._map, off + _SEQ.size)
            after = _SEQ.unpack_from(self._map, off + _SEQ.size + _DATA.size)[0]
            if before == after == k and _SEQ.unpack_from(self._map, off)[0] == k:
                out.append(dict(zip(FIELDS, values)))
            else:
                self.dropped += 1  # overwritten while read
        self.next = head
        return out

    def close(self) -> None:
        self._map.close()


class PublishingSeries:
    """A run's time series (any with `append`), also written to a telemetry ring cycle
    by cycle; everything else is the wrapped series'. `loop` is set once it exists."""

    def __init__(self, inner, writer: TelemetryWriter, driver, clock, loop=None):
        self.inner, self.writer, self.driver, self.clock, self.loop = (
            inner, writer, driver, clock, loop,
        )  # fmt: skip
        self.wheel_radius_m = inner.wheel_radius_m
        self._last = None

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def __len__(self) -> int:
        return len(self.inner)

    def append(self, t, m, out) -> None:
        self.inner.append(t, m, out)
        r, d, e, s = self.wheel_radius_m, out.desired, out.error, self.loop.stats
        wheels = self.driver.wheels
        self._last = (t, m, d)
        self.writer.write(
            (t, m.x, m.y, m.phi, r * m.eta[0], r * m.eta[2], r * m.eta[1],
             d.x, d.y, d.phi, d.v, d.omega, e.e_x, e.e_y, e.e_phi, *out.tau,
             *(w.angle_rad for w in wheels), *(w.speed_rad_s for w in wheels),
             float(self.loop.state), s.cycles, s.overruns, s.frames_in, s.frames_out,
             float(out.saturated), self.clock())
        )  # fmt: skip

    def final(self, state: int) -> None:
        """One last record with the final state (the pose of the last cycle)."""
        if self._last is None:
            return
        t, m, d = self._last
        s = self.loop.stats
        row = dict.fromkeys(FIELDS, 0.0)
        row.update(t_s=t, x_m=m.x, y_m=m.y, phi_rad=m.phi, x_d_m=d.x, y_d_m=d.y, phi_d_rad=d.phi)
        row.update(state=float(state), cycles=s.cycles, overruns=s.overruns)
        row.update(frames_in=s.frames_in, frames_out=s.frames_out, wall_time_s=self.clock())
        self.writer.write(tuple(row[f] for f in FIELDS))

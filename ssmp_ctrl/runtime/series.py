"""A run's time series on disk as it goes: bounded memory for runs of any length.

`StreamedSeries` takes the loop's rows (`append`, as `TimeSeries` does) into a flat array
of doubles during the cycle (~1 µs), and formats them into timeseries.csv's buffer in the
slack after the cycle (`slack`, called by the loop after its compute time is taken, as the
frame log is written): the same small cost every cycle, where writing 4096 rows at once
stalled the loop for 65–100 ms. It feeds them `CHUNK_ROWS` at a time to
`RunningFigures` (the summary, incrementally) and keeps a decimated copy of at most
`KEPT_ROWS` rows for the figures: every `stride`-th row, the stride doubling (and every
other kept row dropped) whenever the copy is full, so it stays uniform in time.
'final' (the mean over the last 10 %) is the one figure that needs the run's end: the
summary reads the last n // 10 rows back from the file, a chunk at a time (a second pass
over its tail only).
"""

from __future__ import annotations

import csv
import itertools
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ssmp_ctrl.core.controller import ControlOutput, Measurement
from ssmp_ctrl.core.record import COLUMNS, RunningFigures, TimeSeries
from ssmp_ctrl.params import Platform

CHUNK_ROWS = 256  # rows per summary update
READ_ROWS = 4096  # rows per block when the file is read back
KEPT_ROWS = 20_000  # the figures' series: ≤ 3.4 MB whatever the run's length


class StreamedSeries:
    """The loop's time series, streamed to `path` (timeseries.csv, `COLUMNS`)."""

    def __init__(self, path: Path, platform: Platform, dt_s: float):
        self.path = path
        self.wheel_radius_m = platform.r
        self.figures = RunningFigures(platform, dt_s)
        self._chunk = TimeSeries(platform.r)
        self._fh = path.open("w", newline="")
        csv.writer(self._fh).writerow(COLUMNS)
        # a row as csv.writer writes doubles (repr, "\r\n"), formatted in one operation
        self._row_format = ",".join(["%r"] * len(COLUMNS)) + "\r\n"
        self._n = 0  # rows appended (the file has them once `slack` or `flush` ran)
        self._formatted = 0  # rows of `_chunk` formatted into the file's buffer
        self._kept = np.empty((KEPT_ROWS, len(COLUMNS)))
        self._n_kept = 0
        self.stride = 1

    def __len__(self) -> int:
        return self._n

    def append(self, t: float, m: Measurement, out: ControlOutput) -> None:
        """One row, into the chunk's array of doubles (the cycle's only cost); `slack`
        formats it. Without `slack` calls the chunk is formatted once `2 · CHUNK_ROWS`
        rows wait, so memory stays bounded whoever appends."""
        self._chunk.data.extend(self._chunk.row(t, m, out))
        self._n += 1
        if len(self._chunk) >= 2 * CHUNK_ROWS:
            self.slack()

    def slack(self) -> None:
        """The work after the cycle: the rows appended since the last call formatted into
        the file's buffer (21–26 µs a row here; written out by the buffer 8 KiB at a time), and a
        full chunk into the summary and the figures' series (vectorized: ~0.1 ms a chunk)."""
        data, k, n = self._chunk.data, len(COLUMNS), len(self._chunk)
        if self._formatted < n:
            write, row = self._fh.write, self._row_format
            for i in range(self._formatted * k, n * k, k):
                write(row % tuple(data[i : i + k]))
            self._formatted = n
        if n >= CHUNK_ROWS:
            self._add_chunk()

    def flush(self) -> None:
        """Format the rows waiting, hand them to the summary and put the file's buffer on
        disk (the loop calls nothing else; `close` flushes too)."""
        if self._fh.closed:
            return
        self.slack()
        self._add_chunk()
        self._fh.flush()

    def _add_chunk(self) -> None:
        if not len(self._chunk):
            return
        block = self._chunk.array()
        self.figures.add(block)
        self._keep(block, self._n - len(block))
        self._chunk = TimeSeries(self.wheel_radius_m)
        self._formatted = 0

    def _keep(self, block: np.ndarray, first: int) -> None:
        """Keep the rows of `block` (rows first…) whose index is a multiple of the stride."""
        i, end = first + (-first) % self.stride, first + len(block)
        while i < end:
            if self._n_kept == KEPT_ROWS:  # full: rows 0, 2s, 4s, … stay; the stride doubles
                half = self._kept[: self._n_kept : 2].copy()
                self._n_kept = len(half)
                self._kept[: self._n_kept] = half
                self.stride *= 2
                if i % self.stride:
                    i += self.stride - i % self.stride
                    continue
            self._kept[self._n_kept] = block[i - first]
            self._n_kept += 1
            i += self.stride

    def close(self) -> None:
        self.flush()
        if not self._fh.closed:
            self._fh.close()

    def summary(self, diverged: bool = False, reason: str | None = None) -> dict:
        """`RunningFigures.summary` with the tail read back from the file."""
        self.close()
        if self.figures.n == 0:
            return self.figures.summary(np.empty((0, len(COLUMNS))), diverged, reason)
        tail = self._blocks(self._n - self.figures.tail_rows())  # a chunk at a time
        return self.figures.summary(tail, diverged, reason)

    def decimated(self) -> TimeSeries:
        """The figures' series: every `stride`-th row of the run (all rows of a short one)."""
        self.flush()
        ts = TimeSeries(self.wheel_radius_m)
        ts.data.frombytes(np.ascontiguousarray(self._kept[: self._n_kept]).tobytes())
        return ts

    def array(self) -> np.ndarray:
        """The whole run read back from the file (for tests and short runs: it is the
        memory the streaming saves)."""
        self.close()
        return self._read(0)

    def _read(self, first_row: int) -> np.ndarray:
        blocks = list(self._blocks(first_row))
        return np.concatenate(blocks) if blocks else np.empty((0, len(COLUMNS)))

    def _blocks(self, first_row: int) -> Iterator[np.ndarray]:
        """Rows first_row… of the file, `READ_ROWS` at a time."""
        if first_row >= self._n:
            return
        with self.path.open() as fh:
            lines = itertools.islice(fh, 1 + first_row, None)  # the header, then rows
            while chunk := list(itertools.islice(lines, READ_ROWS)):
                yield np.loadtxt(chunk, delimiter=",", ndmin=2).reshape(-1, len(COLUMNS))

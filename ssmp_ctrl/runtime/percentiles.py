"""Percentiles of per-cycle durations in constant memory, for runs of any length.

A run of an hour at 500 Hz has 1.8 million cycles: keeping each cycle's lateness and
compute time (8 bytes each) grows memory by 29 MB an hour. `Durations` counts them in
1 µs bins up to 65.535 ms (256 KB, fixed) and keeps the rare longer ones exactly, so a
percentile is exact to the microsecond below it (rounded down) and exact above it, and
the maximum is exact.
"""

from __future__ import annotations

from array import array

BINS = 1 << 16  # 1 µs bins: 0 … 65.535 ms


class Durations:
    """Durations in seconds, `append`ed one at a time; `percentile` in microseconds."""

    def __init__(self) -> None:
        self.counts = array("I", bytes(4 * BINS))
        self.longer: array = array("d")  # durations of BINS µs and more, exactly (s)
        self.n = 0
        self.max_s = 0.0

    def __len__(self) -> int:
        return self.n

    def append(self, duration_s: float) -> None:
        us = int(duration_s * 1e6) if duration_s > 0.0 else 0
        if us < BINS:
            self.counts[us] += 1
        else:
            self.longer.append(duration_s)
        self.n += 1
        if duration_s > self.max_s:
            self.max_s = duration_s

    def percentile(self, q: float) -> float | None:
        """The sorted durations' element at index min(n − 1, ⌊q/100 · n⌋), in µs (whole
        µs below 65.536 ms); None when empty. q = 100 is the exact maximum."""
        if self.n == 0:
            return None
        if q >= 100.0:
            return self.max_s * 1e6
        index = min(self.n - 1, int(q / 100 * self.n))
        seen = 0
        for us, count in enumerate(self.counts):
            seen += count
            if seen > index:
                return float(us)
        return sorted(self.longer)[index - seen] * 1e6

"""Garbage-collector discipline while the loop runs (ENABLING, RUNNING).

When the loop starts, everything allocated so far (modules, config, protocol,
trajectory) is collected once and frozen into the permanent generation (`gc.freeze()`),
and automatic collection is switched off. The loop then calls `slack()` after each
cycle's compute time is taken: it collects the young generations (0 and 1) when their
thresholds are reached, never generation 2, and times each of those collections. A
collection asked for elsewhere (`gc.collect()` in a library) is counted from
`gc.get_stats()`, not timed: a `gc.callbacks` hook would time it, but a signal handled
while such a hook runs raises into the collector, which drops the exception, so a
Ctrl-C (KeyboardInterrupt) could be lost. The count and the longest pause go into
summary.json['loop']['gc']. `stop()` (before the stop frames) restores automatic
collection.
"""

from __future__ import annotations

import gc
import time


def _collections() -> list[int]:
    return [s["collections"] for s in gc.get_stats()]


class GcDiscipline:
    def __init__(self) -> None:
        self.timed = 0  # our own collections in the slack (timed)
        self.max_pause_s = 0.0
        self.total_pause_s = 0.0
        self.frozen = 0  # objects moved to the permanent generation at start
        self._active = False
        self._was_enabled = True
        self._start = [0, 0, 0]  # gc.get_stats() collections per generation at start
        self._end: list[int] | None = None

    @property
    def pauses(self) -> int:
        """Collections while the loop runs (ours and any asked for elsewhere)."""
        return sum(self._delta())

    @property
    def gen2(self) -> int:
        """Generation-2 collections while the loop runs (the goal: 0; never ours)."""
        return self._delta()[2]

    def _delta(self) -> list[int]:
        now = self._end if self._end is not None else _collections()
        return [b - a for a, b in zip(self._start, now)] if (self._active or self._end) else [0] * 3

    def start(self) -> None:
        """Collect, freeze and switch automatic collection off (once, when the loop starts)."""
        if self._active:
            return
        gc.collect()
        gc.freeze()
        self.frozen = gc.get_freeze_count()
        self._was_enabled = gc.isenabled()
        gc.disable()
        self._start, self._end = _collections(), None
        self._active = True

    def slack(self) -> None:
        """Collect the young generations if due (call in a cycle's slack time)."""
        if not self._active:
            return
        count, threshold = gc.get_count(), gc.get_threshold()
        if count[1] >= threshold[1]:
            generation = 1
        elif count[0] >= threshold[0]:
            generation = 0
        else:
            return
        t0 = time.perf_counter()
        gc.collect(generation)
        pause = time.perf_counter() - t0
        self.timed += 1
        self.total_pause_s += pause
        self.max_pause_s = max(self.max_pause_s, pause)

    def stop(self) -> None:
        """Automatic collection as it was; the frozen objects back into the oldest generation."""
        if not self._active:
            return
        self._end = _collections()
        self._active = False
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()

    def as_dict(self) -> dict:
        return {
            "pauses": self.pauses,
            "timed_pauses": self.timed,
            "max_pause_us": round(self.max_pause_s * 1e6, 1),
            "total_pause_ms": round(self.total_pause_s * 1e3, 3),
            "gen2_collections": self.gen2,
            "frozen_objects": self.frozen,
        }

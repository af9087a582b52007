"""Garbage-collector discipline while the loop runs: frozen start-up, young collections
in the slack, no generation-2 collection, pauses in summary.json['loop']['gc']."""

from __future__ import annotations

import gc
import json

from ssmp_ctrl.cli import main
from ssmp_ctrl.runtime.gc_policy import GcDiscipline
from tests.can_helpers import virtual_channel


def test_a_generation_2_collection_is_seen_and_automatic_collection_comes_back() -> None:
    was, hooks = gc.isenabled(), list(gc.callbacks)
    g = GcDiscipline()
    g.start()
    try:
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        # no hook: a signal handled inside one raises into the collector, which drops it
        assert gc.callbacks == hooks
        junk = [[i] for i in range(3 * gc.get_threshold()[0])]
        g.slack()  # generation 0 was due
        assert g.pauses >= 1 and g.timed == 1 and g.gen2 == 0
        gc.collect(2)  # someone else's full collection is counted
        assert g.gen2 == 1
        del junk
    finally:
        g.stop()
    assert gc.isenabled() == was and gc.get_freeze_count() == 0
    assert g.as_dict()["gen2_collections"] == 1 and g.as_dict()["max_pause_us"] > 0
    gc.collect(2)  # after the loop: not counted
    assert g.gen2 == 1 and g.as_dict()["pauses"] >= 2


def test_a_sil_run_collects_only_young_generations(tmp_path) -> None:
    out = tmp_path / "out"
    args = ["--bus", "virtual", "--channel", virtual_channel(), "--lockstep", "--duration", "4"]
    assert main(["sil", *args, "--out", str(out)]) == 0
    g = json.loads((out / "summary.json").read_text())["loop"]["gc"]
    assert g["gen2_collections"] == 0
    assert g["pauses"] > 0 and g["max_pause_us"] > 0
    assert g["frozen_objects"] > 10_000
    assert gc.isenabled()

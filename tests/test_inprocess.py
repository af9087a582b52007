"""Lockstep SIL on the in-process bus (`hil_sim.inprocess`): the very run of the plant in
a thread over `virtual`, bit for bit, for each driver and frame set, with faults; and
`ssmp sil --lockstep --bus virtual` uses it unless `--plant-thread`."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import can
import pytest
from can_helpers import read_frames, virtual_channel

from hil_sim.faults import parse_faults, wrap_controller_bus
from hil_sim.inprocess import LockstepBus, attach_plant
from hil_sim.node import EXIT_CONTROLLER_STOPPED, start_plant_thread
from ssmp_ctrl.cli import main
from ssmp_ctrl.core.trajectory import make_trajectory, offset_start
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import Sync, protocol_for
from ssmp_ctrl.runtime.session import RunSpec, run_controller

DURATION_S = 1.5


def _cfg(driver: str, frame_set: str) -> Config:
    c = Config()
    return dataclasses.replace(
        c, drives=dataclasses.replace(c.drives, driver=driver, frame_set=frame_set)
    )


def _run(cfg: Config, out: Path, in_process: bool, faults: tuple[str, ...] = ()):
    """One lockstep circle as `ssmp sil` runs it: the plant in a thread on a virtual
    channel (`--plant-thread`), or on the in-process bus."""
    specs = parse_faults(list(faults))
    traj = make_trajectory("circle", None)
    spec = RunSpec("circle", None, DURATION_S, offset_start(traj), True)
    if in_process:
        bus = LockstepBus("test")
        plant = attach_plant(cfg, bus, spec.initial_pose, faults=specs)
        buses = [bus]
    else:
        channel = virtual_channel()
        bus, pbus = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
        plant = start_plant_thread(cfg, pbus, spec.initial_pose, True, idle_timeout_s=None,
                                   faults=specs)  # fmt: skip
        buses = [bus, pbus]
    try:
        ctrl_bus = wrap_controller_bus(bus, specs, cfg, True) if specs else bus
        _, summary = run_controller(cfg, ctrl_bus, traj, spec, out)
    finally:
        stats = plant.stop(5.0)
        for b in buses:
            b.shutdown()
    return summary, stats


def _sent_from_first_sync(out: Path, cfg: Config) -> list[tuple[int, bytes]]:
    """The frames the controller sent from its first SYNC on (IDs and payloads), but
    for the CANopen master's heartbeat (0x700 + node: a periodic task on the wall clock)."""
    rows = [
        r for r in read_frames(out / "frames.log", protocol_for(cfg))
        if not r.msg.is_rx and not 0x700 <= r.msg.arbitration_id < 0x780
    ]  # fmt: skip
    first = next(i for i, r in enumerate(rows) if isinstance(r.frame, Sync))
    return [(r.msg.arbitration_id, bytes(r.msg.data)) for r in rows[first:]]


def _stop_frames(summary: dict) -> dict:
    """summary.json's `shutdown` but for the CANopen master's heartbeat (wall clock)."""
    sd = dict(summary["shutdown"])
    sd["last_frames"] = {k: v for k, v in sd["last_frames"].items() if not k.startswith("0x7")}
    if summary["shutdown"]["last_frames"].keys() != sd["last_frames"].keys():
        del sd["frames_sent"]  # it counts them
    return sd


def _assert_same_run(a: Path, b: Path, sa: dict, sb: dict, cfg: Config) -> None:
    assert (a / "timeseries.csv").read_bytes() == (b / "timeseries.csv").read_bytes()
    for key in sa.keys() - {"loop", "shutdown"}:
        assert sa[key] == sb[key], key
    stop_a, stop_b = _stop_frames(sa), _stop_frames(sb)
    if "frames_sent" not in stop_a or "frames_sent" not in stop_b:  # a heartbeat in one
        stop_a.pop("frames_sent", None)  # run's stop path only: its count is the clock's
        stop_b.pop("frames_sent", None)
    assert stop_a == stop_b
    for key in ("cycles", "frames_rejected", "frames_unknown", "lockstep"):
        assert sa["loop"][key] == sb["loop"][key], key
    # what the controller sent, frame for frame, from its first SYNC on (before it, the
    # CiA 402 set-up's SDO traffic and the boot feedback depend on the wall clock)
    assert _sent_from_first_sync(a, cfg) == _sent_from_first_sync(b, cfg)


CASES = [
    ("generic", "classic"),
    ("generic", "packed"),
    ("generic", "fd"),
    ("cia402", "classic"),
    ("odrive", "classic"),
]


@pytest.mark.parametrize(("driver", "frame_set"), CASES)
def test_in_process_is_the_threaded_run_bit_for_bit(tmp_path, driver, frame_set) -> None:
    cfg = _cfg(driver, frame_set)
    a, b = tmp_path / "thread", tmp_path / "inprocess"
    sa, plant_a = _run(cfg, a, in_process=False)
    sb, plant_b = _run(cfg, b, in_process=True)
    assert (sb["final_state"], sb["stop_reason"]) == ("STOPPED", "NONE")
    assert sb["cycles"] == round(DURATION_S * cfg.controller.rate_hz)
    _assert_same_run(a, b, sa, sb, cfg)
    # the in-process plant served every frame, the last stop frames too (the threaded
    # one ends `grace_s` of wall time after the controller's final heartbeat)
    assert plant_b.exit_reason == EXIT_CONTROLLER_STOPPED
    assert plant_b.steps >= plant_a.steps
    syncs = [
        r for r in read_frames(b / "frames.log", protocol_for(cfg)) if isinstance(r.frame, Sync)
    ]
    assert plant_b.steps == len(syncs) or driver == "cia402"  # it steps on CANopen SYNC


FAULTS = {
    "frames": ("drop:0.3,fb,seed=7@0.4+0.3", "duplicate:0.5,loc,seed=2@0.5+0.2",
               "delay:4,w2@0.8+0.1", "reorder:loc@0.9+0.2", "corrupt:2,p=0.2,seed=5@1+0.1",
               "flood:2,seed=1@0.2+0.1"),
    "estop": ("estop@0.6",),
    "silent": ("silent:w3@0.7",),
    "ctrl-send-error": ("ctrl-send-error:1@0.5",),
    "bus-error": ("bus-error:0.5,recv,seed=4@0.5+0.05",),
}  # fmt: skip


@pytest.mark.parametrize("name", FAULTS)
def test_in_process_with_faults_is_the_threaded_run(tmp_path, name) -> None:
    cfg = _cfg("generic", "classic")
    a, b = tmp_path / "thread", tmp_path / "inprocess"
    sa, _ = _run(cfg, a, False, FAULTS[name])
    sb, _ = _run(cfg, b, True, FAULTS[name])
    assert sb["events"], "the faults had an effect"
    _assert_same_run(a, b, sa, sb, cfg)


def test_sil_lockstep_on_virtual_runs_in_process_unless_plant_thread(tmp_path, capsys) -> None:
    """`ssmp sil --lockstep --bus virtual` serves the plant in its thread; with
    `--plant-thread`, or another node on the channel already (which then sees the
    frames), the plant runs in a thread on the channel. The same run each way."""
    base = ["sil", "--bus", "virtual", "--lockstep", "--duration", "0.4"]
    seen = {}
    for name in ("inprocess", "plant-thread", "watched"):
        channel = virtual_channel()
        extra = ["--plant-thread"] if name == "plant-thread" else []
        # a third node on the run's channel ("watched"), or on a channel of its own
        on = channel if name == "watched" else virtual_channel()
        with can.Bus(interface="virtual", channel=on) as watch:
            args = [*base, "--channel", channel, *extra, "--out", str(tmp_path / name)]
            assert main(args) == 0
            n = 0
            while watch.recv(0.0) is not None:
                n += 1
            seen[name] = n
        out = capsys.readouterr().out
        assert ("in-process lockstep bus" in out) is (name == "inprocess"), out
        assert "plant: " in out
    assert seen["inprocess"] == seen["plant-thread"] == 0 and seen["watched"] > 1000
    series = {n: (tmp_path / n / "timeseries.csv").read_bytes() for n in seen}
    assert series["inprocess"] == series["plant-thread"] == series["watched"]
    for n in seen:
        assert json.loads((tmp_path / n / "summary.json").read_text())["final_state"] == "STOPPED"

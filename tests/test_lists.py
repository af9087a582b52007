"""Each list a user picks from is defined once (ssmp_ctrl.params' Literal types) and feeds
the config validation, argparse's choices and the factories: this checks they agree."""

from __future__ import annotations

import argparse
import dataclasses

import can
import pytest
from can_helpers import virtual_channel

from hil_sim.node import PlantNode
from ssmp_ctrl.cli import build_parser
from ssmp_ctrl.core.friction import FRICTION_MODELS
from ssmp_ctrl.core.laws import LAW_CLASSES
from ssmp_ctrl.core.trajectory import CLOSED_TRAJECTORIES, TRAJECTORY_CLASSES
from ssmp_ctrl.errors import ConfigError
from ssmp_ctrl.params import (
    DRIVERS,
    FRAME_SETS,
    FRICTION_MODEL_NAMES,
    LAWS,
    TRAJECTORIES,
    Config,
    load_config,
)
from ssmp_ctrl.protocol.frames import SsmpProtocol
from ssmp_ctrl.protocol.framesets import LAYOUTS
from ssmp_ctrl.runtime.session import make_driver


def _choices(command: str) -> dict[str, tuple]:
    parser = build_parser([command])
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[
        command
    ]
    return {a.dest: tuple(a.choices) for a in sub._actions if a.choices}


@pytest.mark.parametrize("command", ["simulate", "sil"])
def test_argparse_choices_are_the_params_lists(command: str) -> None:
    c = _choices(command)
    assert c["trajectory"] == TRAJECTORIES
    assert c["plant_friction"] == c["controller_friction"] == FRICTION_MODEL_NAMES
    assert c["law"] == LAWS
    if command == "sil":
        assert c["driver"] == DRIVERS
        assert c["frame_set"] == FRAME_SETS


@pytest.mark.parametrize("command", ["sil", "plant", "run", "frames", "check"])
def test_every_driver_option_has_the_frame_sets(command: str) -> None:
    assert _choices(command)["frame_set"] == FRAME_SETS


def test_factories_cover_exactly_the_lists() -> None:
    assert tuple(FRICTION_MODELS) == FRICTION_MODEL_NAMES
    assert tuple(LAW_CLASSES) == LAWS
    assert tuple(TRAJECTORY_CLASSES) == TRAJECTORIES
    assert tuple(LAYOUTS) == FRAME_SETS
    assert set(CLOSED_TRAJECTORIES) <= set(TRAJECTORIES)


class _Sink:
    def send(self, msg, timeout=None) -> None:
        pass


@pytest.mark.slow
def test_every_driver_has_a_driver_and_an_emulation() -> None:
    kinds = set()
    for name in DRIVERS:
        c = Config()
        cfg = dataclasses.replace(c, drives=dataclasses.replace(c.drives, driver=name))
        drv = make_driver(cfg, _Sink(), SsmpProtocol(cfg.frames, cfg.drives.node_ids))
        kinds.add(type(drv))
        bus = can.Bus(interface="virtual", channel=virtual_channel())
        try:
            node = PlantNode(bus, cfg)
            assert (node.drives is None) == (name == "generic")
        finally:
            bus.shutdown()
    assert len(kinds) == len(DRIVERS)


@pytest.mark.parametrize(
    ("key", "names"),
    [
        ("controller.law", LAWS),
        ("drives.driver", DRIVERS),
        ("drives.frame_set", FRAME_SETS),
        ("plant.friction.model", FRICTION_MODEL_NAMES),
    ],
)
def test_config_validation_takes_the_list_and_nothing_else(tmp_path, key, names) -> None:
    *tables, leaf = key.split(".")
    for name in names:
        path = tmp_path / f"{name}.toml"
        path.write_text(f"[{'.'.join(tables)}]\n{leaf} = {name!r}\n".replace("'", '"'))
        load_config(path)
    path = tmp_path / "bad.toml"
    path.write_text(f'[{".".join(tables)}]\n{leaf} = "nope"\n')
    with pytest.raises(ConfigError, match=key):
        load_config(path)

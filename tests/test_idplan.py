"""The ID plan: the ssmp frames never land in the configured drives' address space."""

from __future__ import annotations

from pathlib import Path

import pytest

from ssmp_ctrl.cli import main
from ssmp_ctrl.errors import ConfigError
from ssmp_ctrl.params import config_from_dict, load_config
from ssmp_ctrl.runtime.idplan import check_id_plan, collisions, driver_address_space, id_map

ROOT = Path(__file__).resolve().parents[1]
DRIVERS = ("generic", "cia402", "odrive")


def cfg_of(driver: str, frames: dict | None = None, nodes=(1, 2, 3, 4)):
    return config_from_dict(
        {"drives": {"driver": driver, "node_ids": list(nodes)}, "frames": frames or {}}
    )


@pytest.mark.parametrize("driver", DRIVERS)
def test_defaults_are_collision_free(driver: str) -> None:
    assert collisions(cfg_of(driver)) == []
    check_id_plan(cfg_of(driver))


@pytest.mark.parametrize("path", sorted((ROOT / "examples").glob("*.toml")), ids=lambda p: p.name)
@pytest.mark.parametrize("driver", DRIVERS)
def test_every_example_is_collision_free_with_every_driver(path: Path, driver: str) -> None:
    cfg = load_config(path)
    check_id_plan(cfg)  # as written
    d = cfg.drives
    other = config_from_dict(
        {"drives": {"driver": driver, "node_ids": list(d.node_ids)}, "frames": vars_of(cfg.frames)}
    )
    check_id_plan(other)


def vars_of(frames) -> dict:
    import dataclasses

    return dataclasses.asdict(frames)


def test_odrive_address_space_is_32_ids_a_node_from_the_spec() -> None:
    space = driver_address_space(cfg_of("odrive", nodes=(1, 2, 3, 9)))
    assert len(space) == 4 * 32
    for n in (1, 2, 3, 9):
        assert all(n << 5 | cmd in space for cmd in range(32))
    # names from the ODrive DBC: CAN Simple cmd 0x01 Heartbeat, 0x09 encoder estimates
    assert space[0x021] == "ODrive node 1 Heartbeat"
    assert space[9 << 5 | 0x09] == "ODrive node 9 Get_Encoder_Estimates"


def test_canopen_address_space_is_cia301_predefined_set() -> None:
    space = driver_address_space(cfg_of("cia402", nodes=(5, 6, 7, 8)))
    expected = {0x000, 0x080}
    for n in (5, 6, 7, 8):  # EMCY, TPDO1-4, RPDO1-4, SDO tx/rx, heartbeat (CiA 301 7.3.5)
        expected |= {b + n for b in (0x080, 0x180, 0x280, 0x380, 0x480)}
        expected |= {b + n for b in (0x200, 0x300, 0x400, 0x500, 0x580, 0x600, 0x700)}
    assert set(space) == expected


@pytest.mark.parametrize(
    ("driver", "frames", "nodes", "names"),
    [
        ("odrive", {"sync": 0x020, "sim_step": 0x021}, (1, 2, 3, 4),
         ("SSMP_Sync (0x020", "ODrive node 1 Get_Version")),
        ("odrive", {}, (16, 2, 3, 4), ("SSMP_LocPose (0x200", "ODrive node 16 Get_Version")),
        ("cia402", {"loc_velocity": 0x201}, (1, 2, 3, 4),
         ("SSMP_LocVelocity (0x201", "CANopen node 1 RPDO1")),
        ("cia402", {"heartbeat": 0x702}, (1, 2, 3, 4),
         ("SSMP_CtrlHeartbeat (0x702", "CANopen node 2 heartbeat")),
        ("cia402", {"estop": 0x080}, (1, 2, 3, 4), ("SSMP_EStop (0x080", "CANopen SYNC")),
        ("cia402", {"sync": 0x000}, (1, 2, 3, 4), ("SSMP_Sync (0x000", "CANopen NMT")),
        ("cia402", {"sim_step": 0x5FF}, (1, 2, 3, 0x7F),
         ("SSMP_SimStep (0x5FF", "CANopen node 127 SDO server")),
        ("generic", {"estop": 0x102}, (1, 2, 3, 4),
         ("SSMP_EStop (0x102", "SSMP_TorqueCmd_W2")),
    ],
)  # fmt: skip
def test_colliding_config_is_refused_naming_both_frames(driver, frames, nodes, names) -> None:
    cfg = cfg_of(driver, frames, nodes)
    if driver == "generic":  # the protocol itself refuses ssmp frames on ssmp IDs
        with pytest.raises(ConfigError, match="collide"):
            check_id_plan(cfg)
        return
    with pytest.raises(ConfigError) as exc:
        check_id_plan(cfg)
    for name in names:
        assert name in str(exc.value)


def test_id_map_marks_the_collision() -> None:
    entries = {e.frame_id: e for e in id_map(cfg_of("odrive", {"sync": 0x020}))}
    assert entries[0x020].name == "SSMP_Sync"
    assert entries[0x020].collides_with == "ODrive node 1 Get_Version"
    assert entries[0x029].owner == "driver"


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("command", ["run", "sil", "plant"])
def test_commands_refuse_at_start_up(tmp_path: Path, command: str, capsys) -> None:
    cfg = _write(tmp_path, '[drives]\ndriver = "odrive"\n[frames]\nsync = 0x020\n')
    argv = [command, "--config", str(cfg), "--bus", "virtual"]
    if command == "run":
        argv.append("--i-have-estop")
    if command != "plant":
        argv += ["--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "SSMP_Sync (0x020" in err and "ODrive node 1 Get_Version" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "frames.log").exists()  # refused before any frame


def test_frames_driver_prints_the_full_id_map(capsys) -> None:
    assert main(["frames", "--driver", "odrive"]) == 0
    out = capsys.readouterr().out
    rows = [r for r in out.splitlines() if r.startswith("| 0x")]
    ids = [int(r.split("|")[1], 16) for r in rows]
    assert {n << 5 | c for n in (1, 2, 3, 4) for c in range(32)} <= set(ids)
    assert "| 0x011 | ssmp | SSMP_Sync |" in out
    assert "COLLIDES" not in out


def test_frames_driver_shows_a_collision_and_exits_2(tmp_path: Path, capsys) -> None:
    cfg = _write(tmp_path, "[frames]\nloc_velocity = 0x201\n")
    assert main(["frames", "--config", str(cfg), "--driver", "cia402"]) == 2
    out = capsys.readouterr().out
    assert "SSMP_LocVelocity **COLLIDES** with CANopen node 1 RPDO1" in out


def cia402_cfg(frames: dict | None = None, master: int = 127, nodes=(1, 2, 3, 4)):
    return config_from_dict(
        {
            "drives": {
                "driver": "cia402",
                "node_ids": list(nodes),
                "cia402": {"master_node_id": master},
            },
            "frames": frames or {},
        }
    )


def test_the_cia402_controller_heartbeat_is_in_the_id_map() -> None:
    entries = {e.frame_id: e for e in id_map(cia402_cfg())}
    hb = entries[0x77F]
    assert (hb.owner, hb.name, hb.collides_with) == ("ssmp", "CANopen controller heartbeat", None)
    assert hb.setting == "drives.cia402.master_node_id = 127"
    assert 0x77F not in {e.frame_id for e in id_map(cfg_of("generic"))}  # cia402 only
    assert 0x705 in {e.frame_id for e in id_map(cia402_cfg(master=5, nodes=(1, 2, 3, 4)))}


@pytest.mark.parametrize(
    ("frames", "master", "names"),
    [
        ({"heartbeat": 0x77F}, 127,
         ("SSMP_CtrlHeartbeat (0x77F, frames.heartbeat)",
          "CANopen controller heartbeat (0x77F, drives.cia402.master_node_id = 127)")),
        ({"estop": 0x710}, 0x10,
         ("SSMP_EStop (0x710, frames.estop)",
          "CANopen controller heartbeat (0x710, drives.cia402.master_node_id = 16)")),
        ({}, 3,
         ("CANopen controller heartbeat (0x703, drives.cia402.master_node_id = 3)",
          "CANopen node 3 heartbeat (NMT error control) (0x703) of drives.driver = cia402")),
    ],
)  # fmt: skip
def test_a_frame_on_the_cia402_controller_heartbeat_is_refused_naming_both(
    frames, master, names
) -> None:
    cfg = cia402_cfg(frames, master)
    assert len(collisions(cfg)) == 1
    with pytest.raises(ConfigError) as exc:
        check_id_plan(cfg)
    for name in names:
        assert name in str(exc.value)


def test_the_controller_heartbeat_id_is_free_for_the_other_drivers() -> None:
    for driver in ("generic", "odrive"):
        assert collisions(cfg_of(driver, {"heartbeat": 0x77F})) == []


def test_run_refuses_a_frame_on_the_controller_heartbeat(tmp_path: Path, capsys) -> None:
    cfg = _write(tmp_path, '[drives]\ndriver = "cia402"\n[frames]\nloc_velocity = 0x77F\n')
    argv = ["run", "--config", str(cfg), "--bus", "virtual", "--i-have-estop"]
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "SSMP_LocVelocity (0x77F, frames.loc_velocity)" in err
    assert "CANopen controller heartbeat (0x77F, drives.cia402.master_node_id = 127)" in err
    assert not (tmp_path / "out" / "frames.log").exists()

"""The ID plan of a configuration: the ssmp frames beside the configured driver's IDs.

Each driver module owns its protocol's address space (`address_space(cfg)`: CAN ID →
its use for the configured nodes); here the controller's own frames (SYNC, SimStep,
heartbeat, localization, E-stop) are checked against it, so that a config whose frame
would land on a drive's ID is refused at start-up, naming both.
"""

from __future__ import annotations

from dataclasses import dataclass

from ssmp_ctrl.errors import ConfigError
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import protocol_for

# ssmp frames every driver shares: Frames field → DBC message name.
OWN_FRAMES = {
    "estop": "SSMP_EStop",
    "sync": "SSMP_Sync",
    "sim_step": "SSMP_SimStep",
    "loc_pose": "SSMP_LocPose",
    "loc_velocity": "SSMP_LocVelocity",
    "heartbeat": "SSMP_CtrlHeartbeat",
}


def driver_address_space(cfg: Config) -> dict[int, str]:
    """CAN ID → its use by the drives of `drives.driver` at `drives.node_ids`."""
    kind = cfg.drives.driver
    if kind == "cia402":
        from drivers.cia402 import address_space
    elif kind == "odrive":
        from drivers.odrive import address_space
    else:
        from drivers.generic import address_space
    return address_space(cfg)


@dataclass(frozen=True)
class IdEntry:
    frame_id: int
    name: str
    owner: str  # "ssmp" or "driver"
    collides_with: str | None = None  # for an ssmp frame: the driver's use of its ID


def id_map(cfg: Config) -> list[IdEntry]:
    """Every ID the configuration uses on the bus, sorted: the ssmp frames (each with
    the drive frame it collides with, if any) and the driver's address space."""
    protocol_for(cfg)  # its own checks: duplicates, 11 bits
    space = driver_address_space(cfg)
    entries = [
        IdEntry(fid, name, "ssmp", space.get(fid))
        for field, name in OWN_FRAMES.items()
        for fid in (getattr(cfg.frames, field),)
    ]
    own = {e.frame_id for e in entries}
    entries += [IdEntry(fid, name, "driver") for fid, name in space.items() if fid not in own]
    return sorted(entries, key=lambda e: (e.frame_id, e.owner != "ssmp"))


def collisions(cfg: Config) -> list[str]:
    """One line per ssmp frame that falls on an ID of the configured driver's nodes."""
    field_of = {name: field for field, name in OWN_FRAMES.items()}
    return [
        f"{e.name} (0x{e.frame_id:03X}, frames.{field_of[e.name]}) collides with "
        f"{e.collides_with} (0x{e.frame_id:03X}) of drives.driver = {cfg.drives.driver}, "
        f"node_ids = {list(cfg.drives.node_ids)}"
        for e in id_map(cfg)
        if e.collides_with is not None
    ]


def check_id_plan(cfg: Config) -> None:
    """Raise `ConfigError` naming both frames when an ssmp frame sits on a drive's ID."""
    lines = collisions(cfg)
    if lines:
        more = f" (and {len(lines) - 1} more)" if len(lines) > 1 else ""
        raise ConfigError(
            f"ID plan: {lines[0]}{more}: move [frames] or drives.node_ids "
            "(`ssmp frames --driver X` shows the ID map)"
        )

"""The ID plan of a configuration: the ssmp frames beside the configured driver's IDs.

Each driver module owns its protocol's address space (`address_space(cfg)`: CAN ID →
its use for the configured nodes); here the controller's own frames (SYNC, SimStep,
heartbeat, localization, E-stop) are checked against it, so that a config whose frame
would land on a drive's ID is refused at start-up, naming both. With CiA 402 the
controller has one more frame of its own, its CANopen heartbeat (COB-ID 0x700 +
`drives.cia402.master_node_id`, default 0x77F), which the drives' consumers (0x1016)
watch: it is checked against the ssmp frames and the drives' COB-IDs as they are.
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


CANOPEN_HEARTBEAT = "CANopen controller heartbeat"  # the cia402 driver's own frame


@dataclass(frozen=True)
class IdEntry:
    frame_id: int
    name: str
    owner: str  # "ssmp" (the controller's frames) or "driver"
    collides_with: str | None = None  # for a controller frame: what else uses its ID
    setting: str | None = None  # for a controller frame: the config setting of its ID


def controller_frames(cfg: Config) -> list[tuple[int, str, str]]:
    """(ID, name, setting) of every frame the controller itself sends or listens to:
    the ssmp frames, and with CiA 402 its heartbeat (0x700 + master_node_id)."""
    frames = [(getattr(cfg.frames, f), name, f"frames.{f}") for f, name in OWN_FRAMES.items()]
    if cfg.drives.driver == "cia402":
        m = cfg.drives.cia402.master_node_id
        frames.append((0x700 + m, CANOPEN_HEARTBEAT, f"drives.cia402.master_node_id = {m}"))
    return frames


def id_map(cfg: Config) -> list[IdEntry]:
    """Every ID the configuration uses on the bus, sorted: the controller's frames (each
    with the frame it collides with, if any) and the driver's address space."""
    protocol_for(cfg)  # its own checks: duplicates, 11 bits
    space = driver_address_space(cfg)
    frames = controller_frames(cfg)
    canopen = {fid: name for fid, name, _ in frames if name not in _SSMP_NAMES}
    entries = [
        IdEntry(fid, name, "ssmp", space.get(fid) or _on_canopen(name, canopen.get(fid)), setting)
        for fid, name, setting in frames
    ]
    own = {e.frame_id for e in entries}
    entries += [IdEntry(fid, name, "driver") for fid, name in space.items() if fid not in own]
    return sorted(entries, key=lambda e: (e.frame_id, e.owner != "ssmp", e.name))


_SSMP_NAMES = frozenset(OWN_FRAMES.values())


def _on_canopen(name: str, canopen_name: str | None) -> str | None:
    """An ssmp frame on the controller's CANopen heartbeat: that heartbeat."""
    return canopen_name if name in _SSMP_NAMES else None


def collisions(cfg: Config) -> list[str]:
    """One line per controller frame that falls on an ID of the configured driver's
    nodes, or (an ssmp frame) on the CiA 402 controller heartbeat."""
    entries = id_map(cfg)
    setting_of = {e.name: e.setting for e in entries if e.owner == "ssmp"}
    drives = f"of drives.driver = {cfg.drives.driver}, node_ids = {list(cfg.drives.node_ids)}"
    lines = []
    for e in entries:
        if e.collides_with is None:
            continue
        where = setting_of.get(e.collides_with)  # another controller frame: its setting
        other = f"(0x{e.frame_id:03X}, {where})" if where else f"(0x{e.frame_id:03X}) {drives}"
        lines.append(
            f"{e.name} (0x{e.frame_id:03X}, {e.setting}) collides with {e.collides_with} {other}"
        )
    return lines


def check_id_plan(cfg: Config) -> None:
    """Raise `ConfigError` naming both frames when a controller frame sits on a drive's
    ID (or an ssmp frame on the CiA 402 controller heartbeat)."""
    lines = collisions(cfg)
    if lines:
        more = f" (and {len(lines) - 1} more)" if len(lines) > 1 else ""
        what = "[frames] or drives.node_ids"
        if cfg.drives.driver == "cia402":
            what = "[frames], drives.node_ids or drives.cia402.master_node_id"
        raise ConfigError(
            f"ID plan: {lines[0]}{more}: move {what} (`ssmp frames --driver X` shows the ID map)"
        )

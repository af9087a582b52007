"""Opening a python-can bus from python-can's own options or the `--bus` shorthand.

Shorthands: ``virtual`` (in-process), ``udp`` (udp_multicast on loopback, across
processes), ``vcan0`` / ``can0`` (socketcan), ``auto`` (socketcan vcan0 if that
interface exists, else udp). Without any option, python-can's config file and
environment (``~/.canrc``, ``CAN_INTERFACE``…) decide, as for every python-can tool.
"""

from __future__ import annotations

import argparse
import gc
import logging
from pathlib import Path

import can

from ssmp_ctrl.errors import BusError
from ssmp_ctrl.params import Bus, ranged

UDP_GROUP = "239.74.163.2"  # python-can's default IPv4 group (tests/test_sil.py); TTL 1
UDP_PORT = 43113
VIRTUAL_CHANNEL = "ssmp"


def add_bus_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("CAN bus (python-can options)")
    g.add_argument("--bus", help="shorthand: auto, virtual, udp, vcan0, can0")
    g.add_argument("-i", "--interface", help="python-can interface, e.g. socketcan, pcan, kvaser")
    g.add_argument("-c", "--channel", help="python-can channel, e.g. can0")
    g.add_argument("-b", "--bitrate", type=ranged(int, 1000, 10_000_000), help="bit rate in bit/s")
    g.add_argument("--fd", action="store_true", default=None, help="CAN FD")
    g.add_argument(
        "--port", type=ranged(int, 1, 65535), help=f"udp_multicast port (default {UDP_PORT})"
    )
    g.add_argument(
        "--no-id-filter",
        dest="filter_ids",
        action="store_false",
        default=None,
        help="run/sil: no ID filters on the interface (bus.filter_ids = false): the loop "
        "sees, logs and counts foreign frames",
    )


def bus_from_args(base: Bus, args: argparse.Namespace) -> Bus:
    """The [bus] table of the config with the command-line options applied on top."""
    return Bus(  # each value checked by its argparse type above, or by the config
        bus=args.bus if args.bus is not None else base.bus,
        interface=args.interface or base.interface,
        channel=args.channel or base.channel,
        bitrate=args.bitrate or base.bitrate,
        fd=base.fd if args.fd is None else args.fd,
        port=args.port or base.port,
        filter_ids=base.filter_ids if getattr(args, "filter_ids", None) is None else False,
    )


def resolve(b: Bus) -> dict:
    """python-can keyword arguments for `can.Bus` (empty: python-can's config decides)."""
    kwargs: dict = {}
    shorthand = b.bus
    if shorthand == "auto":
        shorthand = "vcan0" if Path("/sys/class/net/vcan0").exists() else "udp"
    if shorthand == "virtual":
        kwargs = {"interface": "virtual", "channel": VIRTUAL_CHANNEL}
    elif shorthand == "udp":
        kwargs = {"interface": "udp_multicast", "channel": UDP_GROUP, "port": UDP_PORT}
    elif shorthand is not None:
        kwargs = {"interface": "socketcan", "channel": shorthand}
    if b.interface:
        kwargs["interface"] = b.interface
    if b.channel:
        kwargs["channel"] = b.channel
    if b.bitrate and kwargs.get("interface") not in ("virtual", "udp_multicast"):
        kwargs["bitrate"] = b.bitrate
    if b.fd:
        kwargs["fd"] = True
    if b.port and kwargs.get("interface") == "udp_multicast":
        kwargs["port"] = b.port
    return kwargs


def bus_channel(kwargs: dict) -> str:
    """The channel a bus opened with `kwargs` is on, as python-can resolves it (its config
    file and environment fill in what `kwargs` leaves out): the name logs give frames."""
    channel = kwargs.get("channel")
    if channel is None:
        try:
            channel = can.util.load_config(config=dict(kwargs)).get("channel")
        except (can.CanError, ValueError, ImportError, NotImplementedError):
            channel = None
    return str(channel) if channel is not None else "can0"


SIMULATED_INTERFACES = ("virtual", "udp_multicast")


def is_simulated(kwargs: dict) -> bool:
    """The bus `resolve` describes reaches no real drive: python-can's `virtual` or
    `udp_multicast` (loopback), or a SocketCAN interface without a device behind it
    (vcan). Anything else, python-can's own configuration included, may be a robot."""
    interface = kwargs.get("interface")
    if interface in SIMULATED_INTERFACES:
        return True
    if interface == "socketcan" and kwargs.get("channel"):
        net = Path("/sys/class/net") / str(kwargs["channel"])
        return net.exists() and not (net / "device").exists()
    return False


def id_filters(ids) -> list[dict]:
    """python-can `can_filters` that pass exactly the 11-bit `ids`."""
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(ids)]


def filters_in_interface(bus) -> bool:
    """True if `bus` (or the bus a wrapper delegates to) filters IDs below python-can's
    own software check: its interface overrides `BusABC._apply_filters` (SocketCAN's
    kernel filters, hardware acceptance filters); `virtual` and `udp_multicast` do not."""
    method = getattr(bus, "_apply_filters", None)
    func = getattr(method, "__func__", None)
    return func is not None and func is not can.BusABC._apply_filters


def check_fd(frame_set: str, b: Bus) -> None:
    """The fd frame set sends CAN FD frames: refuse a bus not opened for FD."""
    if frame_set == "fd" and not b.fd:
        raise BusError(
            "drives.frame_set = fd sends CAN FD frames: open the bus for FD "
            "(--fd, or bus.fd = true; a SocketCAN interface needs MTU 72)"
        )


def open_bus(b: Bus) -> can.BusABC:
    """Open the bus described by `b`, with a one-line error when that fails."""
    kwargs = resolve(b)
    can_log = logging.getLogger("can")
    level = can_log.level
    can_log.setLevel(logging.ERROR)  # a half-built bus logs "not properly shut down" on its way
    try:
        return can.Bus(**kwargs)
    except Exception as exc:  # each interface fails its own way (TypeError without a channel…)
        where = ", ".join(f"{k}={v}" for k, v in kwargs.items()) or "python-can's configuration"
        hint = ""
        if kwargs.get("interface") == "socketcan":
            hint = " (no SocketCAN here? try --bus udp, or `sudo modprobe vcan` and add vcan0)"
        error = BusError(f"cannot open CAN bus ({where}): {exc}{hint}")
    finally:
        gc.collect()
        can_log.setLevel(level)
    raise error

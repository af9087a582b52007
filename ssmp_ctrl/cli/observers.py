"""`ssmp ros2-bridge` and `ssmp live-view`: observer processes of a running controller.

`sil` / `run` start them with `--ros2` / `--live` as child processes that read the
loop's telemetry ring (`ssmp_ctrl.runtime.telemetry`); they can also be started by
hand on a ring's path (printed by the controller).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def add_arguments(name: str, p: argparse.ArgumentParser) -> None:
    p.add_argument("--telemetry", type=Path, required=True, help="the controller's telemetry ring")
    p.add_argument("--rate", type=float, default=50.0, help="publish rate, Hz (default 50)")
    p.add_argument("--max-s", type=float, help="stop after this long (default: with the run)")
    if name == "ros2-bridge":
        p.add_argument(
            "--reference",
            metavar="SOURCE",
            help="forward cmd_vel and plan to the controller's --reference source",
        )
        p.add_argument(
            "--domain-id",
            type=int,
            default=int(os.environ.get("ROS_DOMAIN_ID", "0")),
            help="DDS domain (default: $ROS_DOMAIN_ID, else 0)",
        )
        p.add_argument("--namespace", default="", help="ROS namespace of the topics")
        p.add_argument(
            "--path-speed", type=float, default=0.5, help="m/s to time an unstamped plan"
        )
        return
    p.add_argument("--host", default="127.0.0.1", help="WebSocket address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765)")


def run(name: str, args: argparse.Namespace) -> int:
    if name == "ros2-bridge":
        from ssmp_ctrl.runtime.live_source import parse_address
        from ssmp_ctrl.runtime.ros2_bridge import Bridge

        ref = parse_address(args.reference) if args.reference else None
        bridge = Bridge(args.telemetry, ref, args.domain_id, args.namespace, args.rate,
                        args.path_speed)  # fmt: skip
        print(f"ros2-bridge: domain {args.domain_id}, topics rt/{args.namespace}…", flush=True)
        try:
            bridge.serve(max_s=args.max_s)
        finally:
            bridge.close()
        print(
            f"ros2-bridge: {bridge.records} records read ({bridge.reader.dropped} dropped), "
            f"published {bridge.published}, forwarded {bridge.forwarded}",
            flush=True,
        )
        return 0
    from ssmp_ctrl.runtime.live_view import serve

    stats = serve(args.telemetry, args.host, args.port, args.rate, args.max_s)
    print(f"live-view: {stats}", flush=True)
    return 0

"""ssmp: trajectory tracking for a skid-steering platform over CAN.

One module per command group, imported only for the command that runs, so that
`ssmp run` on the robot loads the runtime and its driver, and nothing of the
simulation or the reports. `main` catches the project's `SsmpError` once and prints
it as one line with exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from collections.abc import Sequence

from ssmp_ctrl.errors import SsmpError

EXIT_USAGE = 2

# command -> (module under ssmp_ctrl.cli, one-line help); the module has
# `add_arguments(name, parser)` and `run(name, args) -> exit code`.
COMMANDS: dict[str, tuple[str, str]] = {
    "check": ("check", "pre-flight: which drives answer, localization, bus load; enables nothing"),
    "run": ("robot", "controller against real drives"),
    "simulate": ("simulate", "offline closed loop, no CAN"),
    "sil": ("sil", "controller + SIL plant (thread or child process) on a bus"),
    "plant": ("sil", "the SIL plant alone, for a controller started elsewhere"),
    "replay": ("replay", "play a log onto a bus, or --check it offline"),
    "plot": ("replay", "figures of a log (decoded through dbc/)"),
    "send-path": ("send", "send timed waypoints (CSV) to a controller's --reference source"),
    "teleop": ("send", "send twists (keys, or lines V OMEGA on stdin) to a --reference source"),
    "export": ("export", "a run as MCAP (ROS 2 messages, CDR): Foxglove, ros2 bag"),
    "ros2-bridge": ("observers", "ROS 2 topics over DDS from a controller's telemetry (--ros2)"),
    "live-view": ("observers", "Foxglove WebSocket server on a controller's telemetry (--live)"),
    "frames": ("frames", "the frame table of the configured protocol (markdown)"),
    "reproduce": ("reports", "the paper's runs: docs/reproduction.md"),
    "comparison": ("reports", "paper vs slip-aware vs baseline: docs/comparison.md"),
    "sweep": ("reports", "robustness sweep of the laws: sweep.csv + sweep.md"),
    "faults": ("reports", "every injected fault in a lockstep SIL run: docs/faults.md"),
}


def _command_module(name: str):
    return importlib.import_module(f"ssmp_ctrl.cli.{COMMANDS[name][0]}")


def _chosen(argv: Sequence[str]) -> str | None:
    """The command named on the command line (the first word that is one), if any."""
    return next((a for a in argv if a in COMMANDS), None)


class UsageError(SsmpError):
    """A command line argparse refused: one line, like every other input error."""


class _Parser(argparse.ArgumentParser):
    """argparse without the usage block before its error: `--help` shows the usage."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(f"{message} (see `{self.prog} --help`)")


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The parser, with the options of the chosen command only (the others are listed)."""
    parser = _Parser(
        prog="ssmp",
        description=__doc__.split("\n\n")[0],
        epilog="`ssmp COMMAND --help` gives a command's options.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    chosen = _chosen(argv)
    for name, (_, text) in COMMANDS.items():
        p = sub.add_parser(name, help=text, description=text)
        if name == chosen:
            _command_module(name).add_arguments(name, p)
    return parser


EXIT_INTERRUPTED = 128 + signal.SIGINT


def _interrupt(signum: int, _frame) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser(argv).parse_args(argv)
    except SsmpError as exc:
        print(f"ssmp: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    # SIGTERM like SIGINT, outside the loop too (which takes both over while it runs,
    # so that its stop frames go out): start-up and tear-down unwind, the SIL plant child
    # is stopped, and the exit is one line with code 130.
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt)
    try:
        return _command_module(args.command).run(args.command, args)
    except SsmpError as exc:
        print(f"ssmp: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exc:
        print(f"ssmp: interrupted ({exc or 'SIGINT'})", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())

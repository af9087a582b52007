"""Real-time options for the robot computer: SCHED_FIFO priority, CPU affinity, mlockall."""

from __future__ import annotations

import ctypes
import ctypes.util
import os

from ssmp_ctrl.errors import SsmpError

MCL_CURRENT, MCL_FUTURE = 1, 2


class RealtimeError(SsmpError):
    """A real-time option that the system did not grant; the message says how to get it."""


def set_fifo_priority(priority: int) -> None:
    """Run this process under SCHED_FIFO at `priority` (1–99)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise RealtimeError(
            f"--rt-priority {priority}: not permitted (needs root, CAP_SYS_NICE, or an "
            "rtprio limit in /etc/security/limits.conf)"
        ) from None
    except (OSError, AttributeError, ValueError) as exc:
        raise RealtimeError(f"--rt-priority {priority}: {exc}") from None


def set_cpu(cpu: int) -> None:
    """Pin this process to one CPU."""
    try:
        os.sched_setaffinity(0, {cpu})
    except (OSError, AttributeError, ValueError, OverflowError) as exc:
        raise RealtimeError(f"--cpu {cpu}: {exc} (this machine has CPUs {_cpus()})") from None


def lock_memory() -> None:
    """mlockall(MCL_CURRENT | MCL_FUTURE): no page faults in the loop."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        raise RealtimeError(
            f"--lock-memory: mlockall failed: {os.strerror(err)} (raise `ulimit -l` "
            "or the memlock limit in /etc/security/limits.conf, or run with CAP_IPC_LOCK)"
        )


def _cpus() -> str:
    try:
        return ",".join(map(str, sorted(os.sched_getaffinity(0))))
    except (OSError, AttributeError):
        return "?"

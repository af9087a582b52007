"""The tracking laws by name: `make_controller` picks one by `params.law`.

- ``paper``: the paper's cascade, law (9) → law (10) with η3ref of (14)
  (`controller.Controller`, unchanged).
- ``slip-aware``: law (9) applied in the frame of the platform's velocity, so that the
  measured lateral slip η3 no longer leaves a standing error; law (10) and (14) as the
  paper's (`slip_aware.SlipAwareController`).
- ``baseline``: law (9) → diff_drive_controller wheel speeds → per-wheel PI velocity loops
  (`baseline.BaselineController`); no platform model.

Each has the interface of `controller.Controller`: ``step(measurement, t, dt) ->
ControlOutput`` and an ``eta3_ref`` attribute (0 for the baseline, which assumes no
lateral slip).
"""

from __future__ import annotations

import math
from typing import Protocol

from ssmp_ctrl.core.baseline import BaselineController
from ssmp_ctrl.core.controller import Controller, ControlOutput, Measurement
from ssmp_ctrl.core.slip_aware import SlipAwareController
from ssmp_ctrl.core.trajectory import Trajectory
from ssmp_ctrl.params import LAWS, Platform
from ssmp_ctrl.params import Controller as ControllerParams

LAW_CLASSES: dict[str, type] = {
    "paper": Controller,
    "slip-aware": SlipAwareController,
    "baseline": BaselineController,
}  # keys: ssmp_ctrl.params.LAWS (tests/test_lists.py)


class TrackingController(Protocol):
    """What the loops need of a law."""

    eta3_ref: float

    def step(self, m: Measurement, t: float, dt: float) -> ControlOutput: ...


def make_controller(
    platform: Platform, params: ControllerParams, trajectory: Trajectory
) -> TrackingController:
    """The controller of `params.law` (one of `ssmp_ctrl.params.LAWS`), on a
    time-scaled reference when `params.time_scaling.enabled` and the torque is limited."""
    if params.time_scaling.enabled and math.isfinite(params.torque_limit_Nm):
        from ssmp_ctrl.core.time_scaling import ScaledTrajectory, TimeScaledController

        scaled = ScaledTrajectory(trajectory)
        inner = _law(platform, params, scaled)
        return TimeScaledController(inner, scaled, params.torque_limit_Nm, params.time_scaling)
    return _law(platform, params, trajectory)


def _law(
    platform: Platform, params: ControllerParams, trajectory: Trajectory
) -> TrackingController:
    cls = LAW_CLASSES.get(params.law)
    if cls is None:
        raise ValueError(f"unknown law {params.law!r}; choose from {', '.join(LAWS)}")
    return cls(platform, params, trajectory)

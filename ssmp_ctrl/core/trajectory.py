"""Desired trajectories: the paper's circle and square, a figure-eight, a line, a CSV file.

Each gives, at time t, the desired pose (x_d, y_d, φ_d) and the unicycle velocities
(v_d, ω_d) with their derivatives (v̇_d, ω̇_d) that the derivative of eq. (9) needs.
"""

from __future__ import annotations

import csv
import functools
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from ssmp_ctrl.errors import InputError
from ssmp_ctrl.params import TRAJECTORIES


@dataclass(frozen=True)
class Desired:
    """The desired state at one instant; SI units, φ_d in rad (not wrapped)."""

    x: float
    y: float
    phi: float
    v: float
    omega: float
    v_dot: float
    omega_dot: float


class Trajectory(Protocol):
    """Anything that can say where the platform should be at time t."""

    default_duration_s: float

    def at(self, t: float) -> Desired: ...


def from_flat_outputs(
    x: float, y: float, d1: tuple[float, float], d2: tuple[float, float], d3: tuple[float, float]
) -> Desired:
    """Unicycle state from (x, y) and its first three time derivatives (differential flatness)."""
    (xd, yd), (xdd, ydd), (xddd, yddd) = d1, d2, d3
    v2 = xd * xd + yd * yd
    v = math.sqrt(v2)
    if v < 1e-9:
        raise TrajectoryError("desired speed is zero: the heading is undefined there")
    n = xd * ydd - yd * xdd  # v²·ω
    v_dot = (xd * xdd + yd * ydd) / v
    omega = n / v2
    omega_dot = (xd * yddd - yd * xddd) / v2 - 2 * n * v_dot / (v2 * v)
    return Desired(x, y, math.atan2(yd, xd), v, omega, v_dot, omega_dot)


@dataclass(frozen=True)
class Circle:
    """Circle of radius R at angular rate ω (§6: R = 10 m, ω = 0.1 rad/s), from the origin."""

    radius_m: float = 10.0
    omega_rad_s: float = 0.1

    @property
    def default_duration_s(self) -> float:
        return 60.0

    def at(self, t: float) -> Desired:
        R, w = self.radius_m, self.omega_rad_s
        return Desired(R * math.sin(w * t), R * (1 - math.cos(w * t)), w * t, R * w, w, 0.0, 0.0)


@dataclass(frozen=True)
class Square:
    """Square of side L at speed v_d, counter-clockwise from the origin; φ_d steps by π/2."""

    side_m: float = 10.0
    speed_mps: float = 0.5

    @property
    def default_duration_s(self) -> float:
        return 4 * self.side_m / self.speed_mps

    def at(self, t: float) -> Desired:
        leg_s = self.side_m / self.speed_mps
        k = math.floor(t / leg_s)
        phi = k * math.pi / 2
        s = self.speed_mps * (t - k * leg_s)
        corner_x, corner_y = ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0))[k % 4]
        return Desired(
            self.side_m * corner_x + s * math.cos(phi),
            self.side_m * corner_y + s * math.sin(phi),
            phi,
            self.speed_mps,
            0.0,
            0.0,
            0.0,
        )


@functools.lru_cache(maxsize=8)
def _corner_table(n: int = 20001) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One smooth corner of unit arc length: u ∈ [0, 1] and its (X(u), Y(u)) by the
    trapezoid rule on φ(u) = (π/2)(u − sin 2πu / 2π) (error < 1e-9 of the corner length)."""
    u = np.linspace(0.0, 1.0, n)
    phi = 0.5 * math.pi * (u - np.sin(2 * math.pi * u) / (2 * math.pi))
    du = u[1] - u[0]
    X = np.concatenate(([0.0], np.cumsum(0.5 * du * (np.cos(phi[1:]) + np.cos(phi[:-1])))))
    Y = np.concatenate(([0.0], np.cumsum(0.5 * du * (np.sin(phi[1:]) + np.sin(phi[:-1])))))
    return u, X, Y


@dataclass(frozen=True)
class SmoothSquare:
    """The square with each corner turned over `corner_m` of arc instead of a heading step:
    curvature κ(u) = (π/2)/L_c·(1 − cos 2πu) rises from 0 and falls back to 0, so heading
    and curvature stay continuous (ω̇_d is bounded); counter-clockwise at constant speed,
    from the origin at the start of the bottom side (the corners cut inside the square)."""

    side_m: float = 10.0
    speed_mps: float = 0.5
    corner_m: float = 0.25  # arc length of one corner, m

    @property
    def _cut_m(self) -> float:  # D: a corner moves D along and D across its two sides
        return self.corner_m * float(_corner_table()[1][-1])

    @property
    def _straight_m(self) -> float:
        return self.side_m - 2 * self._cut_m

    @property
    def default_duration_s(self) -> float:
        """Four sides and three corners: like the paper's square, a lap ends on a side."""
        return (4 * self._straight_m + 3 * self.corner_m) / self.speed_mps

    def at(self, t: float) -> Desired:
        v, L_c, S, D = self.speed_mps, self.corner_m, self._straight_m, self._cut_m
        leg_m = S + L_c
        dist = v * t
        k = math.floor(dist / leg_m)
        along = dist - k * leg_m
        if along <= S:  # on a side
            lx, ly, lphi, kappa, dkappa = along, 0.0, 0.0, 0.0, 0.0
        else:  # in the corner
            u = (along - S) / L_c
            uu, X, Y = _corner_table()
            lx = S + L_c * float(np.interp(u, uu, X))
            ly = L_c * float(np.interp(u, uu, Y))
            lphi = 0.5 * math.pi * (u - math.sin(2 * math.pi * u) / (2 * math.pi))
            kappa = 0.5 * math.pi / L_c * (1 - math.cos(2 * math.pi * u))
            dkappa = math.pi**2 / L_c**2 * math.sin(2 * math.pi * u)  # dκ/ds
        base = k * math.pi / 2
        # Where side k starts: the corners of earlier sides, each (S + D, D) turned by j·π/2.
        x0 = y0 = 0.0
        for j in range(k % 4):
            c, s = math.cos(j * math.pi / 2), math.sin(j * math.pi / 2)
            x0 += c * (S + D) - s * D
            y0 += s * (S + D) + c * D
        c, s = math.cos(base), math.sin(base)
        return Desired(
            x0 + c * lx - s * ly, y0 + s * lx + c * ly, base + lphi,
            v, v * kappa, 0.0, v * v * dkappa,
        )  # fmt: skip


@dataclass(frozen=True)
class FigureEight:
    """Lemniscate of Gerono x = A sin Ωt, y = (A/2) sin 2Ωt."""

    size_m: float = 10.0
    omega_rad_s: float = 0.1

    @property
    def default_duration_s(self) -> float:
        return 2 * math.pi / self.omega_rad_s

    def at(self, t: float) -> Desired:
        A, w = self.size_m, self.omega_rad_s
        s1, c1 = math.sin(w * t), math.cos(w * t)
        s2, c2 = math.sin(2 * w * t), math.cos(2 * w * t)
        return from_flat_outputs(
            A * s1,
            0.5 * A * s2,
            (A * w * c1, A * w * c2),
            (-A * w**2 * s1, -2 * A * w**2 * s2),
            (-A * w**3 * c1, -4 * A * w**3 * c2),
        )


@dataclass(frozen=True)
class Line:
    """Straight line along x at constant speed."""

    speed_mps: float = 1.0

    @property
    def default_duration_s(self) -> float:
        return 20.0

    def at(self, t: float) -> Desired:
        return Desired(self.speed_mps * t, 0.0, 0.0, self.speed_mps, 0.0, 0.0, 0.0)


class TrajectoryError(InputError):
    """A trajectory that cannot be followed; the message is one line."""


MIN_SPEED_MPS = 1e-3  # a sampled path slower than this anywhere is rejected
MAX_SAMPLES = 200_000  # rows of a trajectory file (an hour at 50 Hz and more)
MAX_CSV_BYTES = 20_000_000  # its size
MAX_COORDINATE_M = 1e4  # |x|, |y|: 10 km from the origin
MIN_SAMPLE_STEP_S = 1e-4  # samples closer in time than this are no path a robot follows


class SampledPath:
    """A path from `t,x,y` samples through a quintic interpolating spline (C⁴, so ω̇_d is smooth).

    Time runs from the first sample; past the last one the desired state is that of the
    last sample. The desired speed must stay positive throughout.
    """

    def __init__(self, t: np.ndarray, xy: np.ndarray):
        from scipy.interpolate import make_interp_spline  # only here: a slow import

        self._t_end = float(t[-1])
        self._t0 = float(t[0])
        spline = make_interp_spline(t, xy, k=5)
        self._splines = [spline] + [spline.derivative(n) for n in (1, 2, 3)]
        self.default_duration_s = self._t_end - self._t0

    @classmethod
    def from_csv(cls, path: str | Path) -> SampledPath:
        """Read a CSV with a header naming the columns t, x, y (s, m, m)."""
        path = Path(path)
        try:
            size = path.stat().st_size
            if size > MAX_CSV_BYTES:
                raise TrajectoryError(
                    f"{path}: {size / 1e6:.0f} MB; a trajectory file is at most "
                    f"{MAX_CSV_BYTES / 1e6:g} MB ({MAX_SAMPLES} samples)"
                )
            with path.open(newline="") as fh:
                rows = list(itertools.islice(csv.DictReader(fh), MAX_SAMPLES + 1))
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise TrajectoryError(f"{path}: cannot read: {exc}") from None
        if len(rows) > MAX_SAMPLES:
            raise TrajectoryError(f"{path}: more than {MAX_SAMPLES} samples")
        if not rows or not {"t", "x", "y"} <= set(rows[0]):
            raise TrajectoryError(f"{path}: needs a header with columns t,x,y")
        try:
            data = np.array([[float(r["t"]), float(r["x"]), float(r["y"])] for r in rows])
        except (TypeError, ValueError):
            bad = next(i for i, r in enumerate(rows, 2) if not _is_numeric_row(r))
            raise TrajectoryError(f"{path}: line {bad}: t, x, y must be numbers") from None
        if len(data) < 6:
            raise TrajectoryError(f"{path}: needs at least 6 samples, has {len(data)}")
        if not np.all(np.isfinite(data)):
            raise TrajectoryError(f"{path}: values must be finite")
        if np.any(np.abs(data[:, 1:]) > MAX_COORDINATE_M) or np.any(np.abs(data[:, 0]) > 1e6):
            raise TrajectoryError(
                f"{path}: x, y must be within ±{MAX_COORDINATE_M:g} m and t within ±1e6 s"
            )
        steps = np.diff(data[:, 0])
        if np.any(steps < MIN_SAMPLE_STEP_S):
            i = int(np.argmax(steps < MIN_SAMPLE_STEP_S)) + 3
            raise TrajectoryError(
                f"{path}: line {i}: t must increase by at least {MIN_SAMPLE_STEP_S:g} s"
            )
        try:
            path_obj = cls(data[:, 0], data[:, 1:])
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            raise TrajectoryError(f"{path}: no smooth path through the samples: {exc}") from None
        ts = np.linspace(data[0, 0], data[-1, 0], 20 * len(data))
        with np.errstate(all="ignore"):
            speed = np.hypot(*path_obj._splines[1](ts).T)
        slow = ~(speed >= MIN_SPEED_MPS)  # NaN counts as slow
        if np.any(slow):
            raise TrajectoryError(
                f"{path}: the path stops near t = {ts[int(np.argmax(slow))]:.3f} s "
                f"(speed below {MIN_SPEED_MPS * 1e3:g} mm/s: the heading is undefined)"
            )
        return path_obj

    def at(self, t: float) -> Desired:
        tc = min(self._t0 + t, self._t_end)
        p, d1, d2, d3 = (s(tc) for s in self._splines)
        return from_flat_outputs(p[0], p[1], (d1[0], d1[1]), (d2[0], d2[1]), (d3[0], d3[1]))


def _is_numeric_row(row: dict) -> bool:
    try:
        [float(row[k]) for k in ("t", "x", "y")]
    except (TypeError, ValueError):
        return False
    return True


DEFAULT_START_OFFSET = (0.5, -0.5, 0.2)  # m, m, rad: the paper gives no initial conditions


def offset_start(
    trajectory: Trajectory, offset: tuple[float, float, float] = DEFAULT_START_OFFSET
) -> tuple[float, float, float]:
    """The trajectory's start pose moved by `offset`: the default initial pose of a run."""
    d = trajectory.at(0.0)
    return (d.x + offset[0], d.y + offset[1], d.phi + offset[2])


@dataclass(frozen=True)
class Anchored:
    """`base` moved rigidly so that it starts at `pose` (x, y in m, φ in rad): turned by
    φ − φ_d(0) about its start, then translated there. v_d, ω_d and their derivatives are
    those of `base` (a rigid motion changes neither).

    The start d(0) is taken once, when anchored: a live reference (`core.live`) changes
    as its stream is applied, and its stream is moved by the transform of its first pose
    (at rest, where it started) to the robot's, whatever comes later."""

    base: Trajectory
    pose: tuple[float, float, float]
    start: Desired | None = None  # base.at(0) when anchored (None: taken now)

    def __post_init__(self) -> None:
        if self.start is None:
            object.__setattr__(self, "start", self.base.at(0.0))

    @property
    def default_duration_s(self) -> float:
        return self.base.default_duration_s

    def at(self, t: float) -> Desired:
        d0, d = self.start, self.base.at(t)
        assert d0 is not None  # set in __post_init__
        x, y, phi = self.pose
        turn = phi - d0.phi
        c, s = math.cos(turn), math.sin(turn)
        dx, dy = d.x - d0.x, d.y - d0.y
        return Desired(
            x + c * dx - s * dy, y + s * dx + c * dy, d.phi + turn,
            d.v, d.omega, d.v_dot, d.omega_dot,
        )  # fmt: skip


def anchored(trajectory: Trajectory, pose: tuple[float, float, float]) -> Trajectory:
    """`trajectory` placed with its start at `pose` (the robot's): translated and rotated."""
    return Anchored(trajectory, pose)


def make_trajectory(name: str, csv_path: str | Path | None = None) -> Trajectory:
    """The trajectory of a CLI name, or the one of `csv_path` when given."""
    if csv_path is not None:
        return SampledPath.from_csv(csv_path)
    if name not in TRAJECTORY_CLASSES:
        raise TrajectoryError(f"unknown trajectory {name!r}; choose from {', '.join(TRAJECTORIES)}")
    return TRAJECTORY_CLASSES[name]()


TRAJECTORY_CLASSES: dict[str, Callable[[], Trajectory]] = {
    "circle": Circle,
    "square": Square,
    "smooth-square": SmoothSquare,
    "figure8": FigureEight,
    "line": Line,
}  # keys: ssmp_ctrl.params.TRAJECTORIES (tests/test_lists.py)
CLOSED_TRAJECTORIES = ("circle", "square", "figure8")  # the default of sweeps and tuning

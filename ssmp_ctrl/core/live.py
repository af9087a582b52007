"""Live references: timed waypoints and twists streamed in while the loop runs.

Pure: no clock, no I/O. Every function takes the time on the run's trajectory clock
(`t`, s, the same `t` the controller steps on). `LiveTrajectory` is a `Trajectory`
whose `at(t)` is called once per cycle with increasing `t`; `apply(update, t)` replaces
the current segment at that cycle boundary, `tick(t)` applies the time-outs.

Continuity. η_r = (v_r/r, ω_r/r, η3ref) and η̇_r of eq. (9)–(10) depend on the desired
state through (x_d, y_d, φ_d, v_d, ω_d, v̇_d, ω̇_d); a new path is therefore blended in
from the current desired state over `blend_s` with a quintic smoothstep (zero slope at
both ends), all seven components and the derivative terms of the blend included, so
none of them jumps. A twist stream is re-planned from the current desired state: v_d,
ω_d follow the commands through critically damped second-order filters whose states
start at the current (v_d, v̇_d) and (ω_d, ω̇_d), and the pose integrates them.

Stops. A path whose stream goes silent for `path_timeout_s` (or that is about to run
out) is slowed down along itself: the path's time σ is warped, σ̇ falling from 1 to 0
over `stop_s` (σ̈ = 0 at both ends), so the platform comes to rest on the path, with
v̇_d = ω̇_d = 0 at the end. A twist stream silent for `cmd_timeout_s` (0.5 s, as
diff_drive_controller's) is commanded to zero and its filter brings it to rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ssmp_ctrl.core.trajectory import MIN_SPEED_MPS, Desired, TrajectoryError, from_flat_outputs
from ssmp_ctrl.params import LiveReference as LiveParams

MAX_WAYPOINTS = 2000  # one update at most (a UDP datagram holds ~1500 of them as JSON)


# --- updates --------------------------------------------------------------------------
@dataclass(frozen=True)
class PathUpdate:
    """Timed waypoints: rows (t, x, y) or (t, x, y, φ); t in s, only differences count
    (the first row is where the new path takes over). With φ the first row's heading
    picks the direction: against the path's tangent means the path is driven backwards."""

    points: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class TwistUpdate:
    """A velocity command: v (m/s, forwards) and ω (rad/s, counter-clockwise)."""

    v_mps: float
    omega_rad_s: float


@dataclass(frozen=True)
class StopUpdate:
    """Bring the reference to rest now: along the path, or by zero twist."""


Update = PathUpdate | TwistUpdate | StopUpdate


# --- small pure helpers -----------------------------------------------------------------
def smoothstep(tau: float) -> tuple[float, float]:
    """S(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on [0, 1] (clamped) and dS/dτ; S' = S'' = 0 at both ends."""
    if tau <= 0.0:
        return 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0
    t2 = tau * tau
    return t2 * tau * (10.0 - 15.0 * tau + 6.0 * t2), 30.0 * t2 * (1.0 - tau) ** 2


def stop_warp(tau: float, stop_s: float) -> tuple[float, float, float]:
    """Path time gained since the stop began, σ̇ and σ̈, at τ = elapsed/stop_s:
    σ̇ = 1 − S(τ), so σ covers stop_s/2 of path time in all."""
    tc = min(max(tau, 0.0), 1.0)
    integral_S = tc**4 * (2.5 - 3.0 * tc + tc * tc)  # ∫₀^τ S
    s, ds = smoothstep(tau)
    return stop_s * (tc - integral_S), 1.0 - s, -ds / stop_s


def at_rest(x: float, y: float, phi: float) -> Desired:
    return Desired(x, y, phi, 0.0, 0.0, 0.0, 0.0)


def time_scaled(d: Desired, sigma_dot: float, sigma_ddot: float) -> Desired:
    """The desired state of a path run with time σ(t): velocities scale by σ̇,
    accelerations gain σ̈ terms (v̇ = σ̈·v + σ̇²·dv/dσ)."""
    return Desired(
        d.x,
        d.y,
        d.phi,
        sigma_dot * d.v,
        sigma_dot * d.omega,
        sigma_ddot * d.v + sigma_dot**2 * d.v_dot,
        sigma_ddot * d.omega + sigma_dot**2 * d.omega_dot,
    )


def blend(old: Desired, new: Desired, s: float, s_dot: float) -> Desired:
    """(1 − s)·old + s·new, with ṡ's terms in v̇ and ω̇; φ_new is taken as given
    (unwrapped next to φ_old by the caller)."""

    def mix(a: float, b: float) -> float:
        return a + s * (b - a)

    return Desired(
        mix(old.x, new.x),
        mix(old.y, new.y),
        mix(old.phi, new.phi),
        mix(old.v, new.v),
        mix(old.omega, new.omega),
        mix(old.v_dot, new.v_dot) + s_dot * (new.v - old.v),
        mix(old.omega_dot, new.omega_dot) + s_dot * (new.omega - old.omega),
    )


def critically_damped(
    value: float, rate: float, target: float, omega_n: float, dt: float
) -> tuple[float, float]:
    """Exact step of ẍ = ω_n²(target − x) − 2ω_n·ẋ over dt with the target held."""
    e0 = value - target
    b = rate + omega_n * e0
    decay = math.exp(-omega_n * dt)
    return target + (e0 + b * dt) * decay, (rate - omega_n * b * dt) * decay


# --- segments: what the reference follows between two updates ----------------------------
class Rest:
    """Stand still at a pose."""

    def __init__(self, x: float, y: float, phi: float):
        self.desired = at_rest(x, y, phi)

    def at(self, t: float) -> Desired:
        return self.desired


class WaypointPath:
    """A path splined through timed waypoints, as the CSV paths are (quintic from six
    points up; cubic for four or five, whose ω̇_d may step at the inner waypoints),
    started at `t_start` and stopped by a time warp.

    `stop_at` is the run time the deceleration begins; it is set when the update
    arrives so that the platform comes to rest exactly at the last waypoint, and moved
    earlier (never into the past) by `stop(t)`."""

    def __init__(self, points: np.ndarray, t_start: float, params: LiveParams, heading_ref: float):
        from scipy.interpolate import make_interp_spline  # only here: a slow import

        t = points[:, 0] - points[0, 0]
        xy = points[:, 1:3]
        k = min(5, len(t) - 1)
        spline = make_interp_spline(t, xy, k=k)
        self._splines = [spline] + [spline.derivative(n) for n in (1, 2, 3)]
        self.duration_s = float(t[-1])
        grid = np.linspace(0.0, self.duration_s, max(50, 20 * len(t)))
        speed = np.hypot(*self._splines[1](grid).T)
        if float(speed.min()) < MIN_SPEED_MPS:
            at = float(grid[int(np.argmin(speed))])
            raise TrajectoryError(
                f"path update: the path stops near t = {at:.3f} s (speed below "
                f"{MIN_SPEED_MPS * 1e3:g} mm/s: the heading is undefined)"
            )
        d1 = self._splines[1](0.0)
        tangent = math.atan2(d1[1], d1[0])
        self.reverse = points.shape[1] > 3 and math.cos(points[0, 3] - tangent) < 0.0
        self.t_start = t_start
        self.stop_s = params.stop_s
        # heading offset by 2πk next to the reference's heading, so blends turn the short way
        first = self._path_at(0.0).phi
        self._phi_offset = 2 * math.pi * round((heading_ref - first) / (2 * math.pi))
        self.stop_at = t_start + max(0.0, self.duration_s - 0.5 * params.stop_s)
        self._stop_len = min(params.stop_s, 2.0 * self.duration_s)

    def _path_at(self, sigma: float) -> Desired:
        sc = min(max(sigma, 0.0), self.duration_s)
        p, d1, d2, d3 = (s(sc) for s in self._splines)
        if self.reverse:
            # the same curve driven backwards: heading of −ṗ, v < 0 (ω, ω̇ unchanged)
            d1, d2, d3 = -d1, -d2, -d3
            d = from_flat_outputs(p[0], p[1], (d1[0], d1[1]), (d2[0], d2[1]), (d3[0], d3[1]))
            return Desired(d.x, d.y, d.phi, -d.v, d.omega, -d.v_dot, d.omega_dot)
        return from_flat_outputs(p[0], p[1], (d1[0], d1[1]), (d2[0], d2[1]), (d3[0], d3[1]))

    def stop(self, t: float) -> None:
        """Decelerate from t on (if not already stopping earlier)."""
        if t < self.stop_at:
            self.stop_at = t
            self._stop_len = min(self.stop_s, 2.0 * max(0.0, self.duration_s - self._sigma_free(t)))

    def _sigma_free(self, t: float) -> float:
        return t - self.t_start

    def stopped_by(self) -> float:
        """Run time from which the path is at rest."""
        return self.stop_at + self._stop_len

    def at(self, t: float) -> Desired:
        if t <= self.stop_at or self._stop_len <= 0.0:
            sigma, sigma_dot, sigma_ddot = self._sigma_free(t), 1.0, 0.0
            if self._stop_len <= 0.0 and t > self.stop_at:
                sigma, sigma_dot = self._sigma_free(self.stop_at), 0.0
        else:
            gained, sigma_dot, sigma_ddot = stop_warp(
                (t - self.stop_at) / self._stop_len, self._stop_len
            )
            sigma = self._sigma_free(self.stop_at) + gained
        d = self._path_at(sigma)
        d = Desired(d.x, d.y, d.phi + self._phi_offset, d.v, d.omega, d.v_dot, d.omega_dot)
        return time_scaled(d, sigma_dot, sigma_ddot)


class TwistIntegrator:
    """The desired pose integrated from filtered (v, ω) commands, from a given state."""

    def __init__(self, start: Desired, t: float, params: LiveParams):
        self.x, self.y, self.phi = start.x, start.y, start.phi
        self.v, self.a = start.v, start.v_dot
        self.omega, self.alpha = start.omega, start.omega_dot
        self.v_cmd = self.omega_cmd = 0.0
        self.t = t
        self.omega_n = 1.0 / params.twist_time_constant_s

    def command(self, v_mps: float, omega_rad_s: float) -> None:
        self.v_cmd, self.omega_cmd = v_mps, omega_rad_s

    def at(self, t: float) -> Desired:
        dt = t - self.t
        if dt > 0.0:
            v0, w0 = self.v, self.omega
            self.v, self.a = critically_damped(v0, self.a, self.v_cmd, self.omega_n, dt)
            self.omega, self.alpha = critically_damped(
                w0, self.alpha, self.omega_cmd, self.omega_n, dt
            )
            v_mid, w_mid = 0.5 * (v0 + self.v), 0.5 * (w0 + self.omega)
            heading_mid = self.phi + 0.5 * w_mid * dt
            self.x += v_mid * dt * math.cos(heading_mid)
            self.y += v_mid * dt * math.sin(heading_mid)
            self.phi += w_mid * dt
            self.t = t
        return Desired(self.x, self.y, self.phi, self.v, self.omega, self.a, self.alpha)


class Blend:
    """From `old` to `new` over [t0, t0 + length]; both keep running meanwhile."""

    def __init__(self, old, new, t0: float, length_s: float):
        self.old, self.new, self.t0, self.length_s = old, new, t0, length_s

    def done(self, t: float) -> bool:
        return t >= self.t0 + self.length_s

    def at(self, t: float) -> Desired:
        d_new = self.new.at(t)
        if self.done(t):
            return d_new
        s, ds = smoothstep((t - self.t0) / self.length_s)
        return blend(self.old.at(t), d_new, s, ds / self.length_s)


def prepare() -> None:
    """Import the spline code now, not when the first path arrives in the real-time loop
    (importing scipy takes ~1–2 s here)."""
    import scipy.interpolate  # noqa: F401


# --- the trajectory the controller follows ------------------------------------------------
def parse_points(rows) -> np.ndarray:
    """Rows of 3 or 4 numbers → an array, or a one-line `TrajectoryError`."""
    try:
        pts = np.array(rows, dtype=float)
    except (TypeError, ValueError):
        raise TrajectoryError("path update: points must be rows of numbers") from None
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise TrajectoryError("path update: points must be rows (t, x, y) or (t, x, y, phi)")
    if not 4 <= len(pts) <= MAX_WAYPOINTS:
        raise TrajectoryError(f"path update: needs 4 to {MAX_WAYPOINTS} points, has {len(pts)}")
    if not np.all(np.isfinite(pts)):
        raise TrajectoryError("path update: values must be finite")
    if np.any(np.diff(pts[:, 0]) <= 0):
        raise TrajectoryError("path update: t must increase strictly")
    return pts


@dataclass
class LiveStats:
    """What the live reference did with the updates it was given."""

    paths: int = 0
    twists: int = 0
    stops: int = 0
    rejected: int = 0
    timeouts: int = 0  # silent streams brought to rest
    last_error: str | None = None
    mode: str = "rest"  # rest, path, twist
    applied_at: list[tuple[float, str]] = field(default_factory=list)  # (t, kind), first 1000


class LiveTrajectory:
    """A `Trajectory` fed by updates at cycle boundaries; starts at rest at `start`."""

    default_duration_s = math.inf  # runs until stopped (or --duration)

    def __init__(self, start: tuple[float, float, float], params: LiveParams | None = None):
        self.params = params or LiveParams()
        self._segment = Rest(*start)
        self._twist: TwistIntegrator | None = None
        self._path: WaypointPath | None = None
        self._last_update_t = 0.0
        self._last: Desired = self._segment.at(0.0)
        self._t = 0.0
        self.stats = LiveStats()

    @property
    def mode(self) -> str:
        return self.stats.mode

    def at(self, t: float) -> Desired:
        if isinstance(self._segment, Blend) and self._segment.done(t):
            self._segment = self._segment.new
        self._last = self._segment.at(t)
        self._t = t
        return self._last

    def current(self) -> Desired:
        """The desired state returned last."""
        return self._last

    def apply(self, update: Update, t: float) -> bool:
        """Take one update at the cycle boundary t (before `at(t)`); False if rejected
        (the reason in `stats.last_error`; the reference goes on unchanged)."""
        try:
            self._apply(update, t)
        except TrajectoryError as exc:
            self.stats.rejected += 1
            self.stats.last_error = str(exc)
            return False
        self._last_update_t = t
        if len(self.stats.applied_at) < 1000:
            self.stats.applied_at.append((t, type(update).__name__))
        return True

    def _apply(self, update: Update, t: float) -> None:
        now = self._segment.at(t)  # the state the new segment starts from
        if isinstance(update, TwistUpdate):
            if not (math.isfinite(update.v_mps) and math.isfinite(update.omega_rad_s)):
                raise TrajectoryError("twist update: v and omega must be finite")
            if self._twist is None or self._segment is not self._twist:
                self._twist = TwistIntegrator(now, t, self.params)
                self._segment, self._path = self._twist, None
            self._twist.command(update.v_mps, update.omega_rad_s)
            self.stats.twists += 1
            self.stats.mode = "twist"
        elif isinstance(update, PathUpdate):
            path = WaypointPath(parse_points(update.points), t, self.params, now.phi)
            self._segment = Blend(self._segment, path, t, self.params.blend_s)
            self._path, self._twist = path, None
            self.stats.paths += 1
            self.stats.mode = "path"
        else:
            self._stop(t)
            self.stats.stops += 1

    def _stop(self, t: float) -> None:
        if self._twist is not None:
            self._twist.command(0.0, 0.0)
        elif self._path is not None:
            self._path.stop(t)

    def tick(self, t: float) -> None:
        """The time-outs, at the cycle boundary t: a silent stream is brought to rest."""
        silent = t - self._last_update_t
        p = self.params
        if self._twist is not None and silent > p.cmd_timeout_s:
            if self._twist.v_cmd or self._twist.omega_cmd:
                self._twist.command(0.0, 0.0)
                self.stats.timeouts += 1
        elif self._path is not None and silent > p.path_timeout_s and t < self._path.stop_at:
            self._path.stop(t)
            self.stats.timeouts += 1

"""A run's time series and its summary figures; shared by `simulate`, `sil`, `run` and `plot`."""

from __future__ import annotations

import csv
import math
from array import array
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ssmp_ctrl.core.controller import ControlOutput, Measurement
from ssmp_ctrl.params import Platform

COLUMNS = (
    "t_s", "x_m", "y_m", "phi_rad", "x_d_m", "y_d_m", "phi_d_rad",
    "e_x_m", "e_y_m", "e_phi_rad", "eta1_rad_s", "eta2_rad_s", "eta3_rad_s",
    "eta1_r_rad_s", "eta2_r_rad_s", "eta3_ref_rad_s",
    "tau1_Nm", "tau2_Nm", "tau3_Nm", "tau4_Nm", "v_lat_mps",
)  # fmt: skip


@dataclass
class TimeSeries:
    """One row per control cycle, in the order of `COLUMNS`, stored flat as doubles
    (168 bytes a row, and nothing for the garbage collector to walk in a long run)."""

    wheel_radius_m: float
    data: array = field(default_factory=lambda: array("d"))

    def __len__(self) -> int:
        return len(self.data) // len(COLUMNS)

    def append(self, t: float, m: Measurement, out: ControlOutput) -> None:
        self.data.extend(self.row(t, m, out))

    def row(self, t: float, m: Measurement, out: ControlOutput) -> tuple[float, ...]:
        """One cycle's values, in the order of `COLUMNS`."""
        d, e, er = out.desired, out.error, out.eta_r
        return (t, m.x, m.y, m.phi, d.x, d.y, d.phi, e.e_x, e.e_y, e.e_phi, *m.eta, *er,
                *out.tau, self.wheel_radius_m * m.eta[2])  # fmt: skip

    def array(self) -> np.ndarray:
        return np.array(self.data, dtype=float).reshape(-1, len(COLUMNS))

    def column(self, name: str) -> np.ndarray:
        return self.array()[:, COLUMNS.index(name)]

    def decimated(self, max_rows: int = 20_000) -> TimeSeries:
        """Every k-th row (k = ⌈n / max_rows⌉): what a figure of a long run is drawn from."""
        k = -(-len(self) // max_rows) if len(self) > max_rows else 1
        if k == 1:
            return self
        out = TimeSeries(self.wheel_radius_m)
        out.data.frombytes(np.ascontiguousarray(self.array()[::k]).tobytes())
        return out

    def write_csv(self, path: Path) -> None:
        with path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(COLUMNS)
            for row in self.array():  # one row of Python floats at a time, not the whole run
                w.writerow(row.tolist())


METRICS = (
    "rms_position_error_m", "final_position_error_m", "max_position_error_m",
    "final_abs_heading_error_rad", "final_abs_course_error_rad", "max_abs_torque_Nm",
    "energy_J", "max_abs_lateral_slip_mps",
)  # fmt: skip


def _run_terms(pos_err_m, eta_rad_s, tau_Nm, dt_s: float, p: Platform) -> np.ndarray:
    """The additive and extreme terms of a block of rows: [n, Σe², max e, max|τ|, energy,
    max|η3|] (NaN kept: a non-finite row makes the figures it enters NaN)."""
    eta1, eta2, eta3 = eta_rad_s[:, 0], eta_rad_s[:, 1], eta_rad_s[:, 2]
    left, right = eta1 - p.b * eta2, eta1 + p.b * eta2
    wheel = np.column_stack([left, left, right, right])  # θ̇_i = η1 ∓ b·η2
    return np.array([
        len(pos_err_m), np.sum(pos_err_m**2), np.max(pos_err_m), np.max(np.abs(tau_Nm)),
        np.sum(np.abs(tau_Nm * wheel)) * dt_s, np.max(np.abs(eta3)),
    ])  # fmt: skip


def _tail_terms(pos_err_m, heading_err_rad, eta_rad_s) -> np.ndarray:
    """[n, Σe, Σ|e_φ|, Σ|course error|] of the final rows; the course error is the heading
    error less the slip angle atan2(η3, η1) (the velocity points at φ − that), wrapped."""
    d_phi = heading_err_rad - np.arctan2(eta_rad_s[:, 2], eta_rad_s[:, 0])
    course = np.abs((d_phi + np.pi) % (2 * np.pi) - np.pi)
    return np.array([
        len(pos_err_m), np.sum(pos_err_m), np.sum(np.abs(heading_err_rad)), np.sum(course),
    ])  # fmt: skip


def _combine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Two blocks' `_run_terms` as one: sums add, extremes take the larger (NaN kept)."""
    return np.array([a[0] + b[0], a[1] + b[1], np.maximum(a[2], b[2]),
                     np.maximum(a[3], b[3]), a[4] + b[4], np.maximum(a[5], b[5])])  # fmt: skip


def _figures(run: np.ndarray, tail: np.ndarray, p: Platform) -> dict[str, float]:
    n, sum_sq, max_e, max_tau, energy, max_eta3 = run
    n_tail, sum_e, sum_phi, sum_course = tail
    return {
        "rms_position_error_m": float(np.sqrt(sum_sq / n)),
        "final_position_error_m": float(sum_e / n_tail),
        "max_position_error_m": float(max_e),
        "final_abs_heading_error_rad": float(sum_phi / n_tail),
        "final_abs_course_error_rad": float(sum_course / n_tail),
        "max_abs_torque_Nm": float(max_tau),
        "energy_J": float(energy),
        "max_abs_lateral_slip_mps": float(max_eta3 * p.r),
    }


def tracking_figures(
    pos_err_m: np.ndarray,
    heading_err_rad: np.ndarray,
    eta_rad_s: np.ndarray,
    tau_Nm: np.ndarray,
    dt_s: float,
    p: Platform,
) -> dict[str, float]:
    """The `METRICS` of a run, one value per row of each array (n ≥ 1 rows).

    pos_err_m: ‖(e_x, e_y)‖; heading_err_rad: e_φ; eta_rad_s: n × 3 (η1, η2, η3);
    tau_Nm: n × 4 wheel torques. 'final' is the mean over the last 10 % of the rows;
    the course error is the heading error less the slip angle atan2(η3, η1), wrapped;
    the energy is ∫ Σ|τ_i·θ̇_i| dt with θ̇_i = η1 ∓ b·η2, each row standing for `dt_s`;
    the lateral slip is r·η3. `RunningFigures` computes the same a block at a time."""
    k = len(pos_err_m) - max(1, len(pos_err_m) // 10)
    run = _run_terms(pos_err_m, eta_rad_s, tau_Nm, dt_s, p)
    return _figures(run, _tail_terms(pos_err_m[k:], heading_err_rad[k:], eta_rad_s[k:]), p)


_T, _E_X, _E_Y, _E_PHI = (COLUMNS.index(c) for c in ("t_s", "e_x_m", "e_y_m", "e_phi_rad"))
_ETA = slice(COLUMNS.index("eta1_rad_s"), COLUMNS.index("eta3_rad_s") + 1)
_TAU = slice(COLUMNS.index("tau1_Nm"), COLUMNS.index("tau4_Nm") + 1)


class RunningFigures:
    """`tracking_figures` of a run's rows (`COLUMNS`), fed a block at a time, in constant
    memory: `add` takes blocks in run order; 'final' (the last 10 %) is known only at the
    end, so `summary` takes those rows (`tail_rows()` of them) as one array or as blocks.
    The runtime streams its rows to timeseries.csv and reads that many back from the
    file's end (runtime/series.py): a second pass over the tail only."""

    def __init__(self, p: Platform, dt_s: float):
        self.p, self.dt_s = p, dt_s
        self.n = 0
        self._run: np.ndarray | None = None
        self._t_first = math.nan
        self._t_last = math.nan

    def add(self, block: np.ndarray) -> None:
        if len(block) == 0:
            return
        pos_err = np.hypot(block[:, _E_X], block[:, _E_Y])
        terms = _run_terms(pos_err, block[:, _ETA], block[:, _TAU], self.dt_s, self.p)
        self._run = terms if self._run is None else _combine(self._run, terms)
        if self.n == 0:
            self._t_first = float(block[0, _T])
        self.n += len(block)
        self._t_last = float(block[-1, _T])

    def tail_rows(self) -> int:
        return max(1, self.n // 10)

    def summary(
        self,
        tail: np.ndarray | Iterable[np.ndarray],
        diverged: bool = False,
        reason: str | None = None,
    ) -> dict:
        """The figures (None where not finite: JSON has no NaN) and the run's extent."""
        if self.n == 0 or self._run is None:
            return {"diverged": diverged, "reason": reason, "cycles": 0}
        blocks = [tail] if isinstance(tail, np.ndarray) else tail
        acc = np.zeros(4)
        for b in blocks:
            acc += _tail_terms(np.hypot(b[:, _E_X], b[:, _E_Y]), b[:, _E_PHI], b[:, _ETA])
        if acc[0] != self.tail_rows():
            raise ValueError(f"tail of {acc[0]:.0f} rows, expected {self.tail_rows()}")
        figures = _figures(self._run, acc, self.p)
        return {
            **{k: v if math.isfinite(v) else None for k, v in figures.items()},
            "diverged": diverged,
            "reason": reason,
            "cycles": self.n,
            "duration_s": self._t_last - self._t_first,
        }


def summarize(
    ts: TimeSeries,
    p: Platform,
    dt_s: float,
    diverged: bool = False,
    reason: str | None = None,
) -> dict:
    """The figures of `summary.json` (`RunningFigures` in one block, so a streamed run gets
    the same). `p` is the controller's platform (its r makes η3 the lateral slip the
    controller measured), `dt_s` the control period."""
    a = ts.array()
    figures = RunningFigures(p, dt_s)
    figures.add(a)
    return figures.summary(a[len(a) - figures.tail_rows() :], diverged, reason)

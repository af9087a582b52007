"""Bounded memory (issue 11, point 3): what a run keeps grows with nothing but its
configuration. The RSS per hour is measured in bench/ (`bench/soak.py`), not asserted."""

from __future__ import annotations

import io
import math
import random
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from can_helpers import run_in_process, spec_for

from ssmp_ctrl.core.record import COLUMNS, TimeSeries, summarize
from ssmp_ctrl.params import Config, Platform
from ssmp_ctrl.runtime import series as series_module
from ssmp_ctrl.runtime.percentiles import BINS, Durations
from ssmp_ctrl.runtime.series import StreamedSeries

P = Platform()
DT = 0.002


def _exact(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q / 100 * len(s)))] * 1e6


@pytest.mark.parametrize("seed", range(5))
def test_percentiles_are_the_sorted_ones_to_the_microsecond(seed: int) -> None:
    rng = random.Random(seed)
    values = [rng.lognormvariate(-7.5, 1.2) for _ in range(rng.randint(1, 5000))]
    values += [rng.uniform(0.07, 0.3) for _ in range(rng.randint(0, 20))]  # beyond the bins
    values += [0.0, -1e-7]  # a deadline met exactly; clock rounding
    d = Durations()
    for v in values:
        d.append(v)
    assert len(d) == len(values)
    for q in (0.0, 1.0, 50.0, 90.0, 99.0, 99.9):
        exact = _exact([max(v, 0.0) for v in values], q)
        got = d.percentile(q)
        assert got is not None
        if exact < BINS:
            assert got <= exact < got + 1.0  # rounded down to the µs
        else:
            assert got == pytest.approx(exact, rel=1e-12)
    assert d.percentile(100.0) == pytest.approx(max(values) * 1e6)


def test_empty_and_constant_size() -> None:
    d = Durations()
    assert d.percentile(50.0) is None
    size = d.counts.buffer_info()[1]
    for _ in range(100_000):
        d.append(0.0004)
    assert d.counts.buffer_info()[1] == size and len(d.longer) == 0
    assert d.percentile(50.0) == float(int(0.0004 * 1e6))


# --- the streamed time series -----------------------------------------------------------------
def _rows(n: int, seed: int = 0, nan_at: int | None = None) -> list[tuple]:
    """(t, Measurement-like, ControlOutput-like) rows with every column distinct."""
    rng = random.Random(seed)
    rows = []
    for k in range(n):
        r = [rng.uniform(-2, 2) for _ in range(20)]
        if k == nan_at:
            r[7] = math.nan
        m = SimpleNamespace(x=r[0], y=r[1], phi=r[2], eta=(r[3], r[4], r[5]))
        out = SimpleNamespace(
            desired=SimpleNamespace(x=r[6], y=r[7], phi=r[8]),
            error=SimpleNamespace(e_x=r[9], e_y=r[10], e_phi=r[11]),
            eta_r=(r[12], r[13], r[14]),
            tau=(r[15], r[16], r[17], r[18]),
        )
        rows.append((k * 0.002, m, out))
    return rows


@pytest.fixture
def small_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    """Chunks of 64 rows and a figure series of 100 rows: a few thousand rows exercise
    what an hour does with the real sizes."""
    monkeypatch.setattr(series_module, "CHUNK_ROWS", 64)
    monkeypatch.setattr(series_module, "READ_ROWS", 64)
    monkeypatch.setattr(series_module, "KEPT_ROWS", 100)


@pytest.mark.parametrize("n", [1, 9, 64, 65, 3001])
def test_streamed_series_is_the_in_memory_one(tmp_path: Path, small_chunks: None, n: int) -> None:
    rows = _rows(n, seed=n)
    ts, streamed = TimeSeries(P.r), StreamedSeries(tmp_path / "timeseries.csv", P, DT)
    for i, row in enumerate(rows):
        ts.append(*row)
        streamed.append(*row)
        if i % 3:  # the loop calls `slack` every cycle; without it, rows wait (bounded)
            streamed.slack()
    assert len(streamed) == len(ts) == n
    got, want = streamed.summary(), summarize(ts, P, DT)
    assert got.keys() == want.keys() and got["cycles"] == n
    for key, value in want.items():
        assert got[key] == (pytest.approx(value, rel=1e-12) if isinstance(value, float) else value)
    expected = tmp_path / "in-memory.csv"
    ts.write_csv(expected)
    assert (tmp_path / "timeseries.csv").read_bytes() == expected.read_bytes()
    assert np.array_equal(streamed.array(), ts.array())
    kept = streamed.decimated().array()
    assert len(kept) <= 100
    assert np.array_equal(kept, ts.array()[:: streamed.stride])  # uniform in time
    if n > 100:
        assert streamed.stride > 1


def test_streamed_rows_are_the_csv_writer_bytes_for_any_double(tmp_path: Path) -> None:
    """The streamed rows are formatted with one `%` operation, not csv.writer: the same
    bytes as `TimeSeries.write_csv` (csv.writer) for the doubles repr spells differently
    (signed zero, NaN, infinities, subnormals, exponents, integral values)."""
    special = [-0.0, 0.0, math.nan, math.inf, -math.inf, 5e-324, 1e-300, 1e150,
               -3.0, 2.0**53, 0.1, 1 / 3]  # fmt: skip
    rows = _rows(len(special))
    for (_, m, out), value in zip(rows, special, strict=True):
        m.x = value
        out.tau = (value, -value, value, value)
    ts, streamed = TimeSeries(P.r), StreamedSeries(tmp_path / "timeseries.csv", P, DT)
    for row in rows:
        ts.append(*row)
        streamed.append(*row)
        streamed.slack()
    streamed.close()
    ts.write_csv(tmp_path / "in-memory.csv")
    assert (tmp_path / "timeseries.csv").read_bytes() == (tmp_path / "in-memory.csv").read_bytes()


@pytest.mark.parametrize("slack", [True, False])
def test_rows_reach_the_file_as_the_run_goes(
    tmp_path: Path, small_chunks: None, slack: bool
) -> None:
    """With `slack` after each row (as the loop calls it) each row goes into the file's
    buffer in that cycle: on disk, all but at most one buffer's worth (8 KiB) of them,
    whatever the run's length. Without `slack` calls, at most 2 · CHUNK_ROWS rows more
    wait unformatted."""
    path = tmp_path / "timeseries.csv"
    streamed = StreamedSeries(path, P, DT)
    for row in _rows(3000):
        streamed.append(*row)
        if slack:
            streamed.slack()
    on_disk = path.stat().st_size
    streamed.close()
    whole = path.stat().st_size
    lines = path.read_text().splitlines()
    assert len(lines) == 1 + 3000
    waiting = 0 if slack else sum(len(x) + 1 for x in lines[-2 * series_module.CHUNK_ROWS :])
    assert whole > 100 * io.DEFAULT_BUFFER_SIZE
    assert whole - io.DEFAULT_BUFFER_SIZE - waiting <= on_disk < whole


def test_a_non_finite_row_makes_the_figures_none(tmp_path: Path, small_chunks: None) -> None:
    rows = _rows(500, nan_at=30)
    ts, streamed = TimeSeries(P.r), StreamedSeries(tmp_path / "timeseries.csv", P, DT)
    for row in rows:
        ts.append(*row)
        streamed.append(*row)
    got, want = streamed.summary(True, "non-finite"), summarize(ts, P, DT, True, "non-finite")
    assert got == want


def test_decimated_figure_series_of_an_offline_run() -> None:
    ts = TimeSeries(P.r)
    for row in _rows(50):
        ts.append(*row)
    assert ts.decimated(20).array().shape == (17, len(COLUMNS))  # every 3rd row
    assert np.array_equal(ts.decimated(20).array(), ts.array()[::3])
    assert ts.decimated(50) is ts


def test_a_run_streams_its_series_and_summary(tmp_path: Path) -> None:
    """A lockstep SIL run: summary.json's figures are those of timeseries.csv read back."""
    run = run_in_process(Config(), spec_for(1.0), tmp_path)
    a = np.loadtxt(tmp_path / "timeseries.csv", delimiter=",", skiprows=1, ndmin=2)
    assert len(a) == run.summary["cycles"] == len(run.result.series) == 500
    ts = TimeSeries(Config().platform.r)
    ts.data.frombytes(a.tobytes())
    for key, value in summarize(ts, P, DT).items():
        assert run.summary[key] == (
            pytest.approx(value, rel=1e-12) if isinstance(value, float) else value
        )

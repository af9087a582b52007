"""The comparison report: its baseline-tuning paragraph says what the search measured (or
that it did not run), and a small comparison run writes the report from its runs."""

from __future__ import annotations

import pytest

from ssmp_ctrl.params import Baseline
from ssmp_ctrl.reports.comparison import baseline_tuning_text, write_comparison
from ssmp_ctrl.reports.tuning import TUNE_TRAJECTORIES, select


def _row(kp: float, ki: float, cost: float, peak: float) -> dict:
    row = {"kp": kp, "ki": ki, "cost": cost}
    for t in TUNE_TRAJECTORIES:
        row[t] = cost
        row[f"{t}_max_torque_Nm"] = peak
    return row


def test_tuning_text_tabulates_the_rows_it_is_given_and_checks_the_default() -> None:
    bl = Baseline()
    rows = [
        _row(20.0, 3200.0, 0.2700, 357.0),
        _row(bl.kp_Nm_s_per_rad, bl.ki_Nm_per_rad, 0.2710, 176.0),
        _row(80.0, 0.0, 0.3463, 1108.0),
    ]
    text = baseline_tuning_text((select(rows), rows))
    assert "| **10** | **800** |" in text and "**176** (picked)" in text
    assert "| 80 | 0 |" in text  # the best P-only pair
    assert "is `params.Baseline`'s default." in text
    other = [_row(5.0, 400.0, 0.2600, 127.0), *rows]
    assert "is NOT `params.Baseline`'s default (10, 800)" in baseline_tuning_text(
        (select(other), other)
    )


def test_tuning_text_without_the_search_says_so() -> None:
    text = baseline_tuning_text(None)
    assert "not run by this report (`--no-tuning`)" in text and "|---" not in text


@pytest.mark.slow
def test_a_small_comparison_writes_its_report(tmp_path) -> None:
    path = write_comparison(
        tmp_path, workers=1, progress=False, samples={"mismatch": 1, "sensing": 1},
        tuning=False, saturation=False,
    )  # fmt: skip
    text = path.read_text()
    assert "27 runs" in text  # 3 laws × 3 trajectories × (exact, 1 mismatch, 1 sensing)
    assert "not run by this report (`--no-tuning`)" in text
    assert (tmp_path / "figures" / "comparison" / "comparison.csv").exists()

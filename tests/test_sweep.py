"""Robustness sweeps: the sweep's loop against `simulate`, reproducibility (same seed →
same table, whatever runs them), divergence recorded, the Dask path, the CLI."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from ssmp_ctrl.cli import main
from ssmp_ctrl.core.trajectory import Circle, offset_start
from ssmp_ctrl.params import Config
from ssmp_ctrl.reports.sweep import (
    Scenario,
    csv_text,
    grid_scenarios,
    markdown_table,
    random_scenarios,
    run_scenario,
    run_sweep,
)
from ssmp_ctrl.sim.closed_loop import simulate

pytestmark = pytest.mark.slow  # sweeps on process pools and Dask

SMALL = {"laws": ("paper", "baseline"), "trajectories": ("circle",), "duration_s": 1.0}


def test_a_nominal_scenario_is_the_lockstep_simulation() -> None:
    """No mismatch, noise or delay: the sweep's loop gives `simulate`'s figures exactly."""
    for law in ("paper", "slip-aware", "baseline"):
        row = run_scenario(Scenario(law=law, trajectory="circle", duration_s=3.0))
        c = Config()
        cfg = dataclasses.replace(c, controller=dataclasses.replace(c.controller, law=law))
        ref = simulate(cfg, Circle(), 3.0, offset_start(Circle())).summary
        for key in ("rms_position_error_m", "final_position_error_m", "max_abs_torque_Nm",
                    "final_abs_heading_error_rad", "max_abs_lateral_slip_mps"):  # fmt: skip
            assert row[key] == pytest.approx(ref[key], rel=1e-12), (law, key)
        assert not row["diverged"]


def test_same_seed_same_table_and_another_seed_another() -> None:
    """Two samples × two laws with mismatch, noise and delay: run in this process and in
    a pool of two processes, the CSV and the markdown are identical text; seed 4 differs."""
    scs = random_scenarios(2, 3, **SMALL)
    here = run_sweep(scs, workers=1, progress=False)
    pool = run_sweep(random_scenarios(2, 3, **SMALL), workers=2, progress=False)
    assert csv_text(here) == csv_text(pool)
    assert markdown_table(here) == markdown_table(pool)
    assert [r["law"] for r in here] == ["paper", "baseline"] * 2  # scenario order
    assert here[0]["noise_eta"] > 0 and here[0]["mass"] != 1.0  # the sample is not nominal
    assert here[0]["mass"] == here[1]["mass"]  # both laws meet the same plant
    other = run_sweep(random_scenarios(2, 4, **SMALL), workers=1, progress=False)
    assert csv_text(other) != csv_text(here)


def test_a_diverging_run_is_recorded_as_diverged_not_dropped(tmp_path: Path) -> None:
    """A feedback delay of 25 cycles (50 ms; the velocity loop's time constants are
    4–17 ms) makes the paper's law diverge: measured, the position error passes 10 m at
    t = 0.306 s. The row stays in the CSV and the markdown counts it."""
    scs = grid_scenarios({"delay": [0, 25]}, 0, ("paper",), ("circle",), 2.0)
    rows = run_sweep(scs, workers=1, progress=False)
    assert len(rows) == 2
    assert [r["diverged"] for r in rows] == [False, True]
    bad = rows[1]
    assert bad["delay"] == 25 and "passed 10 m" in bad["reason"]
    assert bad["diverged_at_s"] == pytest.approx(0.306, abs=0.01)
    lines = csv_text(rows).splitlines()
    assert len(lines) == 3 and ",yes," in lines[2]
    assert "| circle | paper | 2 | 1 |" in markdown_table(rows)


def test_dask_gives_the_local_table() -> None:
    """The same small sweep through a `distributed.LocalCluster` (one worker, threads)."""
    distributed = pytest.importorskip("distributed")
    scs = random_scenarios(2, 5, **SMALL)
    local = run_sweep(scs, workers=1, progress=False)
    with (
        distributed.LocalCluster(
            n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        remote = run_sweep(scs, dask=client, progress=False)
        by_address = run_sweep(scs[:1], dask=cluster.scheduler_address, progress=False)
    assert csv_text(remote) == csv_text(local)
    assert csv_text(by_address) == csv_text(local[:1])


def test_cli_writes_csv_and_markdown(tmp_path: Path, capsys) -> None:
    args = ["sweep", "--laws", "paper", "--trajectories", "line", "--duration", "0.5",
            "--samples", "2", "--range", "delay=1,1", "--set", "mass=1.1", "--workers", "1",
            "--no-progress", "--out", str(tmp_path)]  # fmt: skip
    assert main(args) == 0
    text = (tmp_path / "sweep.md").read_text()
    assert "| line | paper | 2 | 0 |" in text and "mass = 1.1" in text
    rows = (tmp_path / "sweep.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[1].split(",")[3] == "1.1"
    assert "2 runs (0 diverged)" in capsys.readouterr().out
    assert main(["sweep", "--grid", "weight=1,2", "--out", str(tmp_path)]) == 2
    assert "weight" in capsys.readouterr().err

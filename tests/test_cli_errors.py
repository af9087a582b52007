"""`ssmp simulate`: bad configs and bad trajectory files exit with code 2 and one line
on stderr naming the key or line; a good CSV trajectory runs and writes its outputs."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from ssmp_ctrl.cli import main

pytestmark = pytest.mark.slow  # `ssmp` subprocesses

FIGURES = ("path.png", "errors.png", "torques.png", "slip.png")
SUMMARY_KEYS = (
    "rms_position_error_m",
    "final_position_error_m",
    "max_position_error_m",
    "final_abs_heading_error_rad",
    "max_abs_torque_Nm",
    "max_abs_lateral_slip_mps",
    "diverged",
)


def run_simulate(capsys, *args: str) -> tuple[int, list[str]]:
    code = main(["simulate", "--duration", "0.2", *args])
    return code, capsys.readouterr().err.splitlines()


def assert_usage_error(code: int, err: list[str], out_dir: Path, *needles: str) -> None:
    assert code == 2
    assert len(err) == 1, err
    assert err[0].startswith("ssmp: error: ")
    for needle in needles:
        assert needle in err[0]
    assert not out_dir.exists()  # nothing written


BAD_CONFIGS = {
    "negative-mass": ("[platform]\nm_t = -30.0\n", ("platform.m_t", "greater than 0", "-30.0")),
    "unknown-key": ("[platform]\nmass = 30.0\n", ("platform.mass", "unknown key")),
    "unknown-section": ("[motor]\nKt = 1.0\n", ("motor", "unknown key")),
    "wrong-type": ('[controller]\nK_d = "fifty"\n', ("controller.K_d", "valid number")),
    "bool-for-float": ("[controller]\nK_d = true\n", ("controller.K_d",)),
    "bad-literal": ('[plant.friction]\nmodel = "ice"\n', ("plant.friction.model", "'ice'")),
    "nan": ("[platform]\nr = nan\n", ("platform.r",)),
    "not-toml": ("[controller\nK_d = 5\n", ("not valid TOML", "line 1")),
}


@pytest.mark.parametrize(("text", "needles"), BAD_CONFIGS.values(), ids=BAD_CONFIGS.keys())
def test_bad_config(tmp_path: Path, capsys, text: str, needles: tuple[str, ...]) -> None:
    cfg = tmp_path / "robot.toml"
    cfg.write_text(text)
    out = tmp_path / "out"
    code, err = run_simulate(capsys, "--config", str(cfg), "--out", str(out))
    assert_usage_error(code, err, out, "robot.toml", *needles)


def test_missing_config(tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    code, err = run_simulate(capsys, "--config", str(tmp_path / "nope.toml"), "--out", str(out))
    assert_usage_error(code, err, out, "nope.toml", "cannot read")


def test_integer_for_a_float_is_accepted(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "robot.toml"
    cfg.write_text("[controller]\nK_d = 50\n")  # TOML integer, a valid number
    code = main(["simulate", "--config", str(cfg), "--duration", "0.02", "--out", str(tmp_path)])
    assert code == 0


@pytest.mark.parametrize("flag", [("--rate", "-5"), ("--torque-limit", "0")], ids=str)
def test_bad_flag_value(tmp_path: Path, capsys, flag: tuple[str, str]) -> None:
    out = tmp_path / "out"
    code, err = run_simulate(capsys, *flag, "--out", str(out))
    assert_usage_error(code, err, out, flag[0], "must be")


def write_rows(path: Path, rows: list[str]) -> Path:
    path.write_text("\n".join(rows) + "\n")
    return path


def line_rows(n: int, dt: float = 0.1) -> list[str]:
    return [f"{i * dt:.3f},{i * dt:.3f},0.0" for i in range(n)]


BAD_TRAJECTORIES = {
    "missing-column": (["t,x", "0,0", "0.1,0.1"], ("columns t,x,y",)),
    "no-header": (line_rows(10), ("columns t,x,y",)),
    "empty": ([""], ("columns t,x,y",)),
    "non-numeric": (["t,x,y", *line_rows(3), "0.3,abc,0", *line_rows(3)], ("line 5", "numbers")),
    "missing-value": (["t,x,y", *line_rows(3), "0.3,0.3"], ("line 5", "numbers")),
    "non-increasing-t": (
        ["t,x,y", "0,0,0", "0.1,0.1,0", "0.1,0.2,0", "0.3,0.3,0", "0.4,0.4,0", "0.5,0.5,0"],
        ("line 4", "increase"),
    ),
    "decreasing-t": (
        ["t,x,y", *line_rows(6), "0.4,0.6,0", "0.7,0.7,0"],
        ("line 8", "increase"),
    ),
    "too-few-rows": (["t,x,y", *line_rows(5)], ("at least 6", "has 5")),
    "not-finite": (["t,x,y", *line_rows(6), "0.6,inf,0"], ("finite",)),
    "standing-still": (["t,x,y", *[f"{0.1 * i:.1f},2.0,3.0" for i in range(10)]], ("stops",)),
}


@pytest.mark.parametrize(
    ("rows", "needles"), BAD_TRAJECTORIES.values(), ids=BAD_TRAJECTORIES.keys()
)
def test_bad_trajectory_file(
    tmp_path: Path, capsys, rows: list[str], needles: tuple[str, ...]
) -> None:
    path = write_rows(tmp_path / "path.csv", rows)
    out = tmp_path / "out"
    code, err = run_simulate(capsys, "--trajectory-file", str(path), "--out", str(out))
    assert_usage_error(code, err, out, "path.csv", *needles)


def test_missing_trajectory_file(tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    code, err = run_simulate(
        capsys, "--trajectory-file", str(tmp_path / "none.csv"), "--out", str(out)
    )
    assert_usage_error(code, err, out, "none.csv", "cannot read")


def test_path_that_stops_after_moving(tmp_path: Path, capsys) -> None:
    rows = ["t,x,y", *[f"{0.1 * i:.1f},{0.1 * min(i, 10):.1f},0.0" for i in range(21)]]
    path = write_rows(tmp_path / "path.csv", rows)
    out = tmp_path / "out"
    code, err = run_simulate(capsys, "--trajectory-file", str(path), "--out", str(out))
    assert_usage_error(code, err, out, "path.csv", "stops")


def test_installed_script_reports_a_bad_config(tmp_path: Path) -> None:
    cfg = tmp_path / "robot.toml"
    cfg.write_text("[controller]\nk1 = -1.0\n")
    script = Path(sys.executable).with_name("ssmp")
    proc = subprocess.run(
        [str(script), "simulate", "--config", str(cfg), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [
        f"ssmp: error: {cfg}: controller.k1: Input should be greater than 0 (got -1.0)"
    ]
    assert proc.stdout == ""


def test_good_csv_trajectory_runs(tmp_path: Path, capsys) -> None:
    """The paper's circle sampled at 10 Hz for 12 s, 1.5 s of closed loop."""
    rows = ["t,x,y"]
    for i in range(121):
        t = 0.1 * i
        rows.append(f"{t:.1f},{10 * math.sin(0.1 * t):.9f},{10 * (1 - math.cos(0.1 * t)):.9f}")
    path = write_rows(tmp_path / "circle.csv", rows)
    out = tmp_path / "out"
    code = main(
        ["simulate", "--trajectory-file", str(path), "--duration", "1.5", "--out", str(out)]
    )
    captured = capsys.readouterr()
    assert code == 0
    assert captured.err == ""
    assert "final_position_error_m" in captured.out
    summary = json.loads((out / "summary.json").read_text())
    for key in SUMMARY_KEYS:
        assert key in summary
    assert summary["diverged"] is False
    for key in SUMMARY_KEYS[:-1]:
        assert isinstance(summary[key], float) and math.isfinite(summary[key])
    # From the offset start (0.5, −0.5, 0.2): the error starts at 0.707 m and shrinks.
    assert summary["max_position_error_m"] == pytest.approx(math.hypot(0.5, 0.5), rel=1e-6)
    assert summary["final_position_error_m"] < 0.6
    with (out / "timeseries.csv").open(newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == summary["cycles"] >= 700  # 1.5 s at 500 Hz
    assert float(table[0]["x_d_m"]) == pytest.approx(0.0, abs=1e-9)
    assert float(table[0]["x_m"]) == pytest.approx(0.5)
    for name in FIGURES:
        png = (out / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000

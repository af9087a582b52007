"""A property test over the whole CLI (issue 13, point 6): hypothesis generates option
values for every command — numbers at and beyond every bound, NaN, inf, huge, negative,
wrong types, odd paths — and the only outcomes allowed are a completed run or one line
on stderr with exit code 2. Never a traceback, a hang past a bounded time (SIGALRM), nor
exit 1 for an input error (exit 1 only from a run that completed and wrote its summary
with a FAULT).

Each case runs in-process through `ssmp_ctrl.cli.main` (a subprocess per case would
cost a second of start-up each). Valid values are kept to tiny durations, so a case
that runs is short; `ssmp plant` serves until stopped, so its valid cases end by an
interrupt after PLANT_SERVE_S (its Ctrl-C path: exit 0). The heavy report commands
(reproduce, comparison, sweep, faults) get values only where a bad one makes them stop
before any work. Counts per run: the test prints them (pytest -s)."""

from __future__ import annotations

import collections
import contextlib
import io
import math
import os
import signal
import traceback
from pathlib import Path

import pytest
from can_helpers import run_in_process, spec_for
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ssmp_ctrl.cli import main
from ssmp_ctrl.params import Config

TIME_LIMIT_S = 120  # per case: past it, a hang (a loaded machine, first imports)
PLANT_SERVE_S = 1  # a valid `ssmp plant` serves this long, then Ctrl-C
EXAMPLES = 10  # per command
_COMMANDS = ("simulate", "sil", "plant", "run", "replay", "plot", "frames", "reproduce",
             "comparison", "sweep", "faults")  # fmt: skip
KINDS: collections.Counter = collections.Counter()  # what the cases were, for the report
OUTCOMES: collections.Counter = collections.Counter()


class Hang(BaseException):
    pass


def _numbers(low: float | None, high: float | None, tiny: tuple[str, ...] = ()):
    """At and beyond the bounds, NaN, ±inf, huge, negative, zero, not a number."""
    special = ["nan", "inf", "-inf", "1e308", "-1e308", "1e400", "0", "-0", "-1", "-5", ""]
    special += ["abc", "1,2", "0x10", "1e-300", "--", " 3"]
    for b in (low, high):
        if b is not None:
            special += [repr(b), repr(b * (1 + 1e-9) + 1e-12), repr(b * (1 - 1e-9) - 1e-12)]
            special += [repr(b + 1), repr(b - 1), repr(-b)]
    values = st.sampled_from(special) | st.floats(allow_nan=True, allow_infinity=True).map(repr)
    if tiny:
        values = values | st.sampled_from(tiny)
    return values


def _paths(tmp: Path):
    odd = [
        "", ".", "/", "/dev/null", "/dev/full/x", "/proc/nope/x", "nope/none.csv",
        str(tmp / "a-file"), str(tmp / "dir"), str(tmp / "new" / "sub"), "x" * 300,
        "\x01", "-", "~", str(tmp / "bad.toml"), str(tmp / "traj.csv"),
    ]  # fmt: skip
    return st.sampled_from(odd)


def _pose():
    num = st.sampled_from(["0", "1", "-1", "nan", "inf", "1e308", "1e4", "10001", "100", "abc"])
    return st.lists(num, min_size=1, max_size=4).map(",".join)


def _fault_specs():
    kinds = ["drop", "delay:5", "corrupt:nan", "flood:1e9", "ctrl-send-error", "estop", "x"]
    starts = ["0", "0.01", "1e308", "nan", "-1", "86400", "86401", "inf"]
    return st.tuples(st.sampled_from(kinds), st.sampled_from(starts)).map(
        lambda ks: f"{ks[0]}@{ks[1]}"
    )


DUR = ("0.004", "0.01", "0.02")  # valid and short: a case that runs stays short


@st.composite
def cases(draw, tmp: Path, log: Path, command: str):
    argv = [command]
    out = tmp / "out"
    opts: dict[str, object] = {}
    if command in ("simulate", "sil", "run"):
        opts = {
            "--duration": draw(_numbers(0.0, 3600.0, DUR).filter(_short_or_bad)),
            "--rate": draw(_numbers(1.0, 10000.0, ("100", "500", "1"))),
            "--torque-limit": draw(_numbers(0.0, 10000.0, ("inf", "50"))),
            "--initial": draw(_pose()),
            "--out": draw(_paths(tmp) | st.just(str(out))),
            "--config": draw(_paths(tmp)),
            "--trajectory-file": draw(_paths(tmp)),
        }
        if command == "sil":
            opts["--fault"] = draw(_fault_specs())
            opts["--log"] = draw(_paths(tmp) | st.just(str(tmp / "x.log")))
            opts["--port"] = draw(_numbers(1, 65535, ("43113",)))
        if command in ("sil", "run"):
            opts["--cpu"] = draw(_numbers(0, 1, ("0",)))
            opts["--rt-priority"] = draw(_numbers(1, 99))
            opts["--bitrate"] = draw(_numbers(1000, 10_000_000, ("500000",)))
    elif command == "plant":
        opts = {
            "--rate": draw(_numbers(1.0, 10000.0, ("500",))),
            "--initial": draw(_pose()),
            "--config": draw(_paths(tmp)),
            "--port": draw(_numbers(1, 65535)),
        }
    elif command in ("replay", "plot"):
        argv.append(draw(_paths(tmp) | st.just(str(log))))
        opts = {"--config": draw(_paths(tmp)), "--run-info": draw(_paths(tmp))}
        if command == "replay":
            opts["--speed"] = draw(_numbers(1e-3, 1e3, ("1000",)))
            if draw(st.booleans()):
                argv.append("--check")
        else:
            opts["--out"] = draw(_paths(tmp) | st.just(str(out)))
    elif command == "frames":
        opts = {"--config": draw(_paths(tmp))}
    elif command == "sweep":  # a bad value first, so nothing runs
        opts = {
            "--duration": draw(_numbers(0.0, 3600.0).filter(_bad)),
            "--samples": draw(_numbers(1, 100_000)),
            "--workers": draw(_numbers(1, 1024)),
            "--out": draw(_paths(tmp)),
        }
    else:  # reproduce, comparison, faults: only --out, and only the unusable ones
        opts = {"--out": draw(st.sampled_from(["/dev/null", str(tmp / "a-file"), "/proc/x/y"]))}
        if command == "comparison":
            opts["--workers"] = draw(_numbers(1, 1024).filter(_bad))
    chosen = draw(st.lists(st.sampled_from(sorted(opts)), unique=True, max_size=len(opts)))
    if command in ("sweep", "reproduce", "comparison", "faults"):
        chosen = sorted(set(chosen) | {"--duration" if command == "sweep" else "--out"})
        chosen = [c for c in chosen if c in opts]
    for name in chosen:
        argv += [name, str(opts[name])]
    if command in ("sil", "plant", "replay"):
        argv += ["--bus", "virtual"]
    if command == "sil":
        argv.append("--lockstep")
    if command in ("simulate", "sil", "run") and "--duration" not in chosen:
        argv += ["--duration", "0.01"]
    if command in ("simulate", "sil", "run", "plot") and "--out" not in chosen:
        argv += ["--out", str(out)]
    if command == "run" and draw(st.booleans()):
        argv.append("--i-have-estop")
    return argv


def _bad(text: str) -> bool:
    try:
        v = float(text)
    except ValueError:
        return True
    return not (math.isfinite(v) and 0 < v <= 3600.0)


def _short_or_bad(text: str) -> bool:
    return _bad(text) or float(text) <= 0.05


def _kind(value: str) -> str:
    try:
        v = float(value)
    except ValueError:
        return "not a number" if value else "empty"
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "±inf"
    if abs(v) >= 1e100:
        return "huge"
    if v < 0:
        return "negative"
    return "number"


def _run(argv: list[str], budget_s: int) -> tuple[int, str, str, bool]:
    """main(argv) with a time limit; (code, stdout, stderr, timed out)."""
    plant = argv[0] == "plant"

    def alarm(*_):
        if plant:  # Ctrl-C, as a user stops `ssmp plant`: its handler sets a flag
            os.kill(os.getpid(), signal.SIGINT)
        else:
            raise Hang()

    old = signal.signal(signal.SIGALRM, alarm)
    # again every 5 s, should one be lost (an exception raised from a handler is, when it
    # lands in a finalizer run by a garbage collection: a plant case once served on)
    signal.setitimer(signal.ITIMER_REAL, budget_s, 5.0)
    out, err = io.StringIO(), io.StringIO()
    timed_out = False
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as exc:  # --help only
                code = int(exc.code or 0)
            except Hang:
                timed_out, code = True, -1
            except BaseException:
                err.write(traceback.format_exc())
                code = -2
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)
    return code, out.getvalue(), err.getvalue(), timed_out


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli-property")
    (tmp / "a-file").write_text("not a directory\n")
    (tmp / "dir").mkdir()
    (tmp / "bad.toml").write_bytes(b"\xff\xfe[controller]\nrate_hz = 5\n")
    (tmp / "traj.csv").write_text("t,x,y\n0,0,0\n1e-300,1e300,0\n")
    run = run_in_process(Config(), spec_for(0.2), tmp / "run")
    # the first figures import matplotlib (seconds): not counted in a case's time
    assert main(["simulate", "--duration", "0.01", "--out", str(tmp / "warm")]) == 0
    # relative paths drawn ("", ".", "-", "~", "nope/none.csv") land here, not in the
    # checkout (a drawn `--out .` once wrote a run into the repository's root)
    cwd = os.getcwd()
    (tmp / "cwd").mkdir()
    os.chdir(tmp / "cwd")
    try:
        yield tmp, run.log
    finally:
        os.chdir(cwd)


@pytest.mark.parametrize("command", _COMMANDS)
def test_every_command_answers_bad_input_in_one_line(files, command: str) -> None:
    tmp, log = files

    @settings(
        max_examples=EXAMPLES,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
    @given(cases(tmp, log, command))
    def case(argv: list[str]) -> None:
        KINDS[argv[0]] += 1
        for value in argv[1:]:
            if not value.startswith("--"):
                KINDS[_kind(value)] += 1
        code, _, err, timed_out = _run(argv, PLANT_SERVE_S if argv[0] == "plant" else TIME_LIMIT_S)
        assert not timed_out, f"hang: ssmp {argv}"
        assert "Traceback" not in err, f"ssmp {argv}:\n{err}"
        if code == 2:
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("ssmp: error: "), (argv, err)
            OUTCOMES["exit 2, one line"] += 1
        elif code == 0:
            OUTCOMES["completed (0)"] += 1
        elif code in (1, 3):  # a run that completed with a FAULT or an E-stop
            out = Path(argv[argv.index("--out") + 1]) if "--out" in argv else None
            assert out is not None and (out / "summary.json").exists(), (argv, err)
            OUTCOMES[f"completed ({code}: FAULT/ESTOP)"] += 1
        else:
            raise AssertionError(f"ssmp {argv}: exit {code}\n{err}")

    case()
    print(
        f"\nCLI property test: {sum(KINDS[c] for c in _COMMANDS)} cases; commands "
        f"{dict((c, KINDS[c]) for c in _COMMANDS)}; values "
        f"{dict((k, v) for k, v in KINDS.items() if k not in _COMMANDS)}; "
        f"outcomes {dict(OUTCOMES)}"
    )

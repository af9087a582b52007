"""The architecture as a test: every module's imports, read with `ast`, point down.

Layers, lowest first (a module may import its own layer's modules and lower layers'):

    foundation  ssmp_ctrl.errors, .params, .output, dbc
    core        ssmp_ctrl.core       (the control math)       | peers: neither imports
    protocol    ssmp_ctrl.protocol   (frames, bus load)       | the other
    drivers     drivers
    runtime     ssmp_ctrl.runtime    (bus, loop, log, replay) | peers: neither imports
    sim         ssmp_ctrl.sim        (plant, closed loop)     | the other
    hil_sim     hil_sim              (the SIL plant node)
    reports     ssmp_ctrl.reports
    cli         ssmp_ctrl.cli        (imported by nothing)

Lazy imports inside functions count as much as those at the top. No cycles either,
between modules or between layers.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ssmp_ctrl", "drivers", "hil_sim", "dbc")
RANK = {
    "foundation": 0,
    "core": 1,
    "protocol": 1,
    "drivers": 2,
    "runtime": 3,
    "sim": 3,
    "hil_sim": 4,
    "reports": 5,
    "cli": 6,
}
PEERS_APART = ({"core", "protocol"}, {"runtime", "sim"})


def layer(module: str) -> str:
    parts = module.split(".")
    if parts[0] in ("drivers", "hil_sim"):
        return parts[0]
    if parts[0] == "dbc":
        return "foundation"
    if len(parts) > 1 and parts[1] in RANK:
        return parts[1]
    return "foundation"  # ssmp_ctrl itself, errors, params, output


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules `path` imports (`from X import y` counts X.y if a module)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


MODULES = modules()
GRAPH = {m: imports(m, p, set(MODULES)) for m, p in MODULES.items()}


def test_the_walk_sees_the_project():
    assert len(MODULES) > 40
    assert "ssmp_ctrl.runtime.loop" in GRAPH["ssmp_ctrl.runtime.session"]
    assert "drivers.base" in GRAPH["drivers.generic"]


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down(module):
    here = layer(module)
    for dep in sorted(GRAPH[module]):
        there = layer(dep)
        assert there != "cli" or here == "cli", f"{module} imports the CLI ({dep})"
        if there == here:
            continue
        assert {here, there} not in PEERS_APART, f"{module} ({here}) imports {dep} ({there})"
        assert RANK[there] <= RANK[here], f"{module} ({here}) imports {dep} ({there}): upward"


def test_no_import_cycles():
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(GRAPH[m]):
            if state.get(d) == 1:
                cycle = [*stack[stack.index(d) :], d]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)


def test_a_planted_upward_import_is_caught(tmp_path):
    """The rule itself: a core module importing the runtime is refused."""
    bad = tmp_path / "bad.py"
    bad.write_text("from ssmp_ctrl.runtime.loop import ControlLoop\n")
    deps = imports("ssmp_ctrl.core.bad", bad, set(MODULES))
    assert deps == {"ssmp_ctrl.runtime.loop"}
    assert RANK[layer("ssmp_ctrl.runtime.loop")] > RANK[layer("ssmp_ctrl.core.bad")]


ROBOT_COMMANDS = {
    # command: (what it runs, the modules it executes)
    "run": ("['run', '--help']", "ssmp_ctrl.cli.controller, ssmp_ctrl.runtime.session"),
    "check": (
        "['check', '--bus', 'virtual', '--listen', '0']",
        "ssmp_ctrl.cli.check, ssmp_ctrl.runtime.preflight",
    ),
}


@pytest.mark.slow
@pytest.mark.parametrize("command", sorted(ROBOT_COMMANDS))
def test_ssmp_run_loads_no_simulation_or_report_code(command: str):
    """What `ssmp run --help` (and `ssmp check` itself, run) and the modules they execute
    import, in a fresh interpreter: the runtime, the drivers and the math, never sim,
    reports or hil_sim."""
    import subprocess
    import sys

    argv, executes = ROBOT_COMMANDS[command]
    code = (
        "import sys, contextlib, io\n"
        "from ssmp_ctrl.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        f"    try: main({argv})\n"
        "    except SystemExit: pass\n"
        f"import {executes}\n"
        "import drivers.generic, drivers.cia402, drivers.odrive\n"
        "print('\\n'.join(sorted(sys.modules)))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    ).stdout.split()
    ours = [m for m in out if m.split(".")[0] in PACKAGES]
    assert ("ssmp_ctrl.runtime.loop" if command == "run" else "ssmp_ctrl.runtime.preflight") in ours
    loaded = {layer(m) for m in ours}
    assert not loaded & {"sim", "hil_sim", "reports"}, sorted(
        m for m in ours if layer(m) in ("sim", "hil_sim", "reports")
    )
    assert not [m for m in out if m.split(".")[0] in ("matplotlib", "scipy")]

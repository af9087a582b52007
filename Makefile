# Two entry points on a fresh clone: `make demo` (the main job) and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

# canopen's sdist (its examples/eds/e35.eds: the third-party drive of tests/test_cia402_spec.py)
$(VENV)/third-party/.canopen: $(VENV)/.installed
	$(PY) -m pip download -q --no-deps --no-binary :all: -d $(VENV)/third-party \
		"canopen==$$($(PY) -c 'import canopen; print(canopen.__version__)')"
	touch $@

.PHONY: install demo demo-live test test-fast test-socketcan bench report comparison faults
install: $(VENV)/.installed $(VENV)/third-party/.canopen

# The demo runs at SCHED_FIFO priority 20 where this user may (root, CAP_SYS_NICE or an
# rtprio limit), as the loop runs on a robot; elsewhere at normal priority.
DEMO_RT = $(shell python3 -c 'import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20)); print("--rt-priority 20")' 2>/dev/null)

demo: $(VENV)/.installed
	$(VENV)/bin/ssmp sil --duration 30 --out out/demo $(DEMO_RT)

demo-live: $(VENV)/.installed
	bash examples/live_demo.sh

test: $(VENV)/.installed $(VENV)/third-party/.canopen
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m pytest

# The tests not marked slow (no buses across processes, real time or long runs): ~6 min here.
test-fast: $(VENV)/.installed
	$(PY) -m pytest -m "not slow"

# The SocketCAN tests on a real vcan0: natively if the kernel has CAN, else in a QEMU VM.
test-socketcan: $(VENV)/.installed
	bash tools/vcan-vm.sh

bench: $(VENV)/.installed
	$(PY) bench/run.py

report: $(VENV)/.installed
	$(VENV)/bin/ssmp reproduce --out docs

comparison: $(VENV)/.installed
	$(VENV)/bin/ssmp comparison --out docs

faults: $(VENV)/.installed
	$(VENV)/bin/ssmp faults --out docs

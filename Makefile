# Two commands for a fresh machine: `make demo` (the main job) and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test bench evaluate clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

# MAVProxy for the interoperability tests, without the GUI stack it pulls in
# (opencv, vtk: ~600 MB) that a non-interactive run never imports; matplotlib, which
# aftc report draws with, comes with the test extra.
$(BIN)/.mavproxy: $(BIN)/.installed
	$(BIN)/python -m pip install --quiet --no-deps 'mavproxy==1.8.75'
	$(BIN)/python -m pip install --quiet pyserial defusedxml pynmeagps lxml
	touch $@

# Everything compiled before anything flies (aftc warm-up, docs/evaluation.md): the core's kernels
# built ahead of time and checked against numba's JIT (the daemon then runs without numba), numba's
# caches for the vehicle and the research code, the forests' arrays; again whenever a core or
# simulator source changed (the build is keyed to the core's sources).
$(BIN)/.warm: $(BIN)/.installed $(shell find aftc_companion/core sitl_shim -name "*.py" 2>/dev/null) aftc_companion/io/sample_lane.py
	$(BIN)/aftc warm-up --require-aot
	touch $@

# The main job on embedded defaults: the SITL shim and the companion daemon as two
# processes over MAVLink/UDP, a hard-over fault injected, detected, identified and
# compensated; a ground station on UDP 14550 can watch it live.
demo: $(BIN)/.warm
	$(BIN)/aftc demo

test: $(BIN)/.mavproxy $(BIN)/.warm
	$(BIN)/python -m pytest -q

bench: $(BIN)/.warm
	$(BIN)/aftc bench

evaluate: $(BIN)/.warm
	$(BIN)/aftc evaluate --suite paper

clean:
	rm -rf $(VENV) build *.egg-info aftc_companion/_build
	find aftc_companion sitl_shim -name '*.nbi' -o -name '*.nbc' | xargs rm -f

# Two commands for a fresh machine: `make demo` (the main job) and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test bench clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

# The main job on embedded defaults: a 2 deg hard-over at 1.5 s on the paper's
# scenario (10 deg, then 8 deg at 2 s), passive LADRC controller.
demo: $(BIN)/.installed
	$(BIN)/aftc simulate --fault hard_over:2@1.5 --gust 0.01@1.5

test: $(BIN)/.installed
	$(BIN)/python -m pytest -q

bench: $(BIN)/.installed
	$(BIN)/aftc bench sim

clean:
	rm -rf $(VENV) build *.egg-info

# vimu: `make run` starts the virtual IMU node; `make check` is the fast tier to run while working (lint and the host
# tests but the slow ones: no VM, no hour runs); `make test` is the full suite CI runs (.ci/run). All create .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run lint check test test-unit test-vcan bench venv clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test,plot]'
	$(BIN)/python -m vimu.firmware_sim.kernels
	touch $(STAMP)

venv: $(STAMP)

run: $(STAMP)
	$(BIN)/vimu run $(ARGS)

# ruff (its rules in pyproject.toml), then mypy on the package as a wheel lays it out (tests/test_types.py runs it)
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q tests/test_types.py

# the tests marked slow (pyproject's markers) and the VM suite left out
check: lint
	$(BIN)/python -m pytest -q -m 'not slow and not vcan' --ignore=tests/test_types.py

test: lint
	$(BIN)/python -m pytest -q --ignore=tests/test_types.py
	bash .ci/vcan-tests

test-unit: $(STAMP)
	$(BIN)/python -m pytest -q

test-vcan: $(STAMP)
	bash .ci/vcan-tests

bench: $(STAMP)
	$(BIN)/python bench/bench_node.py

clean:
	rm -rf $(VENV) build *.egg-info

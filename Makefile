# vimu: `make run` starts the virtual IMU node, `make test` runs the tests; both create .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test test-unit test-vcan bench venv clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test,plot]'
	$(BIN)/python -m vimu.firmware_sim.kernels
	touch $(STAMP)

venv: $(STAMP)

run: $(STAMP)
	$(BIN)/vimu run $(ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -q
	bash .ci/vcan-tests

test-unit: $(STAMP)
	$(BIN)/python -m pytest -q

test-vcan: $(STAMP)
	bash .ci/vcan-tests

bench: $(STAMP)
	$(BIN)/python bench/bench_node.py

clean:
	rm -rf $(VENV) build *.egg-info

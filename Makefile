# `make demo` and `make test` create the virtual environment themselves.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test venv bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0

# nuscenes-devkit 1.2.0 pins numpy<2 but its metric code runs under numpy 2: install it without its
# dependencies, then the modules it imports (the [nuscenes] extra), so the nuScenes tests run in CI.
venv: $(BIN)/python
	$(BIN)/pip install -q -e '.[dev,nuscenes]'
	$(BIN)/pip install -q --no-deps nuscenes-devkit==1.2.0

demo: venv
	$(BIN)/bfr demo

# Two test processes (pytest-xdist) fill the two cores of CI; each runs torch with one thread.
test: venv
	$(BIN)/python -m pytest -n 2

bench: venv
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache

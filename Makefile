# `make demo` and `make test` create the virtual environment themselves. Each install step leaves a
# stamp file in the venv and reruns only when pyproject.toml is newer than its stamp (the package is
# installed in editable mode, so source changes need no reinstall).
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
DEMO_STAMP := $(VENV)/.installed-demo
TEST_STAMP := $(VENV)/.installed-test

.PHONY: demo test venv bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0

# The demo needs the package and the synthetic world's ray caster (the [sim] extra), nothing more.
$(DEMO_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e '.[sim]'
	touch $@

# nuscenes-devkit 1.2.0 pins numpy<2 but its metric code runs under numpy 2: install it without its
# dependencies, then the modules it imports (the [nuscenes] extra), so the nuScenes tests run in CI.
$(TEST_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e '.[dev,nuscenes]'
	$(BIN)/pip install -q --no-deps nuscenes-devkit==1.2.0
	touch $@

venv: $(TEST_STAMP)

demo: $(DEMO_STAMP)
	$(BIN)/bfr demo

# Two test processes (pytest-xdist) fill the two cores of CI; each runs torch with one thread.
test: $(TEST_STAMP)
	$(BIN)/python -m pytest -n 2

bench: $(TEST_STAMP)
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache

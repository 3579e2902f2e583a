# `make demo` and `make test` create the virtual environment themselves, from the lock file: every package at
# the exact version in requirements/lock.txt (torch included), installed without resolving dependencies, then
# the project itself in editable mode (source changes need no reinstall). The install reruns only when the
# lock or pyproject.toml is newer than its stamp; `make lock` takes a new lock from a clean install of the
# ranges in pyproject.toml.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
LOCK := requirements/lock.txt
STAMP := $(VENV)/.installed
# nuscenes-devkit 1.2.0 pins numpy<2 but its metric code runs under numpy 2: it is installed without its
# dependencies (the [nuscenes] extra lists the modules it imports), here and in the lock.
DEVKIT := nuscenes-devkit==1.2.0

.PHONY: demo test venv lock check-lock bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): $(LOCK) pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q --no-deps -r $(LOCK)
	$(BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	touch $@

venv: $(STAMP)

# Fails, naming each package, when the venv differs from the lock.
check-lock: $(STAMP)
	$(BIN)/python requirements/check.py $(LOCK)

demo: check-lock
	$(BIN)/bfr demo

# Two test processes (pytest-xdist) fill the two cores of CI; each runs torch with one thread.
test: check-lock
	$(BIN)/python -m pytest -n 2

bench: check-lock
	$(BIN)/python benchmarks/run_all.py

# A clean venv with the newest releases pyproject.toml admits (torch 2.13.0, the CPU build), frozen.
lock:
	rm -rf .venv-lock
	$(PY) -m venv .venv-lock
	.venv-lock/bin/python -m pip install -q --upgrade pip setuptools
	.venv-lock/bin/python -m pip install -q torch==2.13.0
	.venv-lock/bin/python -m pip install -q '.[sim,dev,nuscenes]'
	.venv-lock/bin/python -m pip install -q --no-deps $(DEVKIT)
	{ echo "# Every package of the project's environment at its exact version, from a clean install of"; \
	  echo "# pyproject.toml's ranges (make lock). make demo / make test install exactly these, without resolving."; \
	  .venv-lock/bin/python -m pip freeze --all | grep -v -i '^bfr\b'; } > $(LOCK)
	rm -rf .venv-lock

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache

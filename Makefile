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

.PHONY: demo test lint venv lock check-lock bench clean
.PHONY: venv-real-hosts check-lock-real-hosts test-real-hosts lock-real-hosts test-openpcdet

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

# ruff's pyflakes and pycodestyle rules ([tool.ruff] in pyproject.toml); `make test` runs it first.
lint: check-lock
	$(BIN)/python -m ruff check src tests benchmarks examples

# Two test processes (pytest-xdist) fill the two cores of CI; each runs torch with one thread.
test: lint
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

# ----- real hosts ------------------------------------------------------------------------------------------
# `make test-real-hosts` runs BFR on mmdetection3d's own MVX-Net (tests/real_hosts, docs/real-host-mvxnet.md) in
# a venv of its own, .venv-real, installed exactly from requirements/real-hosts.lock.txt like .venv from its lock.
# mmcv 2.1.0 (the newest mmdet 3.3.0 / mmdet3d 1.4.0 admit) is on PyPI as source only: its CPU kernels are
# compiled once into a wheel under build/mmcv-wheels/torch-<version>/, which later installs reuse (a new torch
# builds a new one). The build runs in a venv beside it (build/mmcv-venv: the lock's torch, numpy, ninja and
# wheel) with setuptools<70, since mmcv's setup.py imports pkg_resources; MAX_JOBS=2 compiles on both cores.
REAL_VENV := .venv-real
REAL_BIN := $(REAL_VENV)/bin
REAL_LOCK := requirements/real-hosts.lock.txt
REAL_STAMP := $(REAL_VENV)/.installed
MMCV_VERSION := 2.1.0
REAL_TORCH := $(shell sed -n 's/^torch==//p' $(REAL_LOCK) 2>/dev/null)
MMCV_WHEELS := build/mmcv-wheels/torch-$(REAL_TORCH)
MMCV_BUILT := $(MMCV_WHEELS)/.built
MMCV_VENV := build/mmcv-venv
MMCV_SETUPTOOLS := setuptools==69.5.1
TIME_BUILD := $(shell test -x /usr/bin/time && echo /usr/bin/time -v -o $(MMCV_WHEELS)/build-time.txt)

$(MMCV_BUILT):
	rm -rf $(MMCV_VENV) $(MMCV_WHEELS)
	mkdir -p $(MMCV_WHEELS)
	$(PY) -m venv $(MMCV_VENV)
	grep -v -i '^setuptools==' $(REAL_LOCK) > $(MMCV_VENV)/constraints.txt
	$(MMCV_VENV)/bin/python -m pip install -q -c $(MMCV_VENV)/constraints.txt torch numpy ninja wheel
	$(MMCV_VENV)/bin/python -m pip install -q --no-deps $(MMCV_SETUPTOOLS)
	@echo "compiling mmcv $(MMCV_VERSION)'s CPU kernels (77 objects; about half an hour on two cores)"
	MMCV_WITH_OPS=1 FORCE_CUDA=0 MAX_JOBS=2 $(TIME_BUILD) $(MMCV_VENV)/bin/python -m pip wheel -q --no-deps \
	  --no-build-isolation --no-binary mmcv -w $(MMCV_WHEELS) mmcv==$(MMCV_VERSION)
	rm -rf $(MMCV_VENV)
	touch $@

$(REAL_BIN)/python:
	$(PY) -m venv $(REAL_VENV)

$(REAL_STAMP): $(REAL_LOCK) pyproject.toml $(MMCV_BUILT) | $(REAL_BIN)/python
	$(REAL_BIN)/python -m pip install -q --no-deps --find-links $(MMCV_WHEELS) --only-binary mmcv -r $(REAL_LOCK)
	$(REAL_BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	touch $@

venv-real-hosts: $(REAL_STAMP)

check-lock-real-hosts: $(REAL_STAMP)
	$(REAL_BIN)/python requirements/check.py $(REAL_LOCK)

# One test process: the MVX-Net tests share one host (torch on one thread, tests/conftest.py).
test-real-hosts: check-lock-real-hosts
	$(REAL_BIN)/python -m pytest tests/real_hosts -m "not slow and not openpcdet"

# A clean venv with torch 2.13.0 (CPU), the project with its test extra (spconv, pytest), mmengine, mmdet 3.3.0 and
# mmdet3d 1.4.0, frozen, with mmcv==2.1.0 added: its requirements are among mmengine's and the project's, and its
# wheel is the one the rule above compiles. mmdet3d is installed without its dependencies: it lists its dataset
# tools (open3d, nuscenes-devkit, lyft-dataset-sdk, tensorboard, ...), which building and training a model never
# import; numba is the one its model code imports.
lock-real-hosts:
	rm -rf .venv-real-lock
	$(PY) -m venv .venv-real-lock
	.venv-real-lock/bin/python -m pip install -q --upgrade pip setuptools
	.venv-real-lock/bin/python -m pip install -q torch==2.13.0
	.venv-real-lock/bin/python -m pip install -q '.[dev]' mmengine==0.10.7 mmdet==3.3.0 numba ninja wheel
	.venv-real-lock/bin/python -m pip install -q --no-deps mmdet3d==1.4.0
	{ echo "# The real-host tests' environment (make test-real-hosts) at exact versions, from a clean install"; \
	  echo "# (make lock-real-hosts); mmcv is built from source for the CPU (Makefile). Installed without resolving."; \
	  { .venv-real-lock/bin/python -m pip freeze --all | grep -v -i '^bfr\b'; echo "mmcv==$(MMCV_VERSION)"; } \
	  | LC_ALL=C sort -f; } > $(REAL_LOCK)
	rm -rf .venv-real-lock

# `OPENPCDET_ROOT=/path/to/OpenPCDet make test-openpcdet` runs BFR on OpenPCDet's Focals Conv-F from a checkout
# (docs/real-host-focalsconv.md), with the project's venv and, on the path of this test alone, the two packages
# OpenPCDet's code needs beyond it (requirements/openpcdet.txt, installed without dependencies into
# build/openpcdet-extra): torchvision, whose wheel for torch 2.13 is a CUDA build, never joins a lock.
OPENPCDET_EXTRA := build/openpcdet-extra

$(OPENPCDET_EXTRA)/.installed: requirements/openpcdet.txt
	rm -rf $(OPENPCDET_EXTRA)
	$(BIN)/python -m pip install -q --no-deps --target $(OPENPCDET_EXTRA) -r requirements/openpcdet.txt
	touch $@

test-openpcdet: check-lock $(OPENPCDET_EXTRA)/.installed
	@test -n "$(OPENPCDET_ROOT)" || { echo "set OPENPCDET_ROOT to a checkout of OpenPCDet:" \
	  "OPENPCDET_ROOT=/path/to/OpenPCDet make test-openpcdet" >&2; exit 2; }
	OPENPCDET_ROOT="$(OPENPCDET_ROOT)" PYTHONPATH=$(OPENPCDET_EXTRA) \
	  $(BIN)/python -m pytest -p no:xdist tests/real_hosts/test_openpcdet_focalsconv.py -m openpcdet

clean:
	rm -rf $(VENV) $(REAL_VENV) build src/*.egg-info .pytest_cache

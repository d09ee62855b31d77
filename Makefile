# hev-ems: `make run` (the main job) and `make test` (the test suite) work on a fresh machine with
# only python3, cmake and gcc: each sets up what is missing first.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.hev-ems-installed

.PHONY: setup run test lint bench reproduce reliability clean lock

# Every install pins the versions of constraints.txt (pip -c): the environment `make` builds is the
# same on every machine. The ranges in pyproject.toml stay for users installing the package into their
# own environment. `make lock` refreshes the file from the current venv (PyPI packages only: the
# editable hev-ems and the locally built hev-ems-msgs are left out).
CONSTRAINTS := constraints.txt

setup: $(STAMP) ros

include mk/ros.mk

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip

$(STAMP): pyproject.toml $(CONSTRAINTS) | $(PY)
	$(PIP) install -q -c $(CONSTRAINTS) -e '.[dev]'
	$(PY) tools/install_data_files.py
	touch $@

run: $(STAMP) $(ROS_STAMP)
	$(VENV)/bin/hev-ems run

test: $(STAMP) $(ROS_STAMP)
	$(PY) -m pytest -q

# Lint and types (ruff and mypy, configured in pyproject.toml); .ci/run runs this before the tests.
lint: $(STAMP) $(ROS_STAMP)
	$(VENV)/bin/ruff check hev_ems_ros hev_sim_node tests tools bench launch
	$(VENV)/bin/mypy

clean:
	rm -rf build $(VENV)

lock: $(STAMP) $(ROS_STAMP)
	$(PY) tools/lock.py

bench: $(STAMP) $(ROS_STAMP)
	$(PY) bench/run_all.py

reliability: $(STAMP) $(ROS_STAMP)
	$(PY) tools/reliability.py

reproduce: $(STAMP)
	$(VENV)/bin/hev-ems reproduce --out docs

# nnilqr: every target sets up its own virtual environment (.venv), re-installed whenever
# pyproject.toml changes. Needs only Python >= 3.11 and make.

PYTHON ?= $(shell for p in python3.13 python3.12 python3.11 python3; do \
	command -v $$p >/dev/null 2>&1 && $$p -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null \
	&& { echo $$p; break; }; done)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: help demo test lint format bench clean

help:  ## list the targets
	@grep -E '^[a-z0-9-]+:.*## ' $(MAKEFILE_LIST) | sed 's/:.*## /\t/'

$(STAMP): pyproject.toml
	@test -n "$(PYTHON)" || { echo "error: Python >= 3.11 not found (set PYTHON=...)"; exit 1; }
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)  ## the main job on built-in defaults
	$(BIN)/nnilqr paper --out runs/paper --force  # the demo replaces its own last run

test: lint $(STAMP) .venv-ros2/.installed  ## ruff + the test suite (live ROS 2 test alone)
	$(BIN)/python -m pytest -q -m live -rx
	$(BIN)/python -m pytest -q -n 2 -m "not live"

lint: $(STAMP)  ## ruff check and format check
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

format: $(STAMP)  ## apply ruff's fixes and formatting
	$(BIN)/ruff check --fix src tests benchmarks
	$(BIN)/ruff format src tests benchmarks

$(VENV)/.installed-bench: $(STAMP)  # the peers the benchmarks compare with (CasADi)
	$(BIN)/python -m pip install --quiet -e '.[dev,bench]'
	@touch $@

bench: $(VENV)/.installed-bench  ## run every benchmark (prints tables, writes benchmarks/results/*.json)
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:  ## remove the virtual environment and caches
	rm -rf $(VENV) .venv-ros2 .pytest_cache .ruff_cache .hypothesis

# ROS 2: the ros-kilted-* wheels' bootstrapper re-executes every Python process of the
# environment it is installed in, so ROS lives in its own environment, never in .venv;
# tests/test_ros2.py runs the nodes with .venv-ros2/bin/python and skips when it is missing.
VENV_ROS2 := .venv-ros2
.PHONY: ros2-env
$(VENV_ROS2)/.installed: pyproject.toml
	@test -n "$(PYTHON)" || { echo "error: Python >= 3.11 not found (set PYTHON=...)"; exit 1; }
	@test -x $(VENV_ROS2)/bin/python || $(PYTHON) -m venv $(VENV_ROS2)
	$(VENV_ROS2)/bin/python -m pip install --quiet --upgrade pip
	$(VENV_ROS2)/bin/python -m pip install --quiet -e '.[ros2]'
	@touch $@

ros2-env: $(VENV_ROS2)/.installed  ## the ROS 2 environment (.venv-ros2) for the live nodes

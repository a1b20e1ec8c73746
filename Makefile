# kecbf_ros: two commands, `make demo` and `make test`; both create or reuse .venv.
SHELL := /bin/bash
VENV := .venv
BIN := $(VENV)/bin
# DDS discovery stays on loopback unless the caller says otherwise.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export MUJOCO_GL ?= egl
DEMO_OUT ?= runs/demo
# make test's pytest-xdist workers, each test file on one of them (a file's module stack
# and ROS domain stay together; the domains of two stay disjoint, test/conftest.py), in
# conftest's slowest-first order (xdist's own reorder, by the number of tests a file has,
# sent the 3-test, 110 s test_experiments.py last); the tests marked serial (pytest.ini)
# run after them, alone
TEST_WORKERS ?= 2
# uv installs the pinned set: the same wheels pip would, in about 10 s instead of 80 s;
# compiled to bytecode at install, as pip does (uv does not by default): without the .pyc
# files, where PYTHONDONTWRITEBYTECODE is set, every process compiles each module it
# imports again (the filter node's imports: 0.9 s instead of 0.35 s)
UV_VERSION := 0.13.15
UV_INSTALL := $(BIN)/uv pip install --no-config --quiet --compile-bytecode --python $(BIN)/python
# the package itself is rebuilt every time (--reinstall-package): its C kernels
# (kecbf_ros/core/_loops.c, sim_bridge/_fci_loops.c, built in place) are not among what
# uv's cache looks at

.PHONY: setup demo test lint experiments tables bench clean

# Foxglove's own message decoders (npm), for the test that decodes our bags with them
JS_DECODE := test/foxglove_decode

setup: $(VENV)/.installed $(JS_DECODE)/node_modules/.installed
	@$(BIN)/python -m compileall -q kecbf_ros sim_bridge  # the tree's own, as they are now

$(VENV)/.installed: constraints.txt requirements.txt setup.py setup.cfg package.xml \
		kecbf_ros/core/_loops.c kecbf_ros/core/_buffers.h sim_bridge/_fci_loops.c
	@set -e; \
	if [ ! -x $(BIN)/python ] || ! $(BIN)/python -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null; then \
		PY=$$(tools/find_python312.sh); \
		echo "make setup: creating $(VENV) with $$PY"; \
		rm -rf $(VENV); "$$PY" -m venv $(VENV); \
	else echo "make setup: updating $(VENV)"; fi; \
	$(BIN)/python -m pip install --quiet uv==$(UV_VERSION); \
	$(UV_INSTALL) pip==26.3; \
	$(UV_INSTALL) -c constraints.txt -r requirements.txt; \
	$(UV_INSTALL) --no-deps --no-build-isolation --reinstall-package kecbf-ros -e .; \
	touch $@

$(JS_DECODE)/node_modules/.installed: $(JS_DECODE)/package.json $(JS_DECODE)/package-lock.json
	@if command -v npm >/dev/null; then \
		npm ci --prefix $(JS_DECODE) --no-audit --no-fund --loglevel=error && touch $@; \
	else echo "make setup: no npm here; the Foxglove-decoder test will be skipped"; fi

demo: setup
	$(BIN)/kecbf demo --out $(DEMO_OUT)

lint: setup
	$(BIN)/ruff check kecbf_ros sim_bridge test tools setup.py

test: setup lint
	$(BIN)/python -m pytest test -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder -m 'not serial' --durations=20
	$(BIN)/python -m pytest test -m serial --durations=5

experiments: setup
	$(BIN)/kecbf experiments --out runs/experiments
	$(BIN)/kecbf experiments --plant ideal --out runs/experiments_ideal
	$(BIN)/kecbf experiments --robots --out runs/experiments_robots
	$(BIN)/python tools/stop_table.py --out runs/experiments_stop

tables: setup
	$(BIN)/kecbf sweep config/sweeps/kmax_gamma.yaml --out runs/sweeps/kmax_gamma
	$(BIN)/kecbf sweep config/sweeps/delay.yaml --out runs/sweeps/delay

bench: setup
	$(BIN)/kecbf bench --out runs/bench

clean:
	rm -rf $(VENV) build install log runs *.egg-info $(JS_DECODE)/node_modules

# ReQuBiS: setup, build and test with ROS 2 Jazzy from PyPI wheels (docs/BUILD.md).
#
#   make setup   create .venv, install the pinned packages, colcon build
#   make test    setup, then ruff and pytest
#   make fuzz    setup, then only the fuzz test against a running bringup (about 2 min)
#   make demo    setup, then python -m requbis_ros.demo  (ARGS="..." passes arguments)
#   make bench   setup, then python -m requbis_ros.bench (ARGS="..." passes arguments)
#   make clean   remove build products (build/ install/ log/ caches); distclean also .venv
#   make constraints   re-resolve requirements.txt in a scratch venv and rewrite constraints.txt

SHELL := /bin/bash
.SHELLFLAGS := -eo pipefail -c
.DEFAULT_GOAL := test

PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.stamp
ENV := . ./env.sh
PIP := $(VENV)/bin/python -m pip

# pytest arguments, e.g. make test PYTEST_ARGS="-k smoke -x"
PYTEST_ARGS ?=
ARGS ?=
# A fixed ROS domain for the tests, e.g. make test TEST_ROS_DOMAIN_ID=42; default random 1..100
TEST_ROS_DOMAIN_ID ?=

# Isolated ROS environment for the tests: own domain, localhost only, logs in build/.
define ROS_TEST_ENV
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST; \
export ROS_DOMAIN_ID=$${TEST_ROS_DOMAIN_ID:-$$(( RANDOM % 100 + 1 ))}; \
export ROS_HOME="$(CURDIR)/build/ros_home"; \
export ROS_LOG_DIR="$(CURDIR)/build/ros_home/log"; \
mkdir -p "$$ROS_LOG_DIR"
endef
export TEST_ROS_DOMAIN_ID

.PHONY: system-deps setup build test lint fuzz demo bench clean distclean constraints

setup: build

# Debian packages (cmake, g++, the AVR toolchain): installed when missing.
system-deps:
	tools/system-deps.sh

# Python packages: redone only when the pins or the wheel fix change.
$(STAMP): requirements.txt constraints.txt tools/fix_ros_wheels.py | system-deps
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip -c constraints.txt
	$(PIP) install --quiet -r requirements.txt -c constraints.txt
	$(VENV)/bin/python tools/fix_ros_wheels.py
	touch $@

# colcon build is incremental and cheap, so it always runs (source edits get installed).
build: system-deps $(STAMP)
	$(ENV) && colcon build

lint: $(STAMP)
	$(ENV) && ruff check .

test: setup lint
	$(ENV) && $(ROS_TEST_ENV) && \
	  echo "ROS_DOMAIN_ID=$$ROS_DOMAIN_ID" && \
	  python -m pytest $(PYTEST_ARGS)

# the fuzz test alone (test/test_fuzz.py, about 2 min; make test runs it too), e.g. FUZZ_SEED=7 make fuzz
fuzz: setup
	$(ENV) && $(ROS_TEST_ENV) && python -m pytest -m fuzz $(PYTEST_ARGS)

demo: setup
	$(ENV) && python -m requbis_ros.demo $(ARGS)

bench: setup
	$(ENV) && python -m requbis_ros.bench $(ARGS)

clean:
	rm -rf build install log .pytest_cache .ruff_cache
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +
	find . -path ./$(VENV) -prune -o -name '*.egg-info' -type d -prune -exec rm -rf {} +

distclean: clean
	rm -rf $(VENV)

# Regenerate the full pin set from requirements.txt (the only place versions float).
constraints:
	rm -rf build/constraints-venv
	$(PYTHON) -m venv build/constraints-venv
	build/constraints-venv/bin/python -m pip install --quiet --upgrade pip
	build/constraints-venv/bin/python -m pip install --quiet -r requirements.txt
	{ echo "# Full pinned set for requirements.txt (pip freeze --all of a fresh venv)."; \
	  echo "# Regenerate with: make constraints"; \
	  build/constraints-venv/bin/python -m pip freeze --all; } > constraints.txt
	rm -rf build/constraints-venv

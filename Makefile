# ninode_ros: `make demo` and `make test` are all a user needs (README.md).
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
SOURCES := $(shell find ninode_ros plant_sim -name '*.py') setup.py setup.cfg package.xml $(wildcard params/*.yaml params/*.xml launch/*.py scripts/* config/*.xml)
# Set for every process make starts: loopback-only DDS discovery, the venv as the ament prefix.
export AMENT_PREFIX_PATH := $(abspath $(VENV))
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export PYTHONUNBUFFERED := 1

.PHONY: demo test test-quick lint install benchmarks clean

demo: $(VENV)/.installed
	$(VENV)/bin/ninode demo

# Two pytest processes, the tests that start no ROS process and those that do (markers in test/conftest.py): one
# process for the whole suite accumulated JAX's compiled code until XLA aborted in the last module (2026-12-18).
test: $(VENV)/.installed
	$(PY) -m pytest -q -m "not ros" test
	$(PY) -m pytest -q -m ros test

# The edit loop: everything that starts no ROS process and takes under ~10 s (markers in test/conftest.py).
test-quick: $(VENV)/.installed
	$(PY) -m pytest -q -m "not ros and not slow" test

lint: $(VENV)/.requirements
	$(VENV)/bin/ruff check .

install: $(VENV)/.installed

benchmarks: $(VENV)/.installed
	for b in benchmarks/*.py; do $(PY) $$b || exit 1; done

# The pinned dependencies, once.
$(VENV)/.requirements: requirements.txt
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip==25.3
	$(PY) -m pip install -q -r requirements.txt
	grep -q AMENT_PREFIX_PATH $(VENV)/bin/activate || \
	  echo 'export AMENT_PREFIX_PATH="$$VIRTUAL_ENV$${AMENT_PREFIX_PATH:+:$$AMENT_PREFIX_PATH}"; export ROS_AUTOMATIC_DISCOVERY_RANGE=$${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}' >> $(VENV)/bin/activate
	touch $@

# The package itself, as a regular (non-editable) install so the venv has the real ament layout
# (lib/ninode_ros/<node>, the ament index marker, share/ninode_ros); reinstalled whenever a source changes.
$(VENV)/.installed: $(VENV)/.requirements $(SOURCES)
	rm -rf build *.egg-info
	$(PY) -m pip install -q --no-deps --force-reinstall .
	rm -rf build *.egg-info
	touch $@

benchmarks/%: $(VENV)/.installed
	$(PY) benchmarks/$*

clean:
	rm -rf $(VENV) build *.egg-info

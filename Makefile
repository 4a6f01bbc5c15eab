# Two entry points: `make test` and `make demo`. Both create or reuse .venv; a stamp keyed on pyproject.toml makes a
# second run skip pip entirely (seconds instead of minutes).
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.reliable-depth-installed
SYSROOT := $(abspath $(VENV))/sysroot
# open3d (nerfstudio's PLY loader) needs libusb; without root it is unpacked into the venv instead.
export LD_LIBRARY_PATH := $(SYSROOT)/usr/lib/x86_64-linux-gnu:$(LD_LIBRARY_PATH)
DEMO_OUT ?= demo_out

.PHONY: install test demo lint clean

$(PY):
	python3 -m venv $(VENV)
	$(PY) -m pip install -q -U pip

$(STAMP): pyproject.toml | $(PY)
	@bash tools/install_system_deps.sh $(SYSROOT)
	$(PY) -m pip install -e ".[dev]"
	@touch $(STAMP)

install: $(STAMP)

# The suite on every core (pytest-xdist, at most 8 workers; TEST_WORKERS=0 runs it in one process). loadgroup keeps
# the tests of a module that share a module-scoped fixture on one worker (tests/conftest.py marks them); the order is
# the one conftest gives (the slowest tests first), not loadscope's reordering.
TEST_WORKERS ?= $(shell n=$$(nproc 2>/dev/null || echo 1); echo $$(( n > 8 ? 8 : n )))

test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder tests

demo: $(STAMP)
	$(VENV)/bin/reliable-depth demo --output $(DEMO_OUT)

lint: $(STAMP)
	$(VENV)/bin/ruff check reliable_depth tests benchmarks experiments tools
	$(VENV)/bin/ruff format --check reliable_depth tests benchmarks experiments tools

clean:
	rm -rf $(VENV) $(DEMO_OUT)

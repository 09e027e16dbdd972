# The two quickstart commands of the README live here.
# Every install goes through the lock files in requirements/ (exact versions and hashes); `make lock` refreshes
# them after a change of pyproject.toml's dependencies (one command, run by whoever changes them).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
DEMO := demo
UV_VERSION := 0.13.15
# The platform the locks are resolved for: CPython 3.11 on x86-64 Linux (this machine, CI and the image).
LOCK_FLAGS := --python-version 3.11 --python-platform x86_64-unknown-linux-gnu --generate-hashes --quiet
# FAST=1 (CI does): the dev environment with the fast extra too (CHOLMOD; needs libsuitesparse-dev).
DEV_LOCK := requirements/dev$(if $(FAST),-fast).lock

.PHONY: demo test test-unit install dev lock clean

$(BIN)/activate:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

install: $(BIN)/activate
	$(BIN)/pip install -q -r requirements/base.lock
	$(BIN)/pip install -q --no-deps -e .
	$(BIN)/python -m scalescope.pth

dev: $(BIN)/activate
	$(BIN)/pip install -q -r $(DEV_LOCK)
	$(BIN)/pip install -q --no-deps -e .
	$(BIN)/python -m scalescope.pth

# Refresh requirements/*.lock from pyproject.toml (newest versions its ranges allow): base = the runtime
# dependencies (make install), dev = runtime + the dev extra (make dev / make test), dev-fast = dev + the fast
# extra (make test FAST=1, CI), image = runtime + the fast extra (the Dockerfile). Commit the four files.
lock: $(BIN)/activate
	$(BIN)/pip install -q "uv==$(UV_VERSION)"
	$(BIN)/uv pip compile pyproject.toml $(LOCK_FLAGS) -o requirements/base.lock
	$(BIN)/uv pip compile pyproject.toml --extra dev $(LOCK_FLAGS) -o requirements/dev.lock
	$(BIN)/uv pip compile pyproject.toml --extra dev --extra fast $(LOCK_FLAGS) -o requirements/dev-fast.lock
	$(BIN)/uv pip compile pyproject.toml --extra fast $(LOCK_FLAGS) -o requirements/image.lock

# Main job: generate the synthetic benchmark and reproduce the paper's pipeline on it.
demo: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/scalescope dataset synthetic $(DEMO)/synthetic
	OPENBLAS_NUM_THREADS=1 $(BIN)/scalescope reproduce $(DEMO)/synthetic --out $(DEMO)/results

# Lint (ruff, configured in pyproject.toml), then the whole test suite (starts PostgreSQL/Redis if they are down) on
# TEST_WORKERS pytest-xdist workers: a test file to a worker (its module fixtures built once), in the order
# tests/conftest.py gives them (the system tier's long files first), each worker with its own database and Redis
# database. The suite mostly waits (workers starting, leases, timeouts, subprocesses), so more workers than cores
# pay off (README "Tests"); TEST_WORKERS=0 runs it in one process.
TEST_WORKERS ?= 3
test: dev
	$(BIN)/ruff check .
	bash .ci/services
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder) $(PYTEST_ARGS)

# The unit tier alone (tests/unit: no services, no worker processes; README "Tests"): the developer's loop, about a
# minute on 2 cores. It reinstalls the dev environment only when the lock file or pyproject.toml changed since.
test-unit: $(VENV)/.dev-$(notdir $(DEV_LOCK))
	$(BIN)/ruff check .
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest tests/unit -m unit $(PYTEST_ARGS)

$(VENV)/.dev-$(notdir $(DEV_LOCK)): $(DEV_LOCK) pyproject.toml
	$(MAKE) dev
	touch $@

clean:
	rm -rf $(VENV) $(DEMO) *.egg-info

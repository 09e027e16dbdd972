# The two quickstart commands of the README live here.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
DEMO := demo

.PHONY: demo test install dev clean

$(BIN)/activate:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

install: $(BIN)/activate
	$(BIN)/pip install -q -e .

dev: $(BIN)/activate
	$(BIN)/pip install -q -e '.[dev]'

# Main job: generate the synthetic benchmark and reproduce the paper's pipeline on it.
demo: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/scalescope dataset synthetic $(DEMO)/synthetic
	OPENBLAS_NUM_THREADS=1 $(BIN)/scalescope reproduce $(DEMO)/synthetic --out $(DEMO)/results

# Whole test suite (starts PostgreSQL/Redis if they are down).
test: dev
	bash .ci/services
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) $(DEMO) *.egg-info

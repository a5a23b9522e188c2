# Quick start: `make reproduce` (the paper study) and `make test` (the test suite).
# Both create and use a virtual environment at .venv in the repository root.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup lint test test-all reproduce bench docs clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip >/dev/null
	$(BIN)/python -m pip install -e ".[test]"
	touch $(STAMP)

setup: $(STAMP)

# lint, format and types (pyproject.toml's [tool.ruff] and [tool.mypy]); .ci/run runs it before the tests
LINTED := src benchmarks tools
lint: $(STAMP)
	$(BIN)/ruff check $(LINTED)
	$(BIN)/ruff format --check $(LINTED)
	$(BIN)/mypy

# Two worker processes (pytest-xdist), each test file whole on one of them (module fixtures stay shared).
PYTEST := $(BIN)/python -m pytest -q -n 2 --dist loadfile --durations=15

test: $(STAMP)
	$(PYTEST)

test-all: $(STAMP)
	$(PYTEST) -m "slow or not slow"

reproduce: $(STAMP)
	$(BIN)/ergodic-sddp reproduce

bench: $(STAMP)
	$(BIN)/python -m benchmarks.bench --json BENCHMARKS.json

# the README's tables from docs/study_summary.json (refreshed from results/ when a study ran) and BENCHMARKS.json;
# the editors' JSON Schemas (docs/*.schema.json) from the file schema
docs: $(STAMP)
	$(BIN)/python -m ergodic_sddp.io.json_schema
	$(BIN)/python -m tools.docs_tables $(if $(wildcard results/summary.json),--update-from results)

clean:
	rm -rf $(VENV) results

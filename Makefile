# Quick start: `make reproduce` (the paper study) and `make test` (the test suite).
# Both create and use a virtual environment at .venv in the repository root.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup lint test test-all reproduce bench docs search-tables clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip >/dev/null
	$(BIN)/python -m pip install -e ".[test,docs]"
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

# the search pages' Monte Carlo tables (docs/searching.md): every search scenario with TRIALS trials of its
# five methods (common random numbers, seed 0) in WORKERS threads (default: one per core), each table.md
# copied to docs/search_tables/ and written into the page's generated blocks (tools/docs_tables)
SEARCH_SCENARIOS := search_one_target search_bearing search_two_modes search_large_map
TRIALS ?= 100
WORKERS ?=
search-tables: $(STAMP)
	mkdir -p docs/search_tables
	for s in $(SEARCH_SCENARIOS); do \
	  $(BIN)/ergodic-sddp search examples/$$s.toml --trials $(TRIALS) $(if $(WORKERS),--workers $(WORKERS)) \
	    --out results/$$s && \
	  cp results/$$s/table.md docs/search_tables/$$s.md || exit 1; \
	done
	$(BIN)/python -m tools.docs_tables

# the tables of README.md, BENCHMARKS.md and the site's pages from docs/study_summary.json (refreshed from
# results/ when a study ran) and BENCHMARKS.json; the editors' JSON Schemas (docs/*.schema.json) from the
# file schema; then the documentation site (mkdocs.yml) into site/, strictly: a broken link or reference fails
docs: $(STAMP)
	$(BIN)/python -m ergodic_sddp.io.json_schema
	$(BIN)/python -m tools.docs_tables $(if $(wildcard results/summary.json),--update-from results)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet

clean:
	rm -rf $(VENV) results site

# The two commands of the README: `make demo` and `make test`. Both create .venv if missing.
# `make demo` installs the package with its base dependencies only; `make test` adds the `test` extra
# (which pulls in every other extra, so that all of the package is tested, and builds the docs site);
# `make docs` builds the site into site/.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
PIP := $(BIN)/python -m pip install -q --disable-pip-version-check
BASE_STAMP := $(VENV)/.base-stamp
TEST_STAMP := $(VENV)/.test-stamp
BENCH_STAMP := $(VENV)/.bench-stamp
DOCS_STAMP := $(VENV)/.docs-stamp
export MPLBACKEND := Agg

.PHONY: demo test lint bench setup dist docs clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(BASE_STAMP): pyproject.toml | $(BIN)/python
	$(PIP) -e .
	touch $@

$(TEST_STAMP): pyproject.toml | $(BIN)/python
	$(PIP) -e '.[test]'
	touch $@

$(DOCS_STAMP): pyproject.toml | $(BIN)/python
	$(PIP) -e '.[docs]'
	touch $@

$(BENCH_STAMP): $(TEST_STAMP)
	$(PIP) -e '.[test,bench]'
	touch $@

setup: $(TEST_STAMP)

demo: $(BASE_STAMP)
	$(BIN)/formation-mpc demo

lint: $(TEST_STAMP)
	$(BIN)/ruff check src tests benchmarks examples
	$(BIN)/ruff format --check src tests benchmarks examples
	$(BIN)/mypy

# The suite in two parts, both always run: the tests that need no network in two processes (pytest-xdist, one
# per core of a 2-core machine: 9-11 min there; work stealing, so that a process that has run out of tests takes
# some of the other's instead of waiting for it), then the `network` tests one at a time, since they time real
# processes in wall time and would share the cores with the first part.
test: lint
	@status=0; \
	$(BIN)/python -m pytest -q -n 2 --dist worksteal -m "not network" || status=1; \
	$(BIN)/python -m pytest -q -m network || status=1; \
	exit $$status

# the documentation site into site/ (the test suite builds it with --strict too); needs the docs extra only
docs: $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/python -m mkdocs build --strict

bench: $(BENCH_STAMP)
	$(BIN)/python benchmarks/run_all.py

dist: $(TEST_STAMP)
	$(PIP) build
	$(BIN)/python -m build

clean:
	rm -rf $(VENV) results site dist build .pytest_cache .mypy_cache .ruff_cache

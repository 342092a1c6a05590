# Two commands on a fresh machine: `make demo` and `make test`. Both create the environment first.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
EXTRAS ?= dev,commonroad,solvers,distributed

.PHONY: env demo test test-all lint format clean docs fuzz

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e ".[$(EXTRAS)]"
	@touch $(STAMP)

env: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/mpcmerge demo --out runs/demo

test: $(STAMP)
	$(PY) -m pytest

# the documentation site (mkdocs-material, API pages from the docstrings) into runs/site; --strict:
# any warning (broken link or anchor, missing page or snippet) fails. The docs extra is installed
# on first use, so `make test`'s environment stays as it is.
DOCS_STAMP := $(VENV)/.docs-stamp

$(DOCS_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -c constraints.txt -e ".[docs]"
	@touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --site-dir runs/site

test-all: $(STAMP)
	$(PY) -m pytest -m ""

# long fuzzing runs (minutes); the readers: 10 000 mutated input files each; the planners: 100 000
# random scenes each (about 20 minutes)
fuzz: $(STAMP)
	$(PY) -m benchmarks.fuzz_readers --n 10000
	$(PY) -m benchmarks.fuzz_planner --n 100000

lint: $(STAMP)
	$(VENV)/bin/ruff check mpcmerge tests benchmarks examples
	$(VENV)/bin/ruff format --check mpcmerge tests benchmarks examples
	$(VENV)/bin/mypy

format: $(STAMP)
	$(VENV)/bin/ruff format mpcmerge tests benchmarks examples
	$(VENV)/bin/ruff check --fix mpcmerge tests benchmarks examples

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache

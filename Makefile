# MRC: the two commands a newcomer needs are `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DEMO   ?= demo-data/phantom-seed0

.PHONY: setup demo test lint bench clean app

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

## Generate the built-in phantom, run MRC on it, write recordings/demo.rrd, print the summary.
demo: $(STAMP)
	$(BIN)/mrc phantom $(DEMO) --seed 0
	$(BIN)/mrc compensate $(DEMO) --out $(DEMO)/mrc-run.npz
	$(BIN)/mrc evaluate $(DEMO)/mrc-run.npz $(DEMO)
	$(BIN)/mrc-viewer run $(DEMO) --save recordings/demo.rrd

## Lint and run the whole test suite.
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_engine.py

clean:
	rm -rf $(VENV) demo-data .pytest_cache .ruff_cache

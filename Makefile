# MRC: the two commands a newcomer needs are `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DEMO   ?= demo-data/phantom-seed0

.PHONY: setup demo test lint bench clean app browser pacs

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

## Generate the built-in phantom, run MRC on it, write recordings/demo.rrd, print the summary.
demo: $(STAMP)
	mkdir -p $(dir $(DEMO))
	$(BIN)/mrc phantom $(DEMO) --seed 0
	$(BIN)/mrc compensate $(DEMO) --out $(DEMO)/mrc-run.npz
	$(BIN)/mrc evaluate $(DEMO)/mrc-run.npz $(DEMO)
	$(BIN)/mrc-viewer run $(DEMO) --save recordings/demo.rrd

## Debian's Chromium for the browser end-to-end test (installed as root, never downloaded).
browser:
	@if [ -x /usr/lib/chromium/chromium ]; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; \
	else echo "chromium is not installed and this is not root: the browser test will be skipped"; fi

## Debian's Orthanc with its DICOMweb plugin: the real PACS of the PACS tests (root only).
pacs:
	@if command -v Orthanc >/dev/null && [ -e /usr/share/orthanc/plugins/libOrthancDicomWeb.so ]; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq orthanc orthanc-dicomweb; \
	else echo "orthanc is not installed and this is not root: the PACS tests will be skipped"; fi

## Lint and run the whole test suite.
test: $(STAMP) browser pacs
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

## Open the clinician's browser app on the demo phantom.
app: $(STAMP)
	mkdir -p $(dir $(DEMO))
	test -f $(DEMO)/meta.json || $(BIN)/mrc phantom $(DEMO) --seed 0
	$(BIN)/mrc-viewer app $(DEMO)

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_engine.py

clean:
	rm -rf $(VENV) demo-data .pytest_cache .ruff_cache

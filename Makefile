# MRC: the two commands a newcomer needs are `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DOCS_STAMP := $(VENV)/.installed-docs
DEMO   ?= demo-data/phantom-seed0
# Extra arguments of `make app`, e.g. APP_ARGS='--port 7861 --no-browser'.
APP_ARGS ?=

.PHONY: setup demo test lint bench clean app browser pacs dicom3tools postgres docs

# Every extra (viewer, app, pacs, batch, plots, study) and the test tools; `pip install mrc`
# alone is the engine and the mrc command (docs/INSTALL.md).
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[all,test]'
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

## Debian's dicom3tools (dciodvfy, dcentvfy): the DICOM validators of the export tests (root only).
dicom3tools:
	@if command -v dciodvfy >/dev/null && command -v dcentvfy >/dev/null; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq dicom3tools; \
	else echo "dicom3tools is not installed and this is not root: the DICOM validator tests will be skipped"; fi

## Debian's PostgreSQL server: the real database of the reader-study tests (root only; the
## tests start their own throw-away server, never the system's).
postgres:
	@if ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql; \
	else echo "postgresql is not installed and this is not root: the PostgreSQL study tests will be skipped"; fi

## Lint and run the whole test suite.
test: $(STAMP) browser pacs dicom3tools postgres
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

## Open the clinician's browser app on the demo phantom.
app: $(STAMP)
	mkdir -p $(dir $(DEMO))
	test -f $(DEMO)/meta.json || $(BIN)/mrc phantom $(DEMO) --seed 0
	$(BIN)/mrc-viewer app $(DEMO) $(APP_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .

$(DOCS_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[all,docs]'
	touch $(DOCS_STAMP)

## The API reference from the docstrings (Sphinx + numpydoc, warnings are errors): docs/_build/html.
docs: $(DOCS_STAMP)
	$(BIN)/python -m sphinx -W --keep-going -q -b html docs/api docs/_build/html
	@echo "wrote docs/_build/html/index.html"

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_engine.py

clean:
	rm -rf $(VENV) demo-data .pytest_cache .ruff_cache docs/_build

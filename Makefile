# tiptrack: `make demo` and `make test` do all the set-up on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
NIIVUE := python/tiptrack/display/static/vendor/niivue.js
export CARGO_TARGET_DIR ?= $(CURDIR)/target
# A clean CI build gains nothing from incremental caches; they doubled the target's size on disk.
ifeq ($(CI),true)
export CARGO_INCREMENTAL ?= 0
endif

.PHONY: demo test bench build venv test-rust test-python clean

$(STAMP): requirements.txt requirements-dev.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip==23.2.1 >/dev/null 2>&1 || true
	$(BIN)/pip install -q -r requirements-dev.txt
	touch $(STAMP)

venv: $(STAMP)

## build: compile the Rust engine (release), install the package into .venv, and the display's viewer
build: $(STAMP) $(NIIVUE)
	$(BIN)/maturin develop --release -q

# The display's viewer (docs/display.md): NiiVue from the npm registry, exactly as web/package-lock.json
# pins it, its self-contained bundle copied beside the page (not committed).
$(NIIVUE): web/package.json web/package-lock.json
	cd web && npm ci --ignore-scripts --no-audit --no-fund --loglevel=error
	mkdir -p $(dir $(NIIVUE))
	cp web/node_modules/@niivue/niivue/dist/index.js $(NIIVUE)

## demo: simulate an operating room, run every method, print the comparison, write the report
demo: build
	$(BIN)/tiptrack demo

## test: every Rust and Python test
test: build test-rust test-python

test-rust:
	cargo test --workspace --exclude tiptrack-py -q

test-python: build
	$(BIN)/python -m pytest tests

## bench: filters and fusion against filterpy, Stone Soup and numpy in one run
bench: build
	$(BIN)/tiptrack bench

clean:
	rm -rf $(VENV) target web/node_modules $(dir $(NIIVUE))

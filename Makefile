# tiptrack: `make demo` and `make test` do all the set-up on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export CARGO_TARGET_DIR ?= $(CURDIR)/target

.PHONY: demo test bench build venv test-rust test-python clean

$(STAMP): requirements.txt requirements-dev.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip==23.2.1 >/dev/null 2>&1 || true
	$(BIN)/pip install -q -r requirements-dev.txt
	touch $(STAMP)

venv: $(STAMP)

## build: compile the Rust engine (release) and install the package into .venv
build: $(STAMP)
	$(BIN)/maturin develop --release -q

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
	rm -rf $(VENV) target

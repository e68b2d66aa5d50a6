# bimloc: the two commands of the quick start are `make run` and `make test`.
SHELL := /bin/bash

export ORT_DYLIB_PATH ?= $(CURDIR)/.ort/lib/libonnxruntime.so
BIMLOC_BIND ?= 127.0.0.1:8080
BIMLOC_DB ?= ./bimloc.db
export BIMLOC_BIND BIMLOC_DB
CARGO ?= cargo
PYTEST := python/.venv/bin/python -m pytest
# The service binary `cargo test` builds; the pipeline's tests upload their exported model to it.
export BIMLOC_BIN ?= $(or $(CARGO_TARGET_DIR),$(CURDIR)/target)/debug/bimloc

.PHONY: setup build run test test-rust test-python test-bench lint fmt

## Install whatever is missing (idempotent).
setup:
	bash scripts/setup.sh

build: setup
	$(CARGO) build --release --locked --bin bimloc

## Build and run the service, with the demo project (demo/) imported on first start.
DEMO_DIR ?= demo
run: build
	$(CARGO) run --release --locked --bin bimloc -- serve --demo-dir $(DEMO_DIR)

## Run every test: the Rust crate (real HTTP, SQLite, OpenCV, ONNX Runtime) and the Python pipeline.
test: setup test-rust test-python test-bench

test-rust:
	$(CARGO) test --locked

test-python:
	@if [ -x python/.venv/bin/python ]; then $(PYTEST) -q python/tests; else echo "python/.venv missing: run make setup" >&2; exit 1; fi

## Smoke runs of the benchmarks (bench/: seconds each, so they cannot rot; the full runs are
## bench/accuracy and bench/latency, see docs/benchmarks.md).
test-bench:
	@if [ -x .venv-bench/bin/python ]; then .venv-bench/bin/python -m pytest -q bench/tests; else echo ".venv-bench missing: run make setup" >&2; exit 1; fi

## Formatting and lints, as CI runs them.
lint: setup
	$(CARGO) fmt --check
	$(CARGO) clippy --locked --all-targets -- -D warnings

fmt:
	$(CARGO) fmt

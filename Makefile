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

.PHONY: setup setup-service build run test test-rust test-rust-postgres test-python test-bench lint fmt

## Install whatever is missing (idempotent): everything the tests need (setup), or only what the
## service needs to build and run (setup-service: Debian packages and ONNX Runtime).
setup:
	bash scripts/setup.sh

setup-service:
	bash scripts/setup.sh service

build: setup-service
	$(CARGO) build --release --locked --bin bimloc

## Build and run the service, with the demo project (demo/) imported on first start.
DEMO_DIR ?= demo
run: build
	$(CARGO) run --release --locked --bin bimloc -- serve --demo-dir $(DEMO_DIR)

## Run every test: the Rust crate (real HTTP, SQLite, OpenCV, ONNX Runtime), its HTTP suites again
## on PostgreSQL, and the Python pipeline.
test: setup test-rust test-rust-postgres test-python test-bench

## Every Rust test on SQLite, and tests/replicas.rs (two `bimloc serve` processes on one
## PostgreSQL; a throw-away server, scripts/pg-throwaway.sh).
test-rust:
	$(CARGO) test --locked

## The HTTP suites on PostgreSQL: every server of theirs on a new database of one throw-away
## server per test binary (or of BIMLOC_TEST_POSTGRES_URL).
POSTGRES_SUITES := --test api --test contract --test keyframe_import --test localize_http --test posenet --test demo
test-rust-postgres:
	BIMLOC_TEST_DB=postgres $(CARGO) test --locked $(POSTGRES_SUITES)

test-python:
	@if [ -x python/.venv/bin/python ]; then $(PYTEST) -q python/tests; else echo "python/.venv missing: run make setup" >&2; exit 1; fi

## Smoke runs of the benchmarks (bench/: seconds each, so they cannot rot; the full runs are
## bench/accuracy and bench/latency, see docs/benchmarks.md).
test-bench:
	@if [ -x .venv-bench/bin/python ]; then .venv-bench/bin/python -m pytest -q bench/tests; else echo ".venv-bench missing: run make setup" >&2; exit 1; fi

## Formatting and lints, as CI runs them.
lint: setup-service
	$(CARGO) fmt --check
	$(CARGO) clippy --locked --all-targets -- -D warnings

fmt:
	$(CARGO) fmt

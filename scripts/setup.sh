#!/usr/bin/env bash
# Idempotent installer for everything bimloc builds, runs and tests with:
#   scripts/setup.sh service   what the service needs to build and run (`make run`, `make build`)
#   scripts/setup.sh           that, plus what the tests and benchmarks need (`make test`)
#
# Installs only what is missing, from the package registries alone:
#   - Debian packages of the service: OpenCV 4.6 (-dev), clang/libclang (opencv crate bindings),
#     pkg-config, SQLite (-dev, linked by sqlx), pip and unzip (to take ONNX Runtime from its wheel);
#   - the ONNX Runtime shared library, taken from the `onnxruntime` wheel on PyPI into .ort/lib
#     (ignored by git); the service finds it through ORT_DYLIB_PATH (the Makefile sets it);
#   - for the tests: Python venv support, Chromium and ChromeDriver (the viewer's browser test,
#     tests/viewer.rs), wrk (the load generator of bench/latency), PostgreSQL 15 (the HTTP suite
#     runs on it too, and tests/replicas.rs needs it; scripts/pg-throwaway.sh starts a server);
#   - for the tests: the API tools' and the benchmarks' Python environments (.venv-tools,
#     .venv-bench) and the offline pipeline's (scripts/setup-python.sh, into python/.venv).
# Uses sudo when not run as root. Safe to run any number of times.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

mode="${1:-all}"
case "$mode" in
  service | all) ;;
  *) echo "usage: scripts/setup.sh [service]" >&2; exit 2 ;;
esac

ORT_VERSION="${BIMLOC_ORT_VERSION:-1.31.1}"
APT_PACKAGES=(
  build-essential pkg-config clang libclang-dev libopencv-dev libsqlite3-dev
  python3 python3-pip unzip curl ca-certificates
)
if [ "$mode" = all ]; then
  APT_PACKAGES+=(python3-venv chromium chromium-driver wrk postgresql)
fi

say() { printf '[setup] %s\n' "$*"; }

sudo_cmd=()
if [ "$(id -u)" -ne 0 ]; then sudo_cmd=(sudo); fi

# --- Debian packages --------------------------------------------------------------------------
missing=()
for pkg in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  say "installing Debian packages: ${missing[*]}"
  "${sudo_cmd[@]}" apt-get update -qq
  "${sudo_cmd[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# --- Rust -------------------------------------------------------------------------------------
if ! command -v cargo >/dev/null 2>&1; then
  say "cargo not found: bimloc needs a Rust toolchain >= 1.94 (rustup) on PATH" >&2
  exit 1
fi

# --- ONNX Runtime shared library from the PyPI wheel -------------------------------------------
ort_dir="$root/.ort/lib"
ort_lib="$ort_dir/libonnxruntime.so.$ORT_VERSION"
if [ ! -f "$ort_lib" ]; then
  say "fetching onnxruntime $ORT_VERSION wheel from PyPI for its shared library"
  wheels="$root/.cache/wheels"
  mkdir -p "$wheels" "$ort_dir"
  python3 -m pip download -q --no-deps --only-binary=:all: -d "$wheels" "onnxruntime==$ORT_VERSION"
  wheel="$(ls "$wheels"/onnxruntime-"$ORT_VERSION"-*.whl | head -n 1)"
  tmp="$(mktemp -d)"
  unzip -q -o "$wheel" "onnxruntime/capi/libonnxruntime.so*" -d "$tmp"
  cp "$tmp"/onnxruntime/capi/libonnxruntime.so.* "$ort_dir/"
  rm -rf "$tmp"
fi
ln -sfn "libonnxruntime.so.$ORT_VERSION" "$ort_dir/libonnxruntime.so"

if [ "$mode" = service ]; then
  say "ready to build and serve (ORT_DYLIB_PATH=$ort_dir/libonnxruntime.so)"
  exit 0
fi

# --- Pinned venvs of their own (ignored by git); a stamp holds the requirements' hash ----------
# pinned_venv DIR REQUIREMENTS: (re)creates DIR when it is missing or REQUIREMENTS changed.
pinned_venv() {
  local venv="$root/$1" req="$root/$2" want
  want="$(sha256sum "$req" | cut -d' ' -f1)"
  if [ ! -x "$venv/bin/python" ] || [ "$(cat "$venv/.bimloc-stamp" 2>/dev/null)" != "$want" ]; then
    say "creating $venv (pinned in $2)"
    python3 -m venv "$venv"
    "$venv/bin/python" -m pip install -q --upgrade pip
    "$venv/bin/python" -m pip install -q -r "$req"
    echo "$want" > "$venv/.bimloc-stamp"
  fi
}
# The HTTP API's test tools (openapi-python-client, openapi-spec-validator).
pinned_venv .venv-tools scripts/requirements-tools.txt
# The benchmarks (bench/: the Python twin, PnP solvers, smoke tests; wrk, the load generator,
# is a Debian package above).
pinned_venv .venv-bench bench/requirements.txt

# --- The offline pipeline's Python environment ----------------------------------------------------
if [ -f "$root/scripts/setup-python.sh" ]; then
  bash "$root/scripts/setup-python.sh"
fi

say "ready (ORT_DYLIB_PATH=$ort_dir/libonnxruntime.so)"

#!/usr/bin/env bash
# Idempotent set-up of the offline pipeline's Python environment (python/.venv).
#
# Creates python/.venv with `python3 -m venv` (Python 3.11: bpy 5.0.1 exists for no other), then
# installs python/ in editable mode with its exact pins and the dev and train extras (pytest, ruff;
# torch, torchvision, onnx, onnxruntime, matplotlib) from PyPI. torch brings ~3 GB of CUDA wheels
# (pip caches them). BIMLOC_NO_TRAIN=1 leaves the train extra out (its tests then skip).
# A stamp in the venv holds the hash of pyproject.toml: when it matches, nothing is done, so running
# this on every `make test` costs milliseconds. Delete python/.venv (or change pyproject.toml) to
# force a reinstall. Nothing is cached outside the repository except pip's own cache.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py_dir="$root/python"
venv="$py_dir/.venv"
stamp="$venv/.bimloc-stamp"
PYTHON="${BIMLOC_PYTHON:-python3}"

say() { printf '[setup-python] %s\n' "$*"; }

extras="dev,train"
[ "${BIMLOC_NO_TRAIN:-0}" = "1" ] && extras="dev"
want="$(sha256sum "$py_dir/pyproject.toml" | cut -d' ' -f1) $extras"
if [ -x "$venv/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] \
   && [ -x "$venv/bin/bimloc-pipeline" ]; then
  say "python/.venv up to date"
  exit 0
fi

ver="$("$PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
if [ "$ver" != "3.11" ]; then
  say "need Python 3.11 (bpy 5.0.1 wheels exist only for it), found $PYTHON = $ver" >&2
  say "set BIMLOC_PYTHON to a python3.11 executable" >&2
  exit 1
fi

if [ ! -x "$venv/bin/python" ]; then
  say "creating python/.venv"
  "$PYTHON" -m venv "$venv"
fi

say "installing bimloc-pipeline[$extras] and its pinned dependencies (bpy ~370 MB, torch + CUDA ~3 GB; first run takes minutes)"
"$venv/bin/python" -m pip install -q --upgrade "pip==25.2"
"$venv/bin/python" -m pip install -q -e "$py_dir[$extras]"

# Smoke test: the heavy modules import, and bpy writes its files inside the project.
export BLENDER_USER_RESOURCES="$py_dir/.venv/blender-user"
export XDG_CACHE_HOME="$py_dir/.venv/cache"
"$venv/bin/python" -c 'import bpy, ifcopenshell, numpy, shapely; print("bpy", bpy.app.version_string, "ifcopenshell", ifcopenshell.version, "numpy", numpy.__version__)'
if [ "$extras" = "dev,train" ]; then
  "$venv/bin/python" -c 'import torch, torchvision.models, onnx, onnxruntime, bpy; print("torch", torch.__version__, "onnx", onnx.__version__, "onnxruntime", onnxruntime.__version__)'
fi

echo "$want" > "$stamp"
say "ready: $venv/bin/bimloc-pipeline"

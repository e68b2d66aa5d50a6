"""Shared fixtures: the sample buildings and one tiny FZK-Haus dataset rendered per session."""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
# Test this checkout's pipeline, wherever the venv's editable install points (git worktrees
# share one venv).
sys.path.insert(0, str(REPO / "python"))

# torchvision segfaults when first imported after bpy has rendered (Cycles' libraries): load it
# first. Without the train extra the PoseNet tests skip.
with contextlib.suppress(ImportError):
    import torchvision.models  # noqa: F401


def bim_dir() -> Path | None:
    candidates = [os.environ.get("BIMLOC_BIM_DIR"), REPO / "shared/data/bim", REPO.parent / "shared/data/bim"]
    for c in candidates:
        if c and (Path(c) / "AC20-FZK-Haus.ifc").is_file():
            return Path(c)
    return None


@pytest.fixture(scope="session")
def fzk_path() -> Path:
    d = bim_dir()
    if d is None:
        pytest.skip("AC20-FZK-Haus.ifc not found (set BIMLOC_BIM_DIR or check out ../shared)")
    return d / "AC20-FZK-Haus.ifc"


@pytest.fixture(scope="session")
def fzk_model(fzk_path):
    from bimloc_pipeline.ifcmodel import load_model

    model = load_model(fzk_path)
    _ = model.elements
    return model


@pytest.fixture(scope="session")
def fzk_tiny(fzk_path, tmp_path_factory) -> tuple[Path, dict]:
    """``bimloc-pipeline all FZK --preset tiny`` run once, in-process: (out dir, summary)."""
    import json

    from bimloc_pipeline.cli import apply_overrides, build_parser, run_stage
    from bimloc_pipeline.presets import get_preset

    out = tmp_path_factory.mktemp("fzk") / "fzk-tiny"
    args = build_parser().parse_args(["all", str(fzk_path), "--preset", "tiny", "--out", str(out), "--tar"])
    preset, changed = apply_overrides(get_preset("tiny"), args)
    summary = run_stage("all", fzk_path, preset, out, False, True, changed)
    json.dumps(summary)  # the CLI prints it: it must serialise
    return out, summary

"""Fixtures the bench smoke tests share."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def service_binary() -> Path:
    """$BIMLOC_BIN (which must exist), else {$CARGO_TARGET_DIR or target}/{release,debug}/bimloc;
    skips without one."""
    if os.environ.get("BIMLOC_BIN"):
        path = Path(os.environ["BIMLOC_BIN"])
        assert path.is_file(), f"BIMLOC_BIN={path} does not exist"
        return path
    target = Path(os.environ.get("CARGO_TARGET_DIR") or ROOT / "target")
    for candidate in (target / "release" / "bimloc", target / "debug" / "bimloc"):
        if candidate.is_file():
            return candidate
    pytest.skip("no bimloc binary: cargo build --bin bimloc (or set BIMLOC_BIN)")

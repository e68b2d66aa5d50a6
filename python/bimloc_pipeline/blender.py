"""Loading ``bpy`` (Blender as a Python module) with its files kept inside the project.

bpy writes into ``~/.config/blender`` and ``~/.cache`` unless ``BLENDER_USER_RESOURCES`` and
``XDG_CACHE_HOME`` point elsewhere; they must be set before the first import.
"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

_PROJECT_STATE = Path(sys.prefix) if sys.prefix != sys.base_prefix else Path.cwd() / ".bimloc"


def import_bpy():
    """Import and return ``bpy``, with Blender's user and cache folders inside the venv."""
    if "bpy" not in sys.modules:
        os.environ.setdefault("BLENDER_USER_RESOURCES", str(_PROJECT_STATE / "blender-user"))
        os.environ.setdefault("XDG_CACHE_HOME", str(_PROJECT_STATE / "cache"))
    import bpy

    return bpy


@contextlib.contextmanager
def quiet_stdout():
    """Silence Blender's per-frame chatter on stdout (C level too); stderr is left alone."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)

"""The Python twin of bimloc's localize endpoint: FastAPI + opencv-python + onnxruntime + numpy,
the service one would otherwise write, serving `POST /v1/projects/{project}/localize` from a
copy of the Rust service's SQLite database (see README.md).

    BIMLOC_TWIN_DB=copy.db .venv-bench/bin/uvicorn twin:app --app-dir bench/python_twin \
        --host 127.0.0.1 --port 8090 --workers 2

Settings (environment, read by every worker process):
- `BIMLOC_TWIN_DB`: the database file (required).
- `BIMLOC_TWIN_PNP`: `lo-ransac` (default: the Rust service's algorithm) or `opencv`
  (cv2.solvePnPRansac + solvePnPRefineLM, what a Python service would usually write).
- `BIMLOC_TWIN_PRELOAD`: `1` (default) loads every project's keyframes and model at start-up,
  so that each worker is warm before the first request; `0` loads them on first use, as the
  Rust service does.

Each worker handles one request at a time: the handler does the CPU work inline, so the
deployment's parallelism is its worker processes (one per core), not threads.
"""

from __future__ import annotations

import json
import math
import os
import sys
from contextlib import asynccontextmanager

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from starlette.datastructures import UploadFile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import localize as loc

MAX_IMAGE_BYTES = 32 << 20  # --max-image-bytes default
MAX_FIELD_BYTES = 4096  # intrinsics, prior, options


class State:
    """Per worker: the database connection, the index per project (reloaded when its active
    keyframe set changes) and the PoseNet session per model sha256."""

    def __init__(self, db_path, pnp):
        self.conn = loc.connect(db_path)
        self.indexes = {}
        self.models = {}
        self.pnp = {"lo-ransac": loc.solve_pnp_lo_ransac, "opencv": loc.solve_pnp_opencv}[pnp]

    def index(self, project):
        set_id = loc.active_set_id(self.conn, project)
        if set_id is None:
            self.indexes.pop(project, None)
            return None
        cached = self.indexes.get(project)
        if cached is None or cached.set_id != set_id:
            cached = self.indexes[project] = loc.load_index(self.conn, set_id, project)
        return cached

    def posenet(self, project, sha256):
        if sha256 not in self.models:
            self.models[sha256] = loc.PoseNet.from_db(self.conn, project)
        return self.models[sha256]


state: State | None = None


@asynccontextmanager
async def lifespan(_app):
    global state
    db = os.environ.get("BIMLOC_TWIN_DB")
    if not db or not os.path.exists(db):
        raise RuntimeError(f"BIMLOC_TWIN_DB must name an existing bimloc database, not {db!r}")
    state = State(db, os.environ.get("BIMLOC_TWIN_PNP", "lo-ransac"))
    if os.environ.get("BIMLOC_TWIN_PRELOAD", "1") == "1":
        for (project,) in state.conn.execute("select id from project").fetchall():
            state.index(project)
            sha = loc.model_sha256(state.conn, project)
            if sha:
                state.posenet(project, sha)
    yield


app = FastAPI(title="bimloc Python twin", lifespan=lifespan)


def error(status, code, message):
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status)


class InvalidFieldError(Exception):
    def __init__(self, message):
        self.message = message


def _json_field(name, text, required_keys, optional_keys=()):
    try:
        value = json.loads(text)
    except ValueError as e:
        raise InvalidFieldError(f"{name}: {e}") from None
    if not isinstance(value, dict):
        raise InvalidFieldError(f"{name}: expected an object")
    unknown = set(value) - set(required_keys) - set(optional_keys)
    missing = set(required_keys) - set(value)
    if unknown or missing:
        raise InvalidFieldError(f"{name}: unknown fields {sorted(unknown)}, missing fields {sorted(missing)}")
    return value


def _number(name, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InvalidFieldError(f"{name}: expected a number")
    return float(v)


def parse_intrinsics(text):
    v = _json_field("intrinsics", text, ("fx", "fy", "cx", "cy"))
    return loc.Intrinsics(*(_number("intrinsics", v[k]) for k in ("fx", "fy", "cx", "cy")))


def parse_prior(text):
    """The `prior` field: a world_from_camera pose; the quaternion's norm within 0.05 of 1."""
    v = _json_field("prior", text, ("position", "orientation"))
    p = _json_field("prior", json.dumps(v["position"]), ("x", "y", "z"))
    q = _json_field("prior", json.dumps(v["orientation"]), ("qw", "qx", "qy", "qz"))
    position = np.array([_number("prior", p[k]) for k in ("x", "y", "z")])
    quat = np.array([_number("prior", q[k]) for k in ("qw", "qx", "qy", "qz")])
    if not np.all(np.isfinite(quat)):
        raise InvalidFieldError("prior: quaternion has a non-finite component")
    norm = float(np.linalg.norm(quat))
    if abs(norm - 1.0) > 0.05:
        raise InvalidFieldError(f"prior: quaternion norm {norm} is not within 0.05 of 1")
    if not np.all(np.isfinite(position)):
        raise InvalidFieldError("prior: position must be finite")
    return loc.Pose(position, quat / norm)


def parse_options(text):
    v = _json_field("options", text, (), ("refine", "top_k", "retrieval_k", "max_features", "store"))
    for key in ("top_k", "retrieval_k", "max_features"):
        if v.get(key) is not None and (isinstance(v[key], bool) or not isinstance(v[key], int) or v[key] < 0):
            raise InvalidFieldError(f"options: {key} must be a non-negative integer")
    for key in ("refine", "store"):
        if key in v and not isinstance(v[key], bool):
            raise InvalidFieldError(f"options: {key} must be true or false")
    return v


async def _text(value):
    if isinstance(value, UploadFile):
        data = await value.read()
        if len(data) > MAX_FIELD_BYTES:
            raise InvalidFieldError("a JSON field is too long")
        return data.decode("utf-8")
    return value


@app.get("/healthz")
async def healthz():
    return {"status": "ok", "version": "twin"}


@app.post("/v1/projects/{project}/localize")
async def localize_photo(project: str, request: Request):
    """Same fields as the Rust service: `image` (JPEG/PNG), `intrinsics`, `prior`, `options`."""
    try:
        form = await request.form(max_part_size=MAX_IMAGE_BYTES)
    except Exception as e:
        return error(400, "invalid_multipart", f"the body is not a valid multipart form: {e}")
    try:
        image = intrinsics = prior = None
        options = {}
        if "image" in form:
            value = form["image"]
            image = await value.read() if isinstance(value, UploadFile) else value.encode()
            if len(image) > MAX_IMAGE_BYTES:
                return error(413, "payload_too_large", "the image is larger than the limit")
        if "intrinsics" in form:
            intrinsics = parse_intrinsics(await _text(form["intrinsics"]))
        if "prior" in form:
            prior = parse_prior(await _text(form["prior"]))
        if "options" in form:
            options = parse_options(await _text(form["options"]))
    except InvalidFieldError as e:
        return error(400, "invalid_field", e.message)
    if not loc.project_exists(state.conn, project):
        return error(404, "project_not_found", f"no project with id {project!r}")
    if image is None:
        return error(400, "missing_field", "the multipart form has no `image` field")
    index = state.index(project)
    posenet = sha = None
    if prior is None:
        sha = loc.model_sha256(state.conn, project)
        if sha is None:
            return error(
                422,
                "no_coarse_pose",
                "the project has no PoseNet model: upload one (PUT .../model) or send a `prior` pose",
            )
        posenet = state.posenet(project, sha)
    try:
        answer = loc.localize(index, image, intrinsics, prior, options, posenet, sha, state.pnp)
    except loc.LocalizeError as e:
        return error(e.status, e.code, e.message)
    answer["stored"] = False
    return JSONResponse(_finite(answer))


def _finite(value):
    """JSON has no NaN: non-finite numbers become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value

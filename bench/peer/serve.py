"""The peer behind HTTP, as its user would serve it: FastAPI + uvicorn around
bench/peer/localize.py, with the localize form fields the service takes.

    BIMLOC_PEER_KEYFRAMES=demo/keyframes BIMLOC_PEER_FEATURES=orb .venv-bench/bin/python -m uvicorn \\
        serve:app --app-dir bench/peer --host 127.0.0.1 --port 8091 --workers 2
    curl -s http://127.0.0.1:8091/v1/projects/demo/localize -F image=@photo.png \\
        -F 'intrinsics={"fx": 554.26, "fy": 554.26, "cx": 319.5, "cy": 239.5}' \\
        -F 'prior={"position": {"x": 1.1, "y": 0.6, "z": 1.5},
                  "orientation": {"qw": 0.77, "qx": -0.62, "qy": 0.1, "qz": 0.05}}'

Settings (environment, read by every worker process): `BIMLOC_PEER_KEYFRAMES`, the keyframe
dataset directory (required; every project id answers from it), and `BIMLOC_PEER_FEATURES`, `orb`
(default) or `sift`. Each worker extracts the keyframes' features at start-up and keeps them, and
does a request's work inline in the handler, one at a time: the deployment's parallelism is its
worker processes.

`POST /v1/projects/{project}/localize` takes `image` (JPEG/PNG), `intrinsics`, `prior` (required:
the peer has no PoseNet; without it the answer is 422 `no_coarse_pose`) and `options` (read and
ignored), and answers localize.localize's answer. `GET /healthz` answers when the worker is ready.
"""

from __future__ import annotations

import json
import os
import sys
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from starlette.datastructures import UploadFile

sys.path.insert(0, str(Path(__file__).resolve().parent))
import localize as peer

MAX_IMAGE_BYTES = 32 << 20
keyframes: peer.KeyframeSet | None = None


@asynccontextmanager
async def lifespan(_app):
    global keyframes
    directory = os.environ.get("BIMLOC_PEER_KEYFRAMES")
    if not directory or not Path(directory, "manifest.json").is_file():
        raise RuntimeError(f"BIMLOC_PEER_KEYFRAMES must name a keyframe dataset directory, not {directory!r}")
    keyframes = peer.keyframe_set(directory, os.environ.get("BIMLOC_PEER_FEATURES", "orb"))
    yield


app = FastAPI(title="bimloc peer", lifespan=lifespan)


def error(status, code, message):
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status)


async def _text(value):
    return (await value.read()).decode("utf-8") if isinstance(value, UploadFile) else value


@app.get("/healthz")
async def healthz():
    return {
        "status": "ok",
        "version": "peer",
        "features": keyframes.kind,
        "keyframes": len(keyframes.keyframes),
    }


@app.post("/v1/projects/{project}/localize")
async def localize_photo(project: str, request: Request):
    try:
        form = await request.form(max_part_size=MAX_IMAGE_BYTES)
    except Exception as e:
        return error(400, "invalid_multipart", f"the body is not a valid multipart form: {e}")
    if "image" not in form:
        return error(400, "missing_field", "the multipart form has no `image` field")
    value = form["image"]
    image = await value.read() if isinstance(value, UploadFile) else value.encode()
    try:
        intrinsics = json.loads(await _text(form["intrinsics"])) if "intrinsics" in form else None
        prior = json.loads(await _text(form["prior"])) if "prior" in form else None
        if intrinsics is not None:
            intrinsics = {k: float(intrinsics[k]) for k in ("fx", "fy", "cx", "cy")}
        if prior is not None:
            peer.pose_of(prior)
    except (ValueError, KeyError, TypeError) as e:
        return error(400, "invalid_field", f"intrinsics or prior: {e!r}")
    if prior is None:
        return error(422, "no_coarse_pose", "the peer has no PoseNet: send a `prior` pose")
    try:
        answer = peer.localize(keyframes, image, intrinsics, prior)
    except ValueError as e:
        return error(422, "undecodable_image", str(e))
    return answer

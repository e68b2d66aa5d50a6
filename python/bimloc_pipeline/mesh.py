"""``mesh.ply``: the building's surfaces in a keyframe dataset, for ray-casting at any pose.

The triangles are exactly those the depth and semantic images show
(:func:`bimloc_pipeline.ifcmodel.surface_mesh`: every physical element, glass left out), in
world metres (the frame of ``poses.csv``), each with its element index (as in the semantic
images and ``semantic/labels.json``). The layout is fixed (docs/dataset-format.md)::

    ply
    format binary_little_endian 1.0
    comment ...
    element vertex N
    property double x
    property double y
    property double z
    element face M
    property list uchar uint vertex_indices
    property uint element
    end_header
    N x (x, y, z: float64 LE), then M x (3: uint8, i, j, k: uint32 LE, element: uint32 LE)

:func:`read_ply` reads that layout (and refuses others); the validator
(:func:`bimloc_pipeline.dataset.validate`) ray-casts it against the depth maps.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .ifcmodel import SurfaceMesh, sha256_file

FILE = "mesh.ply"

VERTEX = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
FACE = np.dtype([("n", "u1"), ("vertex_indices", "<u4", (3,)), ("element", "<u4")])  # 17 bytes


class MeshFormatError(ValueError):
    """A ``mesh.ply`` that is not in the layout above."""


def _header(n_vertices: int, n_faces: int, comments: list[str]) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0"]
    lines += [f"comment {c}" for c in comments]
    lines += [
        f"element vertex {n_vertices}",
        "property double x",
        "property double y",
        "property double z",
        f"element face {n_faces}",
        "property list uchar uint vertex_indices",
        "property uint element",
        "end_header",
    ]
    return ("\n".join(lines) + "\n").encode("ascii")


def write_ply(path: str | os.PathLike, mesh: SurfaceMesh, comments: list[str] | None = None) -> None:
    """Write ``mesh`` in the layout above (under a temporary name, then renamed)."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
    triangles = np.asarray(mesh.triangles).reshape(-1, 3)
    element = np.asarray(mesh.element).reshape(-1)
    if len(element) != len(triangles):
        raise ValueError(f"{len(triangles)} triangles but {len(element)} element indices")
    if not np.isfinite(vertices).all():
        raise ValueError("non-finite vertex coordinates")
    if len(triangles) and (triangles.min() < 0 or triangles.max() >= len(vertices)):
        raise ValueError("a triangle indexes a missing vertex")
    if len(element) and (element.min() < 0 or element.max() > np.iinfo(np.uint32).max):
        raise ValueError("element indices must fit an unsigned 32-bit integer")
    v = np.empty(len(vertices), dtype=VERTEX)
    v["x"], v["y"], v["z"] = vertices.T
    f = np.empty(len(triangles), dtype=FACE)
    f["n"] = 3
    f["vertex_indices"] = triangles
    f["element"] = element
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as out:
        out.write(_header(len(v), len(f), comments or []))
        out.write(v.tobytes())
        out.write(f.tobytes())
    os.replace(tmp, path)


def read_ply(path: str | os.PathLike) -> SurfaceMesh:
    """Read a ``mesh.ply`` in the layout above; :class:`MeshFormatError` says what differs."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n", 0, 64 * 1024)
    if not data.startswith(b"ply\n") or end < 0:
        raise MeshFormatError("not a PLY file with a header ending in `end_header` within 64 KiB")
    lines = [ln for ln in data[:end].decode("ascii").split("\n") if ln and not ln.startswith("comment")]
    body = data[end + len(b"end_header\n") :]
    try:
        n_v = int(lines[2].split()[2]) if lines[2].startswith("element vertex ") else -1
        n_f = int(lines[6].split()[2]) if lines[6].startswith("element face ") else -1
    except (IndexError, ValueError):
        n_v = n_f = -1
    want = _header(max(n_v, 0), max(n_f, 0), []).decode("ascii").split("\n")[:-2]
    if n_v < 0 or n_f < 0 or lines != want:
        raise MeshFormatError(f"header {lines!r} is not the layout {want!r}")
    size = n_v * VERTEX.itemsize + n_f * FACE.itemsize
    if len(body) != size:
        raise MeshFormatError(f"body is {len(body)} bytes, the header says {size}")
    v = np.frombuffer(body, dtype=VERTEX, count=n_v)
    f = np.frombuffer(body, dtype=FACE, count=n_f, offset=n_v * VERTEX.itemsize)
    if n_f and (f["n"] != 3).any():
        raise MeshFormatError("every face must have 3 vertex indices")
    triangles = f["vertex_indices"].astype(np.int64)
    if n_f and triangles.max() >= n_v:
        raise MeshFormatError(f"a face refers to vertex {int(triangles.max())} of {n_v}")
    vertices = np.column_stack([v["x"], v["y"], v["z"]])
    if not np.isfinite(vertices).all():
        raise MeshFormatError("non-finite vertex coordinates")
    return SurfaceMesh(vertices, triangles, f["element"].astype(np.int64))


def write_dataset_mesh(model, out_dir: str | Path) -> dict:
    """``<out>/mesh.ply`` of ``model``; returns the manifest's ``mesh`` entry."""
    out = Path(out_dir)
    mesh = model.surface_mesh()
    comments = [
        f"bimloc mesh of {model.path.name} (sha256 {model.sha256})",
        "world metres, the frame of poses.csv; the surfaces the depth maps show (no glass)",
        "face element: the element index of semantic/labels.json (0: none)",
    ]
    write_ply(out / FILE, mesh, comments)
    return {"file": FILE, "triangles": len(mesh.triangles), "sha256": sha256_file(out / FILE)}


def add_to_manifest(out_dir: str | Path, entry: dict) -> dict:
    """Set ``mesh`` in an existing ``<out>/manifest.json`` (before ``source``), keeping the rest."""
    path = Path(out_dir) / "manifest.json"
    manifest = json.loads(path.read_text())
    updated = {}
    for key, value in manifest.items():
        if key == "source":
            updated["mesh"] = entry
        if key != "mesh":
            updated[key] = value
    updated.setdefault("mesh", entry)
    path.write_text(json.dumps(updated, indent=1, ensure_ascii=False))
    return updated

"""The IFC adapter: everything that touches ifcopenshell lives here.

:func:`load_model` opens an IFC file (IFC2X3 or IFC4) and tessellates its elements in world
coordinates (metres, whatever the file's unit). Every element becomes an :class:`Element` whose
mesh is split by surface style, so glass (transparent styles) can be told from frames.
:class:`RayCaster` answers ray and clearance queries against the geometry (Blender's BVH tree,
from the ``mathutils`` module that ships with ``bpy``).
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

#: Classes that are not physical surfaces: never rendered, never obstacles.
NON_PHYSICAL = ("IfcSpace", "IfcOpeningElement", "IfcSite", "IfcAnnotation", "IfcGrid", "IfcVirtualElement")
#: A style at least this transparent is glass: seen through in RGB, absent from depth/semantic.
GLASS_TRANSPARENCY = 0.5


@dataclass(frozen=True)
class Style:
    name: str
    color: tuple[float, float, float]
    transparency: float

    @property
    def is_glass(self) -> bool:
        return self.transparency >= GLASS_TRANSPARENCY


@dataclass
class MeshPart:
    """Triangles of one element that share a surface style."""

    vertices: np.ndarray  # (N, 3) float64, world metres
    triangles: np.ndarray  # (M, 3) int32
    style: Style


@dataclass
class Element:
    """One rendered IFC product."""

    index: int  # 1-based, stable: elements are sorted by (class, GlobalId)
    global_id: str
    ifc_class: str
    name: str
    predefined_type: str
    parts: list[MeshPart] = field(default_factory=list)

    @property
    def triangle_count(self) -> int:
        return sum(len(p.triangles) for p in self.parts)


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _mesh_arrays(geometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    verts = np.asarray(geometry.verts, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(geometry.faces, dtype=np.int64).reshape(-1, 3)
    mat_ids = np.asarray(geometry.material_ids, dtype=np.int64)
    if len(mat_ids) != len(faces):
        mat_ids = np.full(len(faces), -1, dtype=np.int64)
    return verts, faces, mat_ids


def _style(material) -> Style:
    color = tuple(float(c) for c in material.diffuse.components) if material.diffuse else (0.7, 0.7, 0.7)
    name = material.name
    inst = getattr(material, "instance", None)
    if inst is not None and getattr(inst, "Name", None):
        name = inst.Name
    return Style(name=name, color=color, transparency=float(material.transparency or 0.0))


DEFAULT_STYLE = Style("default", (0.7, 0.7, 0.7), 0.0)


class IfcModel:
    """An opened IFC file and its tessellated geometry (computed lazily, once)."""

    def __init__(self, path: str | os.PathLike):
        import ifcopenshell

        self.path = Path(path)
        self.file = ifcopenshell.open(str(self.path))
        self.schema: str = self.file.schema

    @cached_property
    def sha256(self) -> str:
        return sha256_file(self.path)

    def _iterate(self, include: list | None = None, exclude: list | None = None):
        import ifcopenshell.geom

        settings = ifcopenshell.geom.settings()
        settings.set("use-world-coords", True)
        threads = max(1, min(os.cpu_count() or 1, 8))
        kwargs = {}
        if include is not None:
            kwargs["include"] = include
        elif exclude is not None:
            kwargs["exclude"] = exclude
        it = ifcopenshell.geom.iterator(settings, self.file, threads, **kwargs)
        if not it.initialize():
            return
        while True:
            yield it.get()
            if not it.next():
                break

    @cached_property
    def elements(self) -> list[Element]:
        """Every physical element with geometry, sorted by (class, GlobalId), indexed from 1."""
        exclude = [e for cls in NON_PHYSICAL for e in self.file.by_type(cls)]
        raw: list[tuple[str, str, str, str, list[MeshPart]]] = []
        for shape in self._iterate(exclude=exclude):
            entity = self.file.by_id(shape.id)
            if entity.is_a() in NON_PHYSICAL:
                continue
            verts, faces, mat_ids = _mesh_arrays(shape.geometry)
            if len(faces) == 0:
                continue
            styles = [_style(m) for m in shape.geometry.materials]
            parts = []
            for mid in np.unique(mat_ids):
                tris = faces[mat_ids == mid]
                used, inverse = np.unique(tris.ravel(), return_inverse=True)
                style = styles[mid] if 0 <= mid < len(styles) else DEFAULT_STYLE
                parts.append(MeshPart(verts[used], inverse.reshape(-1, 3).astype(np.int32), style))
            raw.append(
                (
                    entity.is_a(),
                    entity.GlobalId,
                    entity.Name or "",
                    str(getattr(entity, "PredefinedType", "") or ""),
                    parts,
                )
            )
        raw.sort(key=lambda r: (r[0], r[1]))
        return [
            Element(i + 1, gid, cls, name, pdt, parts) for i, (cls, gid, name, pdt, parts) in enumerate(raw)
        ]

    def space_meshes(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """IfcSpace step id -> (vertices, triangles) in world coordinates."""
        spaces = self.file.by_type("IfcSpace")
        if not spaces:
            return {}
        out = {}
        for shape in self._iterate(include=spaces):
            verts, faces, _ = _mesh_arrays(shape.geometry)
            out[shape.id] = (verts, faces)
        return out

    def raycaster(self, include_glass: bool = False) -> RayCaster:
        """A ray caster over every element (glass left out unless asked)."""
        verts, tris = [], []
        offset = 0
        for el in self.elements:
            for part in el.parts:
                if part.style.is_glass and not include_glass:
                    continue
                verts.append(part.vertices)
                tris.append(part.triangles + offset)
                offset += len(part.vertices)
        return RayCaster(np.concatenate(verts), np.concatenate(tris))


def load_model(path: str | os.PathLike) -> IfcModel:
    """Open an IFC file; geometry is tessellated on first use."""
    return IfcModel(path)


class RayCaster:
    """Ray and nearest-surface queries against a triangle soup (world coordinates)."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray):
        from .blender import import_bpy

        import_bpy()  # mathutils becomes importable once bpy is loaded
        from mathutils.bvhtree import BVHTree

        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self._tree = BVHTree.FromPolygons(self.vertices.tolist(), self.triangles.tolist(), all_triangles=True)

    def ray_distance(self, origin: np.ndarray, direction: np.ndarray, max_distance: float = 1e4) -> float:
        """Distance along the (normalised) direction to the first hit, ``inf`` if none."""
        d = np.asarray(direction, dtype=float)
        d = d / np.linalg.norm(d)
        hit, _normal, _index, dist = self._tree.ray_cast(tuple(origin), tuple(d), max_distance)
        return float("inf") if hit is None else float(dist)

    def nearest_distance(self, point: np.ndarray, max_distance: float) -> float:
        """Distance to the nearest surface if it is within ``max_distance``, else ``inf``."""
        hit = self._tree.find_nearest(tuple(point), max_distance)
        return float("inf") if hit[0] is None else float(hit[3])

    def is_clear(self, point: np.ndarray, radius: float) -> bool:
        return self._tree.find_nearest(tuple(point), radius)[0] is None

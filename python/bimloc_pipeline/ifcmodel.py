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


@dataclass
class SurfaceMesh:
    """Triangles of many elements in one mesh, each triangle with its element's index."""

    vertices: np.ndarray  # (N, 3) float64, world metres
    triangles: np.ndarray  # (M, 3) int64, indices into vertices
    element: np.ndarray  # (M,) int64: Element.index (1-based; 0: none)


def surface_mesh(elements: list[Element], include_glass: bool = False) -> SurfaceMesh:
    """The surfaces of ``elements`` in one mesh, in element and part order: what the depth and
    semantic images show (glass left out unless asked), so the label mesh of the renders, the
    ray caster and ``mesh.ply`` are the same triangles."""
    verts, tris, owner = [], [], []
    offset = 0
    for el in elements:
        for part in el.parts:
            if part.style.is_glass and not include_glass:
                continue
            verts.append(part.vertices)
            tris.append(part.triangles.astype(np.int64) + offset)
            owner.append(np.full(len(part.triangles), el.index, dtype=np.int64))
            offset += len(part.vertices)
    if not tris:
        return SurfaceMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int64))
    return SurfaceMesh(np.concatenate(verts), np.concatenate(tris), np.concatenate(owner))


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


DEFAULT_STYLE = Style("default", (0.7, 0.7, 0.7), 0.0)


class IfcModelError(ValueError):
    """The file cannot be used; the message names the element (or says what is missing)."""


def describe(entity) -> str:
    """``#123 IfcWall 'Basic Wall:Generic - 200mm' (GlobalId 2O2Fr$t4X7Zf8NOew3FLOH)``."""
    name = getattr(entity, "Name", None)
    gid = getattr(entity, "GlobalId", None)
    text = f"#{entity.id()} {entity.is_a()}"
    text += f" {name!r}" if name else ""
    return text + (f" (GlobalId {gid})" if gid else "")


def _finite(value, default: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return default
    return v if np.isfinite(v) else default


def _iterator_style(material, name: str) -> Style:
    """A style from the iterator's own colour and transparency (its defaults carry NaN there)."""
    d = material.diffuse
    color = tuple(float(c) for c in d.components) if d else DEFAULT_STYLE.color
    return Style(name=name, color=color, transparency=_finite(material.transparency, 0.0))


def _surface_styles(styled_item):
    """The IfcSurfaceStyles of an IfcStyledItem: directly (IFC4) or through an
    IfcPresentationStyleAssignment (IFC2X3)."""
    for s in styled_item.Styles or ():
        if s.is_a("IfcSurfaceStyle"):
            yield s
        elif s.is_a("IfcPresentationStyleAssignment"):
            yield from (t for t in s.Styles or () if t.is_a("IfcSurfaceStyle"))


def _rgb(colour) -> tuple[float, float, float] | None:
    if colour is None or not colour.is_a("IfcColourRgb"):
        return None
    return (float(colour.Red), float(colour.Green), float(colour.Blue))


def style_from_entity(surface_style) -> Style:
    """A :class:`Style` read from an IfcSurfaceStyle entity: the surface colour of its
    IfcSurfaceStyleShading / IfcSurfaceStyleRendering (the rendering's diffuse colour, or
    its factor on the surface colour, wins) and its transparency."""
    color, transparency = None, 0.0
    for el in surface_style.Styles or ():
        if not el.is_a("IfcSurfaceStyleShading"):  # IfcSurfaceStyleRendering is a subtype
            continue
        surface = _rgb(el.SurfaceColour)
        color = surface or color
        transparency = _finite(getattr(el, "Transparency", None), transparency)
        diffuse = getattr(el, "DiffuseColour", None)  # IfcColourRgb, or a factor on the surface colour
        if diffuse is not None and diffuse.is_a("IfcColourRgb"):
            color = _rgb(diffuse)
        elif diffuse is not None and surface is not None:
            color = tuple(min(1.0, c * float(diffuse.wrappedValue)) for c in surface)
    name = surface_style.Name or f"IfcSurfaceStyle-{surface_style.id()}"
    return Style(name=name, color=color or DEFAULT_STYLE.color, transparency=transparency)


def check_mesh(entity, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Raise :class:`IfcModelError`, naming the element, for a mesh that cannot be rendered."""
    if not np.isfinite(vertices).all():
        raise IfcModelError(f"{describe(entity)}: its tessellation has non-finite vertex coordinates")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise IfcModelError(f"{describe(entity)}: its tessellation has faces that index missing vertices")


class StyleResolver:
    """The surface style of each material of the geometry iterator, read from the file's entities.

    The iterator's material says which IfcSurfaceStyle it came from by ``instance_id()``; a
    material the iterator made up (named after the element's class, or ``DefaultMaterial``,
    for items without a style) has id 0. Its ``instance`` attribute is never read: for those
    made-up materials it is a null pointer, and reading it crashes the interpreter
    (ifcopenshell 0.9: the unstyled railings, coverings and party wall of Revit's IFC2X3 Duplex).

    Where the iterator has no style, the element's own entities give one: the style of its
    associated material (IfcMaterial -> IfcMaterialDefinitionRepresentation -> IfcStyledItem;
    for a layer, profile or constituent set, its first material that has one; inherited from the
    element's type), else a style on its body representation's items (through mapped items and
    boolean operands), else the iterator's default colour for the class.
    """

    def __init__(self, file):
        self.file = file
        self._by_element: dict[int, Style | None] = {}

    def style(self, material, element) -> Style:
        iid = int(material.instance_id())
        if iid:
            entity = self.file.by_id(iid)
            return _iterator_style(material, getattr(entity, "Name", None) or material.name)
        eid = element.id()
        if eid not in self._by_element:
            self._by_element[eid] = self._element_style(element)
        return self._by_element[eid] or _iterator_style(material, material.name)

    def _element_style(self, element) -> Style | None:
        for material in _materials(element):
            for mdr in getattr(material, "HasRepresentation", None) or ():
                for rep in mdr.Representations or ():
                    for item in rep.Items or ():
                        if item.is_a("IfcStyledItem"):
                            for s in _surface_styles(item):
                                return style_from_entity(s)
        for item in _body_items(element):
            for styled in getattr(item, "StyledByItem", None) or ():
                for s in _surface_styles(styled):
                    return style_from_entity(s)
        return None


#: Material sets and the attribute (and member attribute) that lists their materials.
_MATERIAL_SETS = {
    "IfcMaterialLayerSet": ("MaterialLayers", "Material"),
    "IfcMaterialProfileSet": ("MaterialProfiles", "Material"),
    "IfcMaterialConstituentSet": ("MaterialConstituents", "Material"),
    "IfcMaterialList": ("Materials", None),
}


def _materials(element) -> list:
    """The IfcMaterials associated with an element (or its type), in set order."""
    import ifcopenshell.util.element as eu

    m = eu.get_material(element, should_skip_usage=True)
    if m is None:
        return []
    if m.is_a("IfcMaterial"):
        return [m]
    for cls, (attr, member) in _MATERIAL_SETS.items():
        if m.is_a(cls):
            parts = getattr(m, attr) or ()
            return [x for x in (getattr(p, member) if member else p for p in parts) if x is not None]
    return []


def _body_items(element):
    """Representation items of the element's body, through mapped items and boolean operands."""
    rep = getattr(element, "Representation", None)
    reps = [r for r in (rep.Representations if rep else ()) if r.RepresentationIdentifier in ("Body", None)]
    queue = [i for r in reps for i in r.Items or ()]
    seen = set()
    while queue:
        item = queue.pop(0)
        if item.id() in seen:
            continue
        seen.add(item.id())
        yield item
        if item.is_a("IfcMappedItem"):
            queue.extend(item.MappingSource.MappedRepresentation.Items or ())
        elif item.is_a("IfcBooleanResult"):
            queue.extend(o for o in (item.FirstOperand, item.SecondOperand) if hasattr(o, "is_a"))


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
        resolver = StyleResolver(self.file)
        raw: list[tuple[str, str, str, str, list[MeshPart]]] = []
        seen: set[int] = set()
        for shape in self._iterate(exclude=exclude):
            entity = self.file.by_id(shape.id)
            if entity.is_a() in NON_PHYSICAL:
                continue
            verts, faces, mat_ids = _mesh_arrays(shape.geometry)
            if len(faces) == 0:
                continue
            check_mesh(entity, verts, faces)
            styles = [resolver.style(m, entity) for m in shape.geometry.materials]
            parts = []
            for mid in np.unique(mat_ids):
                tris = faces[mat_ids == mid]
                used, inverse = np.unique(tris.ravel(), return_inverse=True)
                style = styles[mid] if 0 <= mid < len(styles) else DEFAULT_STYLE
                parts.append(MeshPart(verts[used], inverse.reshape(-1, 3).astype(np.int32), style))
            seen.add(shape.id)
            raw.append(
                (
                    entity.is_a(),
                    entity.GlobalId,
                    entity.Name or "",
                    str(getattr(entity, "PredefinedType", "") or ""),
                    parts,
                )
            )
        if not raw:
            raise IfcModelError(f"{self.path.name}: no physical element has geometry to render")
        missed = [
            e
            for e in self.file.by_type("IfcProduct")
            if e.Representation is not None and e.id() not in seen and e.is_a() not in NON_PHYSICAL
        ]
        if missed:
            log.warning(
                "%d elements with a representation have no renderable geometry (left out): %s%s",
                len(missed),
                ", ".join(describe(e) for e in missed[:5]),
                ", ..." if len(missed) > 5 else "",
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

    def surface_mesh(self, include_glass: bool = False) -> SurfaceMesh:
        """Every element's surfaces in one mesh (:func:`surface_mesh`): glass left out unless
        asked, as the depth images leave it out."""
        return surface_mesh(self.elements, include_glass)

    def raycaster(self, include_glass: bool = False) -> RayCaster:
        """A ray caster over every element (glass left out unless asked)."""
        mesh = self.surface_mesh(include_glass)
        return RayCaster(mesh.vertices, mesh.triangles)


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
        return self.first_hit(origin, direction, max_distance)[0]

    def first_hit(
        self, origin: np.ndarray, direction: np.ndarray, max_distance: float = 1e4
    ) -> tuple[float, int | None]:
        """Distance along the (normalised) direction to the first hit and the index of the
        triangle hit (in ``triangles``' order); ``(inf, None)`` if none."""
        d = np.asarray(direction, dtype=float)
        d = d / np.linalg.norm(d)
        hit, _normal, index, dist = self._tree.ray_cast(tuple(origin), tuple(d), max_distance)
        return (float("inf"), None) if hit is None else (float(dist), int(index))

    def nearest_distance(self, point: np.ndarray, max_distance: float) -> float:
        """Distance to the nearest surface if it is within ``max_distance``, else ``inf``."""
        hit = self._tree.find_nearest(tuple(point), max_distance)
        return float("inf") if hit[0] is None else float(hit[3])

    def is_clear(self, point: np.ndarray, radius: float) -> bool:
        return self._tree.find_nearest(tuple(point), radius)[0] is None

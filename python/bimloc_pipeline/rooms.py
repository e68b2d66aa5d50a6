"""Stage 1, ``rooms``: storeys and IfcSpace rooms of an IFC building -> ``spaces.json``.

A room's footprint is the union of its space mesh's triangles projected onto the plan. That is
robust to inside-out or open meshes (no orientation or closedness is assumed) and works for
B-rep, extruded and surface-model spaces alike. Spaces too small or too low to stand in are
filtered out (shafts, niches, crawl spaces) and reported with the reason.
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon
from shapely.ops import unary_union

from .ifcmodel import IfcModel, IfcModelError, load_model
from .presets import RoomFilter

log = logging.getLogger(__name__)

CORRIDOR_NAMES = re.compile(r"flur|corridor|hall|gang|diele|korridor|treppe|stair|eingang|entrance", re.I)


@dataclass
class Room:
    number: str
    name: str
    storey: str
    elevation: float
    z_min: float
    z_max: float
    footprint: Polygon
    global_id: str
    kind: str  # "room" or "corridor"

    @property
    def area(self) -> float:
        return float(self.footprint.area)

    def as_json(self) -> dict:
        ring = np.asarray(self.footprint.exterior.coords)[:-1]
        return {
            "number": self.number,
            "name": self.name,
            "storey": self.storey,
            "elevation": round(self.elevation, 6),
            "z_min": round(self.z_min, 6),
            "z_max": round(self.z_max, 6),
            "footprint": [[round(float(x), 6), round(float(y), 6)] for x, y in ring],
            "global_id": self.global_id,
            "kind": self.kind,
            "area": round(self.area, 4),
        }

    @staticmethod
    def from_json(d: dict) -> Room:
        return Room(
            number=d["number"],
            name=d.get("name", ""),
            storey=d.get("storey", ""),
            elevation=float(d.get("elevation", 0.0)),
            z_min=float(d["z_min"]),
            z_max=float(d["z_max"]),
            footprint=Polygon(d["footprint"]),
            global_id=d.get("global_id", ""),
            kind=d.get("kind", "room"),
        )


@dataclass
class Storey:
    name: str
    elevation: float
    global_id: str


@dataclass
class RoomsResult:
    storeys: list[Storey]
    rooms: list[Room]
    rejected: list[tuple[str, str]]  # (space number/name, reason)


def footprint_from_triangles(vertices: np.ndarray, triangles: np.ndarray, tolerance: float = 1e-3) -> Polygon:
    """Plan footprint of a mesh: the union of its triangles projected to XY.

    Vertical triangles (zero plan area) vanish; slivers left between triangles by rounding are
    closed by a ``tolerance`` buffer in and out. The result is the largest polygon of the union,
    without holes, oriented counter-clockwise.
    """
    tri = np.asarray(vertices)[np.asarray(triangles)][:, :, :2]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    tri = tri[np.abs(area2) > 1e-10]
    if len(tri) == 0:
        return Polygon()
    polys = shapely.polygons(np.concatenate([tri, tri[:, :1]], axis=1))
    merged = unary_union(polys).buffer(tolerance, join_style="mitre").buffer(-tolerance, join_style="mitre")
    if isinstance(merged, MultiPolygon):
        merged = max(merged.geoms, key=lambda g: g.area)
    if merged.is_empty:
        return Polygon()
    poly = Polygon(merged.exterior).simplify(tolerance / 2, preserve_topology=True)
    return shapely.geometry.polygon.orient(poly, 1.0)


def _unit_scale(model: IfcModel) -> float:
    import ifcopenshell.util.unit

    return float(ifcopenshell.util.unit.calculate_unit_scale(model.file))


def _storey_of(entity):
    """The IfcBuildingStorey above an element, through aggregation or containment."""
    import ifcopenshell.util.element as eu

    seen = 0
    current = entity
    while current is not None and seen < 16:
        if current.is_a("IfcBuildingStorey"):
            return current
        parent = eu.get_aggregate(current) or eu.get_container(current)
        current = parent
        seen += 1
    return None


def list_storeys(model: IfcModel) -> list[Storey]:
    scale = _unit_scale(model)
    storeys = []
    for st in model.file.by_type("IfcBuildingStorey"):
        elev = st.Elevation
        if elev is None:
            import ifcopenshell.util.placement

            elev = ifcopenshell.util.placement.get_local_placement(st.ObjectPlacement)[2, 3]
            storeys.append(Storey(st.Name or st.GlobalId, float(elev), st.GlobalId))
        else:
            storeys.append(Storey(st.Name or st.GlobalId, float(elev) * scale, st.GlobalId))
    return sorted(storeys, key=lambda s: s.elevation)


def classify_room(name: str, footprint: Polygon) -> str:
    """``corridor`` for hallways and halls (by name, or by a long thin outline), else ``room``."""
    if CORRIDOR_NAMES.search(name or ""):
        return "corridor"
    rect = footprint.minimum_rotated_rectangle
    xy = np.asarray(rect.exterior.coords)[:4]
    sides = sorted(np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)[:2])
    return "corridor" if sides[0] > 0 and sides[1] / sides[0] >= 4.0 else "room"


def find_rooms(model: IfcModel, room_filter: RoomFilter = RoomFilter()) -> RoomsResult:
    """Stage entry: the building's storeys and its rooms (IfcSpaces one can stand in).

    Raises :class:`~.ifcmodel.IfcModelError` when the file has no IfcSpace, or none that is a
    room: cameras are placed in rooms, so the pipeline cannot use such a file."""
    if not model.file.by_type("IfcSpace"):
        raise IfcModelError(
            f"{model.path.name} ({model.schema}) has no IfcSpace: the pipeline places its cameras in "
            "rooms, so the model must carry its rooms or spaces (export it with them)"
        )
    storeys = list_storeys(model)
    storey_by_id = {s.global_id: s for s in storeys}
    meshes = model.space_meshes()
    rooms: list[Room] = []
    rejected: list[tuple[str, str]] = []
    for space in model.file.by_type("IfcSpace"):
        number = space.Name or space.GlobalId
        name = getattr(space, "LongName", None) or space.Name or ""
        label = f"{number} {name}".strip()
        if space.id() not in meshes:
            rejected.append((label, "no geometry"))
            continue
        verts, tris = meshes[space.id()]
        footprint = footprint_from_triangles(verts, tris)
        if footprint.is_empty:
            rejected.append((label, "empty footprint"))
            continue
        st = _storey_of(space)
        storey = storey_by_id.get(st.GlobalId) if st is not None else None
        z_min, z_max = float(verts[:, 2].min()), float(verts[:, 2].max())
        if footprint.area < room_filter.min_area:
            rejected.append((label, f"area {footprint.area:.2f} m² < {room_filter.min_area}"))
            continue
        if z_max - z_min < room_filter.min_height:
            rejected.append((label, f"height {z_max - z_min:.2f} m < {room_filter.min_height}"))
            continue
        rooms.append(
            Room(
                number=str(number),
                name=str(name),
                storey=storey.name if storey else "",
                elevation=storey.elevation if storey else z_min,
                z_min=z_min,
                z_max=z_max,
                footprint=footprint,
                global_id=space.GlobalId,
                kind=classify_room(str(name), footprint),
            )
        )
    rooms.sort(key=lambda r: (r.elevation, r.number))
    for label, reason in rejected:
        log.info("not a room: %s (%s)", label, reason)
    if not rooms:
        why = "; ".join(f"{label}: {reason}" for label, reason in rejected)
        raise IfcModelError(f"{model.path.name}: none of its {len(rejected)} IfcSpaces is a room ({why})")
    return RoomsResult(storeys, rooms, rejected)


def write_spaces_json(rooms: list[Room], path: str | Path) -> None:
    Path(path).write_text(json.dumps({"spaces": [r.as_json() for r in rooms]}, indent=1, ensure_ascii=False))


def read_spaces_json(path: str | Path) -> list[Room]:
    return [Room.from_json(d) for d in json.loads(Path(path).read_text())["spaces"]]


def run(model_path: str | Path, out_dir: str | Path, room_filter: RoomFilter = RoomFilter()) -> RoomsResult:
    """CLI entry: write ``<out>/spaces.json``."""
    model = load_model(model_path)
    result = find_rooms(model, room_filter)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_spaces_json(result.rooms, out / "spaces.json")
    return result

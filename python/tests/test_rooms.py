"""Room footprints: the union of projected triangles, robust to bad meshes."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import box

from bimloc_pipeline.rooms import classify_room, footprint_from_triangles


def box_mesh(x0, y0, x1, y1, z0=0.0, z1=2.5):
    v = np.array([[x, y, z] for z in (z0, z1) for y in (y0, y1) for x in (x0, x1)], dtype=float)
    faces = [
        (0, 1, 3), (0, 3, 2),  # bottom
        (4, 6, 7), (4, 7, 5),  # top
        (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6),  # sides: zero plan area
        (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3),
    ]  # fmt: skip
    return v, np.array(faces)


def test_box_footprint_is_its_rectangle_counter_clockwise():
    v, f = box_mesh(1, 2, 5, 4.5)
    fp = footprint_from_triangles(v, f)
    assert fp.is_valid and fp.area == pytest.approx(10.0)
    assert fp.symmetric_difference(box(1, 2, 5, 4.5)).area < 1e-6
    assert fp.exterior.is_ccw


def test_inside_out_and_fragmented_meshes_give_the_same_footprint():
    v, f = box_mesh(0, 0, 4, 3)
    flipped = f[:, ::-1]  # inside-out: every triangle reversed
    fp = footprint_from_triangles(v, flipped)
    assert fp.area == pytest.approx(12.0)
    # an L-shaped room made of two boxes whose triangles overlap and leave sub-mm slivers
    v2, f2 = box_mesh(0, 0, 4, 2)
    v3, f3 = box_mesh(0, 1.9995, 2, 5)
    verts = np.concatenate([v2, v3])
    tris = np.concatenate([f2, f3 + len(v2)])
    fp = footprint_from_triangles(verts, tris)
    assert fp.is_valid and fp.geom_type == "Polygon" and len(fp.interiors) == 0
    assert fp.area == pytest.approx(8.0 + 6.0, abs=0.01)


def test_degenerate_mesh_has_an_empty_footprint():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=float)
    assert footprint_from_triangles(v, np.array([[0, 1, 2]])).is_empty


def test_corridors_by_name_or_shape():
    assert classify_room("Flur EG West", box(0, 0, 3, 3)) == "corridor"
    assert classify_room("Buero", box(0, 0, 17.7, 2.0)) == "corridor"
    assert classify_room("Buero", box(0, 0, 4, 3)) == "room"

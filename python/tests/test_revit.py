"""A Revit export (IFC2X3): buildingSMART's Duplex Apartment (``tests/data/revit/README.md``).

Reading the style of an element without one through ifcopenshell 0.9's geometry iterator
(``material.instance``) crashed the interpreter on this file, so the extraction runs in a
subprocess: a crash fails the test instead of killing pytest.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import bimloc_pipeline
from bimloc_pipeline.ifcmodel import IfcModelError, check_mesh, load_model

DUPLEX = Path(__file__).parent / "data" / "revit" / "Duplex_A_20110907.ifc"

EXTRACT = """
import json, sys
from bimloc_pipeline.ifcmodel import load_model
from bimloc_pipeline.rooms import find_rooms

model = load_model(sys.argv[1])
rooms = find_rooms(model)
els = model.elements
print(json.dumps({
    "schema": model.schema,
    "elements": len(els),
    "classes": sorted({e.ifc_class for e in els}),
    "styles": {
        f"{e.ifc_class}:{e.name}": [[p.style.name, p.style.color, p.style.transparency] for p in e.parts]
        for e in els
    },
    "rooms": [[r.number, r.name, r.storey, r.area, r.z_min, r.z_max] for r in rooms.rooms],
    "rejected": rooms.rejected,
    "storeys": [s.name for s in rooms.storeys],
}))
"""


def run_isolated(script: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``script`` in a fresh interpreter that imports this checkout's ``bimloc_pipeline``."""
    root = Path(bimloc_pipeline.__file__).parents[1]
    return subprocess.run(
        [sys.executable, "-X", "faulthandler", "-c", script, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=root,
        env=dict(os.environ, PYTHONPATH=str(root)),
    )


@pytest.fixture(scope="module")
def duplex() -> dict:
    proc = run_isolated(EXTRACT, str(DUPLEX))
    assert proc.returncode == 0, f"extraction exited {proc.returncode}:\n{proc.stderr[-3000:]}"
    return json.loads(proc.stdout)


def test_the_sample_is_a_revit_ifc2x3_export():
    head = DUPLEX.read_bytes()[:400].decode()
    assert "FILE_SCHEMA(('IFC2X3'))" in head and "'Autodesk Revit Architecture 2011" in head


def test_revit_duplex_rooms_and_elements_without_a_crash(duplex):
    assert duplex["schema"] == "IFC2X3"
    assert duplex["storeys"] == ["T/FDN", "Level 1", "Level 2", "Roof"]
    # 21 IfcSpaces: two utility cupboards of 1.4 m² are not rooms
    assert len(duplex["rooms"]) == 19
    assert sorted(label for label, _ in duplex["rejected"]) == ["A205 Utility", "B205 Utility"]
    rooms = {r[0]: r for r in duplex["rooms"]}
    assert rooms["A102"][1:3] == ["Living Room", "Level 1"] and rooms["A102"][3] == pytest.approx(
        27.7, abs=0.1
    )
    assert rooms["B202"][2] == "Level 2" and rooms["B202"][4] == pytest.approx(3.119, abs=0.01)
    assert 200 <= duplex["elements"] <= 230
    assert {"IfcWallStandardCase", "IfcSlab", "IfcDoor", "IfcWindow", "IfcCovering"} <= set(duplex["classes"])


def test_styles_come_from_the_ifc_entities(duplex):
    styles = duplex["styles"]
    # styled items (IfcPresentationStyleAssignment in IFC2X3): the wall type's own style
    wall = styles["IfcWallStandardCase:Basic Wall:Interior - Partition (92mm Stud):190140"]
    assert [s[0] for s in wall] == ["Default Wall"]
    # no styled item: the iterator's material is a made-up default (its instance is null); the
    # style is the first layer's IfcMaterial surface style (IfcMaterialDefinitionRepresentation)
    (party,) = styles["IfcWall:Basic Wall:Party Wall - CMU Residential Unit Dimising Wall:143239"]
    assert party[0] == "Plasterboard" and party[1] == pytest.approx([249 / 255] * 3, abs=1e-6)
    # glass keeps its transparency; the iterator's NaN transparency of defaults never leaks
    window_parts = [s for k, v in styles.items() if k.startswith("IfcWindow:") for s in v]
    assert any(s[0] == "Glass" and s[2] == pytest.approx(0.9) for s in window_parts)
    assert all(np.isfinite(s[2]) for v in styles.values() for s in v)


def test_a_file_without_spaces_is_refused_by_name(tmp_path):
    import ifcopenshell

    f = ifcopenshell.open(str(DUPLEX))
    for space in f.by_type("IfcSpace"):
        f.remove(space)
    path = tmp_path / "duplex-no-spaces.ifc"
    f.write(str(path))
    proc = run_isolated(
        "import sys; from bimloc_pipeline.cli import main; sys.exit(main(sys.argv[1:]))",
        "rooms",
        str(path),
        "--out",
        str(tmp_path / "out"),
    )
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "duplex-no-spaces.ifc (IFC2X3) has no IfcSpace" in proc.stderr


def test_a_mesh_that_cannot_be_used_names_its_element():
    model = load_model(DUPLEX)
    wall = model.file.by_type("IfcWall")[0]
    verts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, np.nan], [0.0, 1.0, 0.0]])
    with pytest.raises(IfcModelError, match=rf"#{wall.id()} IfcWall 'Basic Wall:.*\(GlobalId .*non-finite"):
        check_mesh(wall, verts, np.array([[0, 1, 2]]))
    with pytest.raises(IfcModelError, match="index missing vertices"):
        check_mesh(wall, np.zeros((3, 3)), np.array([[0, 1, 3]]))

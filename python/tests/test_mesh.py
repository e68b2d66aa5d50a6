"""``mesh.ply``: the writer's byte layout, the reader, the dataset stage, the stand-alone
``mesh`` command, and the validator's ray-cast check against the depth maps."""

from __future__ import annotations

import json
import shutil
import struct
import tarfile

import numpy as np
import pytest

from bimloc_pipeline.cli import main
from bimloc_pipeline.dataset import DatasetError, validate
from bimloc_pipeline.ifcmodel import SurfaceMesh, sha256_file
from bimloc_pipeline.mesh import MeshFormatError, read_ply, write_ply


def small_mesh() -> SurfaceMesh:
    vertices = np.array([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [0.0, 2.25, 0.0], [1e6 + 0.125, -3.0, 7.0]])
    return SurfaceMesh(vertices, np.array([[0, 1, 2], [1, 3, 2]]), np.array([17, 0]))


def test_round_trip_with_the_documented_byte_layout(tmp_path):
    path = tmp_path / "mesh.ply"
    write_ply(path, small_mesh(), comments=["a test"])
    data = path.read_bytes()
    header = (
        b"ply\nformat binary_little_endian 1.0\ncomment a test\nelement vertex 4\n"
        b"property double x\nproperty double y\nproperty double z\nelement face 2\n"
        b"property list uchar uint vertex_indices\nproperty uint element\nend_header\n"
    )
    assert data.startswith(header)
    body = data[len(header) :]
    assert len(body) == 4 * 24 + 2 * 17
    assert struct.unpack_from("<3d", body, 3 * 24) == (1e6 + 0.125, -3.0, 7.0)
    assert struct.unpack_from("<B3II", body, 4 * 24 + 17) == (3, 1, 3, 2, 0)
    assert struct.unpack_from("<B3II", body, 4 * 24) == (3, 0, 1, 2, 17)
    back = read_ply(path)
    m = small_mesh()
    assert np.array_equal(back.vertices, m.vertices)  # doubles: exact
    assert np.array_equal(back.triangles, m.triangles) and np.array_equal(back.element, m.element)


def test_the_reader_refuses_other_layouts(tmp_path):
    path = tmp_path / "mesh.ply"
    write_ply(path, small_mesh())
    data = path.read_bytes()
    (tmp_path / "ascii.ply").write_bytes(data.replace(b"binary_little_endian", b"ascii"))
    (tmp_path / "float.ply").write_bytes(data.replace(b"double x", b"float x"))
    (tmp_path / "short.ply").write_bytes(data[:-1])
    for name, why in (("ascii", "layout"), ("float", "layout"), ("short", "body is")):
        with pytest.raises(MeshFormatError, match=why):
            read_ply(tmp_path / f"{name}.ply")
    with pytest.raises(ValueError, match="missing vertex"):
        write_ply(path, SurfaceMesh(np.zeros((2, 3)), np.array([[0, 1, 2]]), np.array([1])))


def test_the_dataset_stage_writes_the_mesh_the_depth_maps_show(fzk_tiny, fzk_model):
    out, summary = fzk_tiny
    manifest = json.loads((out / "manifest.json").read_text())
    entry = manifest["mesh"]
    assert entry["file"] == "mesh.ply" and entry["sha256"] == sha256_file(out / "mesh.ply")
    mesh = read_ply(out / "mesh.ply")
    want = fzk_model.surface_mesh()
    assert entry["triangles"] == len(mesh.triangles) == len(want.triangles)
    assert np.array_equal(mesh.vertices, want.vertices) and np.array_equal(mesh.element, want.element)
    glass = sum(len(p.triangles) for e in fzk_model.elements for p in e.parts if p.style.is_glass)
    everything = sum(e.triangle_count for e in fzk_model.elements)
    assert glass > 0 and len(mesh.triangles) == everything - glass
    labels = json.loads((out / "semantic" / "labels.json").read_text())["elements"]
    assert set(np.unique(mesh.element).tolist()) <= {int(k) for k in labels}
    checked = summary["validation"]["keyframes"]["mesh"]
    assert checked["frames"] == 12 and checked["pixels_compared"] > 2000
    # Depth is in whole millimetres: ray casts agree to its rounding.
    assert checked["median_error_m"] < 0.001 and checked["p95_error_m"] < 0.002
    assert checked["agreement"] > 0.99 and checked["element_agreement"] > 0.9
    assert checked["missed"] == 0 and checked["unexpected_hits"] == 0
    with tarfile.open(out.with_suffix(".tar")) as tar:
        assert "fzk-tiny/mesh.ply" in tar.getnames()
    assert "mesh" not in json.loads((out / "queries" / "manifest.json").read_text())


@pytest.fixture()
def without_mesh(fzk_tiny, tmp_path):
    out, _ = fzk_tiny
    dst = tmp_path / "set"
    shutil.copytree(out, dst, ignore=shutil.ignore_patterns("queries", "mesh.ply"))
    manifest = json.loads((dst / "manifest.json").read_text())
    del manifest["mesh"]
    (dst / "manifest.json").write_text(json.dumps(manifest, indent=1))
    assert validate(dst).mesh is None  # an older dataset stays valid
    return dst


def test_the_mesh_command_adds_it_to_an_existing_dataset(without_mesh, fzk_path, fzk_tiny, capsys):
    before = json.loads((without_mesh / "manifest.json").read_text())
    assert main(["mesh", str(fzk_path), "--out", str(without_mesh)]) == 0
    summary = json.loads(capsys.readouterr().out)
    after = json.loads((without_mesh / "manifest.json").read_text())
    assert list(after) == [*list(before)[:-1], "mesh", "source"]
    assert {k: v for k, v in after.items() if k != "mesh"} == before
    assert after["mesh"] == summary["mesh"]
    out, _ = fzk_tiny
    assert (without_mesh / "mesh.ply").read_bytes() == (out / "mesh.ply").read_bytes()
    assert summary["validation"]["mesh"]["median_error_m"] < 0.001


def test_the_mesh_command_refuses_a_dataset_of_another_file(without_mesh, fzk_path, capsys):
    manifest = json.loads((without_mesh / "manifest.json").read_text())
    manifest["source"]["bim_sha256"] = "0" * 64
    (without_mesh / "manifest.json").write_text(json.dumps(manifest))
    assert main(["mesh", str(fzk_path), "--out", str(without_mesh)]) == 1
    assert "rendered from another file" in capsys.readouterr().err
    assert not (without_mesh / "mesh.ply").exists()


def test_a_mesh_that_disagrees_with_the_depth_maps_is_refused(fzk_tiny, tmp_path):
    out, _ = fzk_tiny
    dst = tmp_path / "set"
    shutil.copytree(out, dst, ignore=shutil.ignore_patterns("queries"))
    mesh = read_ply(dst / "mesh.ply")
    shifted = SurfaceMesh(mesh.vertices + 0.1, mesh.triangles, mesh.element)  # 10 cm off on each axis
    write_ply(dst / "mesh.ply", shifted)
    with pytest.raises(DatasetError, match="sha256"):
        validate(dst)
    manifest = json.loads((dst / "manifest.json").read_text())
    manifest["mesh"]["sha256"] = sha256_file(dst / "mesh.ply")
    (dst / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="disagrees with the depth maps"):
        validate(dst)
    (dst / "mesh.ply").unlink()
    with pytest.raises(DatasetError, match="missing"):
        validate(dst)

"""End to end on AC20-FZK-Haus with the ``tiny`` preset: rooms, a valid dataset, and depth that
agrees with the model's geometry and between keyframes."""

from __future__ import annotations

import json
import tarfile

import numpy as np
import pytest
from PIL import Image
from shapely.geometry import Point

from bimloc_pipeline.dataset import interpolate_depth, load_depth, overlapping_pairs, validate
from bimloc_pipeline.presets import get_preset
from bimloc_pipeline.viewpoints import read_poses_csv

FZK_SHA256 = "70cc8ff245fc0894201d96496c031005a5cbd7a96b22d8a1b87c5a883fb77994"
FZK_AREAS = {
    "Flur": 11.53,
    "Buero": 12.98,
    "Bad": 12.50,
    "Küche": 16.31,
    "Schlafzimmer": 22.07,
    "Wohnen": 25.99,
    "Galerie": 107.16,
}


def test_seven_rooms_with_their_footprints(fzk_tiny):
    out, summary = fzk_tiny
    assert summary["rooms"] == 7 and summary["storeys"] == 2
    spaces = json.loads((out / "spaces.json").read_text())["spaces"]
    areas = {s["name"]: s["area"] for s in spaces}
    assert areas == pytest.approx(FZK_AREAS, abs=0.01)
    storeys = {s["name"]: (s["storey"], s["elevation"]) for s in spaces}
    assert storeys["Galerie"] == ("Dachgeschoss", 2.7) and storeys["Flur"] == ("Erdgeschoss", 0.0)
    for s in spaces:
        assert s["z_max"] - s["z_min"] > 2.0
        assert len(s["footprint"]) >= 3 and s["footprint"][0] != s["footprint"][-1]


def test_dataset_validates_with_its_manifest(fzk_tiny):
    out, _ = fzk_tiny
    report = validate(out)
    assert report.role == "keyframes" and report.frames == 12
    assert report.depth_agreement is not None and report.depth_agreement > 0.9
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["format"] == "bimloc-keyframes" and manifest["version"] == 1
    f = pytest.approx(55.425626)
    assert manifest["camera"] == {
        "model": "pinhole",
        "width": 64,
        "height": 48,
        "fx": f,
        "fy": f,
        "cx": 31.5,
        "cy": 23.5,
    }
    assert manifest["depth"] == {"encoding": "png16", "scale": 0.001, "kind": "z"}
    assert manifest["source"]["bim_sha256"] == FZK_SHA256
    assert manifest["source"]["preset"] == "tiny" and manifest["source"]["seed"] == 0
    assert manifest["source"]["renderer"].startswith("blender-5.0.1 cycles")
    q = validate(out / "queries")
    assert q.role == "queries" and q.frames == 2
    assert json.loads((out / "queries" / "manifest.json").read_text())["role"] == "queries"


def test_files_have_the_format_encodings(fzk_tiny):
    out, _ = fzk_tiny
    rows = read_poses_csv(out / "poses.csv")
    labels = json.loads((out / "semantic" / "labels.json").read_text())
    class_of = {int(k): v for k, v in labels["classes"].items()}
    assert {"IfcWallStandardCase", "IfcSlab", "IfcDoor", "IfcWindow"} <= set(class_of.values())
    for r in rows:
        depth = Image.open(out / "depth" / f"{r.name}.png")
        assert depth.mode == "I;16" and depth.size == (64, 48)
        sem = np.asarray(Image.open(out / "semantic" / f"{r.name}.png"))
        assert sem.shape == (48, 64, 3) and sem.dtype == np.uint8
        d = np.asarray(depth)
        cls, el = sem[..., 0].astype(int), sem[..., 1].astype(int) * 256 + sem[..., 2]
        assert np.array_equal(d > 0, cls > 0)  # depth exactly where something is labelled
        for c, e in set(zip(cls[cls > 0].tolist(), el[cls > 0].tolist(), strict=True)):
            assert labels["elements"][str(e)]["ifc_class"] == class_of[c]
        assert (d > 0).mean() > 0.5
        assert np.asarray(Image.open(out / "rgb" / f"{r.name}.png").convert("L")).std() > 5  # not blank


def _ray_depths(model, pose, intr, u, v):
    rc = model.raycaster()
    rays = intr.backproject(u, v, np.ones(len(u)))
    out = []
    for ray in rays:
        t = rc.ray_distance(pose.t, pose.R @ ray, 100.0)
        out.append(t / np.linalg.norm(ray))  # planar depth of the hit (ray has z = 1)
    return np.array(out)


def test_depth_back_projects_onto_the_model_surfaces(fzk_tiny, fzk_model):
    out, _ = fzk_tiny
    intr = get_preset("tiny").camera.intrinsics()
    errors = []
    for r in read_poses_csv(out / "poses.csv"):
        depth = load_depth(out / "depth" / f"{r.name}.png")
        v, u = np.nonzero(depth > 0)
        pick = slice(None, None, 5)
        u, v = u[pick], v[pick]
        errors.append(_ray_depths(fzk_model, r.pose, intr, u, v) - depth[v, u])
    err = np.abs(np.concatenate(errors))
    assert len(err) > 1000
    assert np.median(err) < 0.001
    assert (err < 0.01).mean() > 0.99  # silhouette pixels may graze an edge


def test_a_point_seen_in_two_keyframes_is_consistent(fzk_tiny, fzk_model):
    """Back-project a pixel of keyframe A, project it into B: where the model says B sees the
    point, B's label there is A's, and B's depth there is the point's depth in B (1 cm)."""
    out, _ = fzk_tiny
    intr = get_preset("tiny").camera.intrinsics()
    rc = fzk_model.raycaster()
    rows = read_poses_csv(out / "poses.csv")
    pairs = overlapping_pairs([{"name": r.name, **r.extra} for r in rows])
    assert len(pairs) >= 10
    rng = np.random.default_rng(0)
    compared = depth_ok = label_ok = 0
    for a, b in pairs:
        ra, rb = rows[a], rows[b]
        da, db = load_depth(out / "depth" / f"{ra.name}.png"), load_depth(out / "depth" / f"{rb.name}.png")
        la = np.asarray(Image.open(out / "semantic" / f"{ra.name}.png")).astype(int)
        lb = np.asarray(Image.open(out / "semantic" / f"{rb.name}.png")).astype(int)
        v, u = np.nonzero(da > 0)
        pick = rng.choice(len(u), size=min(150, len(u)), replace=False)
        u, v = u[pick], v[pick]
        world = ra.pose.apply(intr.backproject(u, v, da[v, u]))
        in_b = rb.pose.inverse().apply(world)
        uv = intr.project(in_b)
        u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        ok = (in_b[:, 2] > 0.1) & (u0 >= 0) & (v0 >= 0) & (u0 + 1 < intr.width) & (v0 + 1 < intr.height)
        for i in np.nonzero(ok)[0]:
            ray = world[i] - rb.pose.t
            dist = np.linalg.norm(ray)
            if rc.ray_distance(rb.pose.t, ray, dist + 1.0) < dist - 0.01:
                continue  # the model hides the point from B
            ys, xs = [v0[i], v0[i], v0[i] + 1, v0[i] + 1], [u0[i], u0[i] + 1, u0[i], u0[i] + 1]
            if not (lb[ys, xs] == lb[ys[0], xs[0]]).all():
                continue  # on an element boundary in B: no single surface to interpolate
            quad = db[ys, xs]
            inv = 1.0 / quad
            if abs(inv[0] + inv[3] - inv[1] - inv[2]) > 2e-3 * inv.mean():
                continue  # on a crease (two faces of one element): not one plane
            z = interpolate_depth(quad[None], np.array([uv[i, 0] - u0[i]]), np.array([uv[i, 1] - v0[i]]))[0]
            compared += 1
            depth_ok += abs(z - in_b[i, 2]) < 0.01
            label_ok += (lb[ys[0], xs[0]] == la[v[i], u[i]]).all()
    assert compared > 200
    assert depth_ok / compared > 0.98, (depth_ok, compared)
    assert label_ok / compared > 0.97, (label_ok, compared)


def test_render_is_resumable(fzk_tiny, fzk_model):
    from bimloc_pipeline import render

    out, _ = fzk_tiny
    before = {p.name: p.stat().st_mtime_ns for p in (out / "rgb").iterdir()}
    stats = render.run(fzk_model, get_preset("tiny"), out, overwrite=False)
    assert stats.rendered == 0 and stats.skipped == 12
    assert {p.name: p.stat().st_mtime_ns for p in (out / "rgb").iterdir()} == before


def test_tar_holds_one_directory_without_the_queries(fzk_tiny):
    out, _ = fzk_tiny
    with tarfile.open(out.with_suffix(".tar")) as tar:
        names = tar.getnames()
        assert all(n == "fzk-tiny" or n.startswith("fzk-tiny/") for n in names)
        assert "fzk-tiny/manifest.json" in names and "fzk-tiny/poses.csv" in names
        assert not any("/queries" in n for n in names)
        assert all(m.isfile() or m.isdir() for m in tar.getmembers())
        assert sum(n.startswith("fzk-tiny/depth/") for n in names) == 12


def test_queries_are_off_the_path_inside_rooms(fzk_tiny):
    out, _ = fzk_tiny
    kf = np.array([r.pose.t for r in read_poses_csv(out / "poses.csv")])
    spaces = {s["number"]: s for s in json.loads((out / "spaces.json").read_text())["spaces"]}
    from shapely.geometry import Polygon

    queries = read_poses_csv(out / "queries" / "poses.csv")
    assert len(queries) == 2
    for q in queries:
        assert np.min(np.linalg.norm(kf - q.pose.t, axis=1)) >= 0.3
        s = spaces[q.extra["space"]]
        assert Polygon(s["footprint"]).contains(Point(q.pose.t[0], q.pose.t[1]))
        assert s["z_min"] + 1.3 <= q.pose.t[2] <= s["z_min"] + 1.8

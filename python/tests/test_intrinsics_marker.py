"""The rendered image follows OpenCV's pixel convention: a marker lands on its projection."""

from __future__ import annotations

import numpy as np
import pytest

from bimloc_pipeline.frames import Intrinsics, WorldFromCamera, look_rotation


@pytest.mark.parametrize("engine", ["BLENDER_WORKBENCH", "CYCLES"])
def test_marker_centroid_lands_on_its_projection(engine, tmp_path):
    from bimloc_pipeline.blender import import_bpy, quiet_stdout
    from bimloc_pipeline.render import configure_camera, place_camera, read_exr_channels

    bpy = import_bpy()
    import bmesh
    from mathutils import Matrix

    with quiet_stdout():
        bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    intr = Intrinsics.from_hfov(320, 240, 60.0)
    cam = configure_camera(bpy, scene, intr)
    pose = WorldFromCamera(look_rotation([1.0, 0.3, -0.1]), np.array([0.5, -1.0, 1.6]))
    place_camera(cam, pose)

    results = []
    for target in [(81.3, 167.6), (240.8, 60.2)]:
        for obj in [o for o in scene.objects if o.type == "MESH"]:
            bpy.data.objects.remove(obj)
        # A fronto-parallel disc: its image is a circle centred on the centre's projection.
        depth = 3.0
        centre = pose.apply(intr.backproject([target[0]], [target[1]], [depth]))[0]
        mesh = bpy.data.meshes.new("marker")
        bm = bmesh.new()
        bmesh.ops.create_circle(bm, cap_ends=True, segments=128, radius=0.4)
        bm.to_mesh(mesh)
        bm.free()
        marker = bpy.data.objects.new("marker", mesh)
        m = np.eye(4)
        m[:3, :3] = pose.R
        m[:3, 3] = centre
        marker.matrix_world = Matrix(m.tolist())
        marker.color = (1, 1, 1, 1)
        scene.collection.objects.link(marker)
        mat = bpy.data.materials.new("white")
        mat.use_nodes = True
        mesh.materials.append(mat)

        scene.render.engine = engine
        scene.render.film_transparent = True
        if engine == "CYCLES":
            scene.cycles.samples = 16
            scene.cycles.use_denoising = False
            scene.cycles.device = "CPU"
        else:
            scene.display.shading.light = "FLAT"
            scene.display.shading.color_type = "OBJECT"
            # as in the depth/semantic pass: no anti-aliasing, one sample at each pixel centre
            # (Workbench's AA jitter is not centred: it shifts a centroid by ~0.1 px)
            scene.display.render_aa = "OFF"
        s = scene.render.image_settings
        s.media_type = "MULTI_LAYER_IMAGE"
        s.file_format = "OPEN_EXR_MULTILAYER"
        s.color_depth = "32"
        scene.render.filepath = str(tmp_path / f"{engine}.exr")
        with quiet_stdout():
            bpy.ops.render.render(write_still=True)
        alpha = read_exr_channels(tmp_path / f"{engine}.exr")["Combined.A"].astype(np.float64)
        v, u = np.mgrid[0 : intr.height, 0 : intr.width]
        w = alpha.sum()
        assert w > 3000  # the disc (radius ~37 px) is in view
        centroid = np.array([(alpha * u).sum() / w, (alpha * v).sum() / w])
        expected = intr.project(pose.inverse().apply(centre[None]))[0]
        np.testing.assert_allclose(expected, target, atol=1e-9)
        results.append(np.linalg.norm(centroid - expected))
    assert max(results) < 0.1, results

"""Retextured queries (``--query-texture-seed``): other surface patterns, the same poses, tints,
geometry and light."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
from PIL import Image

from bimloc_pipeline.cli import apply_overrides, build_parser, run_stage
from bimloc_pipeline.presets import get_preset
from bimloc_pipeline.queries import plan_queries, query_look, write_queries_csv
from bimloc_pipeline.render import element_looks, keyframe_look


def retextured(preset, seed: int):
    return dataclasses.replace(preset, queries=dataclasses.replace(preset.queries, texture_seed=seed))


@pytest.mark.parametrize("texture_seed", [7, 1, 0])
def test_texture_seed_changes_the_patterns_not_the_tints(texture_seed):
    preset = get_preset("demo")  # seed 0: keyframe patterns 0, query tints 1
    n = 300
    keyframes = element_looks(n, keyframe_look(preset))
    normal = element_looks(n, query_look(preset))
    other = element_looks(n, query_look(retextured(preset, texture_seed)))
    # The normal queries show the keyframes' patterns with tints of their own.
    assert [s for s, _ in normal] == [s for s, _ in keyframes]
    assert not any(np.array_equal(a, b) for (_, a), (_, b) in zip(normal, keyframes, strict=True))
    # The retextured ones keep the normal queries' tints exactly, whatever the seed (1 is the
    # tint seed itself: the tints must still not come from the pattern generator).
    assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(other, normal, strict=True))
    changed = sum(a != b for (a, _), (b, _) in zip(other, normal, strict=True))
    assert changed == (0 if texture_seed == preset.seed else n)


def test_the_cli_sets_the_texture_seed_and_the_directory():
    args = build_parser().parse_args(
        ["queries", "m.ifc", "--query-texture-seed", "7", "--queries-dir", "queries-retextured"]
    )
    preset, changed = apply_overrides(get_preset("demo"), args)
    assert preset.queries.texture_seed == 7 and changed == {"query_texture_seed": 7}
    assert args.queries_dir == "queries-retextured"
    assert query_look(preset).pattern_seed == 7 and query_look(preset).seed == 1
    args = build_parser().parse_args(["all", "m.ifc"])
    assert apply_overrides(get_preset("demo"), args)[0].queries.texture_seed is None
    assert args.queries_dir == "queries"
    for bad in ("../elsewhere", "a/b", ".."):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["queries", "m.ifc", "--queries-dir", bad])


def test_retextured_queries_have_the_same_poses_and_geometry(fzk_tiny, fzk_path, fzk_model, tmp_path):
    """A tiny render (2 queries, 64x48): same poses.csv, byte-identical depth and semantic
    images, other RGB, and the texture seed in the manifest."""
    src, _ = fzk_tiny
    out = tmp_path / "set"
    shutil.copytree(src, out)
    preset = retextured(get_preset("tiny"), 7)
    write_queries_csv(plan_queries(fzk_model, preset, out), tmp_path / "planned.csv")
    assert (tmp_path / "planned.csv").read_bytes() == (src / "queries" / "poses.csv").read_bytes()

    summary = run_stage(
        "queries", fzk_path, preset, out, False, False, {"query_texture_seed": 7}, "queries-retextured"
    )
    new, old = out / "queries-retextured", src / "queries"
    assert summary["validation"]["queries-retextured"]["frames"] == 2
    assert (new / "poses.csv").read_bytes() == (old / "poses.csv").read_bytes()
    names = sorted(p.name for p in (old / "rgb").glob("*.png"))
    assert len(names) == 2 and sorted(p.name for p in (new / "rgb").glob("*.png")) == names
    for name in names:
        for sub in ("depth", "semantic"):
            assert (new / sub / name).read_bytes() == (old / sub / name).read_bytes(), (sub, name)
        a = np.asarray(Image.open(new / "rgb" / name), dtype=float)
        b = np.asarray(Image.open(old / "rgb" / name), dtype=float)
        assert np.abs(a - b).mean() > 0.5, name  # other patterns (noise alone is seeded alike)
    source = json.loads((new / "manifest.json").read_text())["source"]
    assert source["overrides"] == {"query_texture_seed": 7}
    assert source["queries"]["texture_seed"] == 7
    assert source["render"]["look"]["pattern_seed"] == 7 and source["render"]["look"]["seed"] == 1
    assert json.loads((old / "manifest.json").read_text())["source"]["render"]["look"]["pattern_seed"] == 0

"""The frozen twin's own check (not part of `make test`): its vectorised retrieval query keeps the
8 nearest and the tie-breaking of a literal port of the service's loop (src/localize/direct.rs as
of commit fcc46cd), without any service. Moved here from bench/tests/test_latency_smoke.py when
the twin was frozen.

    .venv-bench/bin/python -m pytest -q bench/python_twin/test_retrieval.py
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

TWIN = Path(__file__).resolve().parent / "localize.py"


def _twin():
    """bench/python_twin/localize.py, under a name of its own."""
    spec = importlib.util.spec_from_file_location("bimloc_twin_localize", TWIN)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


twin = _twin()


def _query_as_the_service_loops(index, descriptors):
    """DirectIndex::query's loop, line by line, with DirectConfig::default()'s numbers: (photo
    feature, feature) of each match."""
    words = twin._packed(descriptors)
    bits = twin._bits(descriptors)
    none = 2**32 - 1
    separation2 = np.float32(0.15 * 0.15)
    out = []
    for qi in range(len(descriptors)):
        near = [(none, none)] * 8
        for t, table in enumerate(index.keys):
            key = sum(int(bits[qi, b]) << i for i, b in enumerate(table))
            lo, hi = index.starts[t, key], index.starts[t, key + 1]
            if hi - lo > 256:
                continue
            for f in index.order[t * index.n + lo : t * index.n + hi].tolist():
                d = sum(bin(int(words[qi, w]) ^ int(index.words[w][f])).count("1") for w in range(4))
                if d >= near[-1][0] or any(g == f for _, g in near):
                    continue
                i = len(near) - 1
                while i > 0 and near[i - 1][0] > d:
                    near[i] = near[i - 1]
                    i -= 1
                near[i] = (d, f)
        best_d, best_f = near[0]
        if best_f == none or best_d > 64:
            continue
        at = index.points[best_f]
        second = None
        for d, f in near[1:]:
            v = index.points[f] - at if f != none else None
            if v is not None and (v[0] * v[0] + v[1] * v[1]) + v[2] * v[2] > separation2:
                second = d
                break
        if second is None:
            accepted = best_d <= 40
        else:
            accepted = np.float32(best_d) < np.float32(0.8) * np.float32(second)
        if accepted:
            out.append((qi, best_f))
    return out


def test_the_twins_retrieval_matches_the_services_loop():
    """The vectorised query keeps the loop's 8 nearest and its tie-breaking. The keyframes see
    the same 400 points, each through noisy copies of one descriptor: a photo feature has many
    candidates at equal distances, met in different tables, and which one comes first decides
    which keyframe gets the vote. Far copies (about 40 bits off) often have no competitor at
    another point. A crowd of near-identical features fills buckets over 256. (The index's
    bit positions are the twin's own here; that they are the service's shows in the smoke run's
    `same_keyframes`.)"""
    rng = np.random.default_rng(7)
    base = (rng.random((400, 256)) < rng.uniform(0.2, 0.8, 256)).astype(np.uint8)
    points = rng.uniform(0, 5, (400, 3))

    def noisy(rows, p):
        return np.packbits(rows ^ (rng.random(rows.shape) < p), axis=1, bitorder="little")

    keyframes = []
    for _ in range(20):
        seen = rng.integers(0, 400, 300)
        keyframes.append((noisy(base[seen], 0.02), points[seen] + rng.uniform(-0.02, 0.02, (300, 3))))
    keyframes += [
        (noisy(np.repeat(base[:1], n, axis=0), p), rng.uniform(0, 5, (n, 3)).round(0))
        for n, p in ((300, 0.01), (280, 0.004), (200, 0.03))
    ]
    index = twin.DirectIndex(keyframes)
    assert (np.diff(index.starts, axis=1) > twin.DIRECT_MAX_BUCKET).any()
    photo = np.concatenate(
        [
            noisy(base[rng.integers(0, 400, 300)], 0.03),
            noisy(base[rng.integers(0, 400, 200)], 0.15),
            noisy(np.repeat(base[:1], 60, axis=0), 0.02),
            np.packbits(rng.integers(0, 2, (50, 256)).astype(np.uint8), axis=1, bitorder="little"),
        ]
    )
    query, feature = index.query(photo)
    expected = _query_as_the_service_loops(index, photo)
    assert len(expected) > 100
    assert list(zip(query.tolist(), feature.tolist(), strict=True)) == expected

"""The peer (bench/peer/localize.py) over a query dataset, with the seeded priors of bench/accuracy.

    .venv-bench/bin/python bench/peer/run.py --keyframes demo/keyframes --queries demo/queries \\
        --prior-m 0.5 --prior-deg 10 --features orb --name fzk-demo-orb

It loads the keyframes once (features of --features, 3D points from depth: timed apart), then
localizes every query photo in this process with its intrinsics and a prior drawn as
bench/accuracy draws it (harness.seeded_prior: the true pose moved by exactly --prior-m metres in
a seeded random direction and turned by exactly --prior-deg degrees about a seeded random axis;
the same seed gives the same priors in both). It reports what bench/accuracy reports (recalls of
the prior and of the answer, the refined share and the refined answers' median errors, the
reasons of the rest, false accepts: refined answers more than 25 cm or 5 deg off) and the median
time per stage (decode + features, matching, PnP, total), and writes
bench/results/peer-NAME.json. --controls N also sends N keyframe images (reported apart).
--repeats R localizes every photo R times (the timings' medians are over all of them; the
accuracy is the first pass's: the peer is deterministic).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import poselib

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
from harness import (  # noqa: E402  bench/harness.py, shared with bench/accuracy
    ROOT,
    accuracy_summary,
    machine_load,
    pose_error,
    read_controls,
    read_queries,
    seeded_prior,
    summary_lines,
)
from localize import KINDS, KeyframeSet, keyframe_set, localize  # noqa: E402  bench/peer/localize.py

STAGES = ("decode_features", "matching", "pnp", "total")


def stage_ms(timings):
    return {
        "decode_features": timings["decode"] + timings["features"],
        "matching": timings["matching"],
        "pnp": timings["pnp"],
        "total": timings["total"],
    }


def run(args):
    load_at_start = list(os.getloadavg())
    manifest, queries = read_queries(args.queries)
    if args.limit:
        queries = queries[: args.limit]
    controls = read_controls(args.keyframes, args.controls)
    if args.append:
        keyframes = KeyframeSet(args.keyframes, args.features)
        for directory in args.append:
            keyframes.extend(directory)
    else:
        keyframes = keyframe_set(args.keyframes, args.features)
    rows, times = [], []
    for rep in range(args.repeats):
        for q in queries + controls:
            prior = (
                None
                if args.prior_m is None
                else seeded_prior(q["truth"], q["name"], args.prior_m, args.prior_deg, args.prior_seed)
            )
            data = q["image"].read_bytes()
            started = time.perf_counter()
            answer = localize(keyframes, data, q["intrinsics"], prior)
            wall_ms = (time.perf_counter() - started) * 1000.0
            times.append(stage_ms(answer["timings_ms"]))
            if rep:
                continue
            coarse = pose_error({"pose": answer["coarse_pose"]}, q["truth"])
            final = pose_error(answer, q["truth"])
            rows.append(
                {
                    "name": q["name"],
                    "refined": answer["refined"],
                    "reason": answer["reason"],
                    "inliers": answer["inliers"],
                    "correspondences": answer["correspondences"],
                    "features": answer["features"],
                    "keyframes": answer["keyframes"],
                    "coarse_error_m": coarse[0],
                    "coarse_error_deg": coarse[1],
                    "error_m": final[0],
                    "error_deg": final[1],
                    "control": bool(q.get("control")),
                    "prior": prior,
                    "pose": answer["pose"],
                    "wall_ms": wall_ms,
                    "timings_ms": answer["timings_ms"],
                }
            )
            if args.verbose:
                r = rows[-1]
                print(
                    f"{r['name']}: refined {r['refined']} ({r['reason']}), {r['inliers']} inliers of"
                    f" {r['correspondences']}, {r['error_m']:.3f} m {r['error_deg']:.2f} deg,"
                    f" {answer['timings_ms']['total']:.0f} ms",
                    file=sys.stderr,
                )
    control_rows = [r for r in rows if r["control"]]
    rows = [r for r in rows if not r["control"]]
    return {
        "benchmark": "peer",
        "name": args.name,
        "command": " ".join(["bench/peer/run.py", *(sys.argv[1:] if args.argv is None else args.argv)]),
        "machine": {**machine_load(), "load_avg_at_start": load_at_start, "platform": platform.platform()},
        "versions": {
            "python": platform.python_version(),
            "opencv_python": cv2.__version__,
            "poselib": getattr(poselib, "__version__", None),
            "numpy": np.__version__,
        },
        "prior": None
        if args.prior_m is None
        else {"metres": args.prior_m, "degrees": args.prior_deg, "seed": args.prior_seed},
        "features": args.features,
        "keyframes": {
            "dataset": str(args.keyframes),
            "appended": [str(d) for d in args.append],
            "count": len(keyframes.keyframes),
            "features_with_depth": keyframes.feature_count(),
            "median_fx": keyframes.median_fx,
            "load_seconds": keyframes.seconds,
            "keyframes_per_s": len(keyframes.keyframes) / keyframes.seconds,
        },
        "queries": {"dataset": str(args.queries), "count": len(rows), "camera": manifest["camera"]},
        **accuracy_summary(rows),
        "timings_ms_median": {
            st: statistics.median(t[st] for t in times) if times else None for st in STAGES
        },
        "repeats": args.repeats,
        "controls": control_rows,
        "queries_detail": rows,
    }


def table(result):
    prior = result["prior"]
    said = "none (every keyframe matched)" if prior is None else f"{prior['metres']:g} m / {prior['degrees']:g} deg (seed {prior['seed']})"
    coarse = "coarse (the keyframe with the most matches)" if prior is None else f"coarse (prior {prior['metres']:g} m / {prior['degrees']:g} deg off)"
    load = result["machine"]["load_avg"]
    kf = result["keyframes"]
    ms = result["timings_ms_median"]
    return "\n".join(
        [
            f"peer {result['name']}: {result['queries']['count']} queries, {kf['count']} keyframes,"
            f" features {result['features']}, prior {said};"
            f" load {load[0]:.2f} on {result['machine']['nproc']} cores",
            f"keyframe features: {kf['features_with_depth']} with depth,"
            f" loaded in {kf['load_seconds']:.1f} s",
            *summary_lines(result, coarse),
            "median ms: " + ", ".join(f"{st} {ms[st]:.1f}" for st in STAGES if ms[st] is not None),
            *(
                f"control {c['name']} (a keyframe as the photo): refined {c['refined']},"
                f" {100 * c['error_m']:.1f} cm, {c['error_deg']:.2f} deg"
                for c in result["controls"]
            ),
        ]
    )


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--keyframes", type=Path, required=True, help="keyframe dataset directory (format v1)")
    p.add_argument("--queries", type=Path, required=True, help="query dataset directory (role queries)")
    p.add_argument("--prior-m", type=float, help="prior this many metres off the true pose (none: no prior)")
    p.add_argument("--prior-deg", type=float, default=10.0, help="... and this many degrees off")
    p.add_argument("--prior-seed", type=int, default=0, help="seed of the priors' directions and axes")
    p.add_argument("--features", choices=KINDS, default="orb")
    p.add_argument(
        "--append",
        type=Path,
        action="append",
        default=[],
        metavar="DIR",
        help="also a capture's keyframe dataset, as bench/accuracy --append adds it (repeatable)",
    )
    p.add_argument("--name", help="results name (default: the queries' parent folder name and the kind)")
    p.add_argument("--out", type=Path, help="JSON result file (default bench/results/peer-NAME.json)")
    p.add_argument("--limit", type=int, help="only the first N queries")
    p.add_argument("--controls", type=int, default=0, help="also send N keyframe images as photos")
    p.add_argument("--repeats", type=int, default=1, help="passes over the photos (timings over all)")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    args.argv = argv
    args.name = args.name or f"{args.queries.resolve().parent.name}-{args.features}"
    result = run(args)
    out = args.out or ROOT / "bench" / "results" / f"peer-{args.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(table(result))
    print(f"\nwritten {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

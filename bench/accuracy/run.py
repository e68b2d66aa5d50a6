"""The accuracy benchmark: every query photo of a dataset through the running service, over HTTP.

    .venv-bench/bin/python bench/accuracy/run.py \\
        --keyframes out/institute-demo --queries out/institute-demo/queries \\
        --model out/models/institute-cpu/posenet-cpu-....onnx --name institute

It starts ``bimloc serve`` on a fresh database (release binary; ``--bin`` to choose), creates a
project, imports the keyframes as an archive (``POST .../keyframes``, then the job), uploads the
PoseNet model (``PUT .../model``), and sends every query photo to ``POST .../localize`` with the
query camera's intrinsics and no prior, as an app would. Against the queries' true poses it
reports, for the coarse pose (PoseNet alone) and for the answer (refined where refinement
succeeded, else the coarse pose):

* median and mean translation error (m) and rotation error (deg);
* recall at (5 cm, 5 deg), (25 cm, 2 deg) and (1 m, 10 deg);
* the share refined, and the reasons of the rest.

Writes ``bench/results/accuracy-<name>.json`` (every query's numbers too) and prints a table.
``--controls N`` also sends N keyframe images as photos, reported apart: they must refine to
millimetres, or something is broken. ``--smoke`` runs on the committed demo (its query photos
and 2 controls, seconds) and writes nothing unless ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from harness import ROOT, default_binary, pose_error, set_up_rust, start_rust  # bench/harness.py

RECALLS = ((0.05, 5.0), (0.25, 2.0), (1.0, 10.0))
PAPER = {"posenet_median_m": 5.81, "posenet_median_deg": 69.05}


def summarize(errors: list[tuple[float, float]], count: int) -> dict:
    """Medians, means and recalls over ``count`` queries; ``errors`` may be shorter (the
    missing ones count as misses in the recalls)."""
    if not errors:
        return {"count": 0}
    t = [e[0] for e in errors]
    r = [e[1] for e in errors]
    out = {
        "count": len(errors),
        "median_m": statistics.median(t),
        "mean_m": statistics.fmean(t),
        "median_deg": statistics.median(r),
        "mean_deg": statistics.fmean(r),
        "recall": {},
    }
    for m, deg in RECALLS:
        hits = sum(1 for a, b in errors if a <= m and b <= deg)
        out["recall"][f"{m:g}m_{deg:g}deg"] = hits / count
    return out


# -- queries ------------------------------------------------------------------------------------


def truth_of(row: dict) -> dict:
    """A poses.csv row's world_from_camera, as harness.pose_error takes it (unit quaternion)."""
    q = [float(row[k]) for k in ("qw", "qx", "qy", "qz")]
    norm = sum(c * c for c in q) ** 0.5
    return {"position": [float(row[k]) for k in "xyz"], "orientation": [c / norm for c in q]}


def read_queries(queries: Path) -> tuple[dict, list[dict]]:
    manifest = json.loads((queries / "manifest.json").read_text())
    if manifest.get("role") != "queries":
        sys.exit(f"{queries}: manifest role is {manifest.get('role')!r}, not 'queries'")
    rows = []
    with open(queries / "poses.csv", newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            image = next(
                (
                    queries / "rgb" / f"{row['name']}{ext}"
                    for ext in (".png", ".jpg", ".jpeg")
                    if (queries / "rgb" / f"{row['name']}{ext}").exists()
                ),
                None,
            )
            if image is None:
                sys.exit(f"{queries}: no rgb image for {row['name']}")
            rows.append(
                {"name": row["name"], "image": image, "truth": truth_of(row), "space": row.get("space")}
            )
    return manifest, rows


def read_controls(keyframes: Path, count: int) -> list[dict]:
    """``count`` keyframe images (evenly spread) as photos: a control that must refine to
    millimetres, reported apart from the queries."""
    if count <= 0:
        return []
    with open(keyframes / "poses.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    picked = rows[:: max(1, len(rows) // count)][:count]
    out = []
    for row in picked:
        image = next(p for p in (keyframes / "rgb").glob(f"{row['name']}.*"))
        out.append(
            {"name": row["name"], "image": image, "truth": truth_of(row), "space": None, "control": True}
        )
    return out


def run(args: argparse.Namespace) -> dict:
    binary = Path(args.bin) if args.bin else default_binary()
    manifest, queries = read_queries(args.queries)
    if args.limit:
        queries = queries[: args.limit]
    controls = read_controls(args.keyframes, args.controls)
    kf_cam = json.loads((args.keyframes / "manifest.json").read_text())["camera"]
    kf_intrinsics = json.dumps({k: kf_cam[k] for k in ("fx", "fy", "cx", "cy")})
    cam = manifest["camera"]
    intrinsics = json.dumps({k: cam[k] for k in ("fx", "fy", "cx", "cy")})
    work = Path(tempfile.mkdtemp(prefix="bimloc-accuracy-"))
    service = start_rust(binary, work)
    client = httpx.Client(base_url=service.base, timeout=600.0)
    try:
        project = "bench"
        imported, model = set_up_rust(service, args.keyframes, args.model, work, project)
        rows = []
        for q in queries + controls:
            mime = "image/png" if q["image"].suffix == ".png" else "image/jpeg"
            started = time.perf_counter()
            res = client.post(
                f"/v1/projects/{project}/localize",
                files={"image": (q["image"].name, q["image"].read_bytes(), mime)},
                data={
                    "intrinsics": kf_intrinsics if q.get("control") else intrinsics,
                    "options": json.dumps({"store": False}),
                },
            )
            client_ms = (time.perf_counter() - started) * 1000.0
            if res.status_code != 200:
                raise RuntimeError(f"localize {q['name']}: {res.status_code} {res.text[:500]}")
            answer = res.json()
            coarse = pose_error({"pose": answer["coarse_pose"]}, q["truth"])
            final = pose_error(answer, q["truth"])
            space = (answer.get("space") or {}).get("number")
            rows.append(
                {
                    "name": q["name"],
                    "refined": answer["refined"],
                    "reason": answer.get("reason"),
                    "inliers": answer["inliers"],
                    "correspondences": answer["correspondences"],
                    "coarse_error_m": coarse[0],
                    "coarse_error_deg": coarse[1],
                    "error_m": final[0],
                    "error_deg": final[1],
                    "space_true": q["space"],
                    "space_answered": space,
                    "control": bool(q.get("control")),
                    "client_ms": client_ms,
                    "timings_ms": answer["timings_ms"],
                }
            )
            if args.verbose:
                print(json.dumps(rows[-1]), file=sys.stderr)
    finally:
        client.close()
        service.stop()
        shutil.rmtree(work, ignore_errors=True)

    control_rows = [r for r in rows if r["control"]]
    rows = [r for r in rows if not r["control"]]
    n = len(rows)
    refined = [r for r in rows if r["refined"]]
    reasons: dict[str, int] = {}
    for r in rows:
        if not r["refined"]:
            reasons[r["reason"] or "unknown"] = reasons.get(r["reason"] or "unknown", 0) + 1
    with_space = [r for r in rows if r["space_true"]]
    return {
        "benchmark": "accuracy",
        "name": args.name,
        "command": " ".join(["bench/accuracy/run.py", *sys.argv[1:]]),
        "machine": {"nproc": os.cpu_count(), "platform": platform.platform(), "load_avg": os.getloadavg()},
        "keyframes": {
            "dataset": str(args.keyframes),
            "count": imported["keyframes"],
            "import": imported["job_result"],
            "camera": kf_cam,
            "import_seconds_client": imported["client_seconds"],
        },
        "queries": {"dataset": str(args.queries), "count": n, "camera": cam},
        "model": {"file": str(args.model), "sha256": model.get("sha256")},
        "coarse": summarize([(r["coarse_error_m"], r["coarse_error_deg"]) for r in rows], n),
        "answer": summarize([(r["error_m"], r["error_deg"]) for r in rows], n),
        "refined_only": summarize([(r["error_m"], r["error_deg"]) for r in refined], n),
        "refined_share": len(refined) / n if n else 0.0,
        "failure_reasons": reasons,
        "space_correct": (
            sum(1 for r in with_space if r["space_answered"] == r["space_true"]) / len(with_space)
            if with_space
            else None
        ),
        "paper": PAPER,
        "controls": control_rows,
        "queries_detail": rows,
    }


def table(result: dict) -> str:
    def row(label: str, s: dict) -> str:
        if not s.get("count"):
            return f"| {label} | - | - | - | - | - | - | - |"
        r = s["recall"]
        return (
            f"| {label} | {s['median_m']:.3f} | {s['mean_m']:.3f} | {s['median_deg']:.2f} | {s['mean_deg']:.2f}"
            f" | {100 * r['0.05m_5deg']:.0f} % | {100 * r['0.25m_2deg']:.0f} % | {100 * r['1m_10deg']:.0f} % |"
        )

    lines = [
        f"{result['name']}: {result['queries']['count']} queries, {result['keyframes']['count']} keyframes",
        "| stage | median m | mean m | median deg | mean deg | R(5 cm, 5 deg) | R(25 cm, 2 deg) | R(1 m, 10 deg) |",
        "|---|---|---|---|---|---|---|---|",
        row("coarse (PoseNet alone)", result["coarse"]),
        row("answer (refined, else coarse)", result["answer"]),
        row("refined only", result["refined_only"]),
        f"refined: {100 * result['refined_share']:.0f} %; not refined: {result['failure_reasons'] or 'none'}",
        f"room correct: {result['space_correct']}",
    ]
    for c in result["controls"]:
        lines.append(
            f"control {c['name']} (a keyframe as the photo): refined {c['refined']},"
            f" {100 * c['error_m']:.1f} cm, {c['error_deg']:.2f} deg"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--keyframes", type=Path, help="keyframe dataset directory (format v1)")
    p.add_argument("--queries", type=Path, help="query dataset directory (role queries)")
    p.add_argument("--model", type=Path, help="PoseNet ONNX model (posenet-v1)")
    p.add_argument("--name", default="run")
    p.add_argument("--bin", help="the bimloc binary (default: target/release/bimloc)")
    p.add_argument("--out", type=Path, help="JSON result file (default bench/results/accuracy-NAME.json)")
    p.add_argument("--limit", type=int, help="only the first N queries")
    p.add_argument(
        "--controls",
        type=int,
        default=0,
        help="also send N keyframe images as photos (must refine; reported apart)",
    )
    p.add_argument("--smoke", action="store_true", help="the committed demo, seconds; writes only --out")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    if args.smoke:
        demo = ROOT / "demo"
        args.keyframes = args.keyframes or demo / "keyframes"
        args.queries = args.queries or demo / "queries"
        args.model = args.model or demo / "model.onnx"
        args.name = "smoke" if args.name == "run" else args.name
        args.controls = args.controls or 2
    if not (args.keyframes and args.queries and args.model):
        p.error("--keyframes, --queries and --model are required (or --smoke)")
    result = run(args)
    out = args.out or (None if args.smoke else ROOT / "bench" / "results" / f"accuracy-{args.name}.json")
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1) + "\n")
    print(table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

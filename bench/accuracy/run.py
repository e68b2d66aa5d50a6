"""The accuracy benchmark: every query photo of a dataset through the running service, over HTTP.

    .venv-bench/bin/python bench/accuracy/run.py \\
        --keyframes out/institute-demo --queries out/institute-demo/queries \\
        --model out/models/institute-cpu/posenet-cpu-....onnx --name institute
    .venv-bench/bin/python bench/accuracy/run.py --keyframes demo/keyframes --queries demo/queries \\
        --prior-m 0.5 --prior-deg 10 --features sift --name fzk-demo-prior-sift

It starts ``bimloc serve`` on a fresh database (release binary; ``--bin`` to choose), creates a
project, imports the keyframes as an archive (``POST .../keyframes``, then the job; with
``--features orb|sift`` the multipart text field ``features`` goes beside ``archive``), uploads the
PoseNet model (``PUT .../model``) when one is given, and sends every query photo to
``POST .../localize`` with its camera's intrinsics, as an app would:

* without a prior (the default), place recognition over the whole set, with PoseNet's coarse pose
  as one more place when ``--model`` is given;
* with ``--prior-m M --prior-deg D [--prior-seed S]``, each photo's ``prior`` is its true pose
  with the camera centre moved by exactly M metres in a seeded random direction and the
  orientation turned by exactly D degrees about a seeded random axis (``harness.seeded_prior``:
  the draw depends on the seed and the photo's name only, so bench/peer draws the same priors).
  ``--model`` is then optional.

Against the queries' true poses it reports, for the coarse pose (PoseNet alone, or the prior) and
for the answer (refined where refinement succeeded, else the coarse pose):

* median and mean translation error (m) and rotation error (deg);
* recall at (5 cm, 5 deg), (25 cm, 2 deg) and (1 m, 10 deg);
* the share refined, the refined answers' median errors, and the reasons of the rest;
* false accepts: photos answered ``refined: true`` more than 25 cm or 5 deg from the truth
  (how many, and which);
* without a prior, place recall: the share of photos with a keyframe within 2 m and 45 deg of
  the truth among the first 1 / 5 / 10 / 50 keyframes that place recognition ranked (the
  answer's ``retrieval.ranked``), beside the share for which the set has such a keyframe at all.

Writes ``bench/results/accuracy-<name>.json`` (every query's numbers too, the prior settings, the
feature kind, the machine's load average and core count) and prints a table. ``--controls N``
also sends N keyframe images as photos (with a prior drawn the same way when one is asked for),
reported apart: they must refine to millimetres, or something is broken. ``--smoke`` runs on the
committed demo (its query photos and 2 controls, seconds) and writes nothing unless ``--out``.

The map that learns (``--halves``): the queries are split into two halves taken in the same rooms
(per room, by name, alternately; rooms with one photo are left out). ``--halves teach`` first
sends the first half with ``options.keep`` (each photo kept as a keyframe when its pose qualifies;
the keyframes need a ``mesh.ply``), then measures the second half; ``--halves measure`` measures
the same second half without teaching, the baseline. The result counts the kept photos and those
kept more than 25 cm or 5 deg off (a poisoned map). ``--halves teach-posed`` gives the first half
to the map with the poses it was taken at instead (posed photos without depth, appended with
``mode=append``: the service ray-casts their depth from the set's mesh), as a user who registered
those photos once would; it measures what the map learns from them, not what localizing them
would have found.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from harness import (  # bench/harness.py, shared with bench/latency and bench/peer
    ROOT,
    accuracy_summary,
    append_keyframes,
    default_binary,
    machine_load,
    pose_error,
    read_controls,
    read_queries,
    seeded_prior,
    set_up_rust,
    start_rust,
    summary_lines,
)

PAPER = {"posenet_median_m": 5.81, "posenet_median_deg": 69.05}
PLACE_M, PLACE_DEG = 2.0, 45.0
PLACE_CUTOFFS = (1, 5, 10, 50)


def keyframe_poses(client: httpx.Client, project: str) -> dict[int, dict]:
    """Every keyframe of the project's active set: id -> pose (the listing, page by page)."""
    poses, cursor = {}, None
    while True:
        params = {"limit": 500, **({"cursor": cursor} if cursor else {})}
        page = client.get(f"/v1/projects/{project}/keyframes", params=params)
        page.raise_for_status()
        body = page.json()
        poses.update({k["id"]: k["pose"] for k in body["keyframes"]})
        cursor = body.get("next_cursor")
        if not cursor:
            return poses


def place_rank(ranked: list[int], poses: dict[int, dict], truth: dict) -> int | None:
    """The 0-based rank of the first keyframe within PLACE_M and PLACE_DEG of the truth."""
    for rank, kf in enumerate(ranked):
        m, deg = pose_error({"pose": poses[kf]}, truth)
        if m <= PLACE_M and deg <= PLACE_DEG:
            return rank
    return None


def place_recall(rows: list[dict], poses: dict[int, dict], queries: list[dict]) -> dict | None:
    """Place recall at PLACE_CUTOFFS over `rows` (None when no answer has a retrieval report)."""
    ranked = [r for r in rows if r.get("place_rank", "absent") != "absent"]
    if not ranked:
        return None
    n = len(rows)
    reachable = 0
    for q in queries:
        reachable += any(
            pose_error({"pose": p}, q["truth"])[0] <= PLACE_M and pose_error({"pose": p}, q["truth"])[1] <= PLACE_DEG
            for p in poses.values()
        )
    return {
        "within_m": PLACE_M,
        "within_deg": PLACE_DEG,
        **{
            f"at_{c}": sum(1 for r in ranked if r["place_rank"] is not None and r["place_rank"] < c) / n
            for c in PLACE_CUTOFFS
        },
        "reachable": reachable / n,
    }


def with_prior(args: argparse.Namespace) -> bool:
    return args.prior_m is not None or args.prior_deg is not None


def prior_settings(args: argparse.Namespace) -> dict | None:
    if not with_prior(args):
        return None
    return {"metres": args.prior_m or 0.0, "degrees": args.prior_deg or 0.0, "seed": args.prior_seed}


def split_halves(queries: list[dict]) -> tuple[list[dict], list[dict]]:
    """The queries in two halves taken in the same rooms: per room, by name, alternately the first
    half's and the second's; a room with one photo gives it to neither (nothing of it to learn
    from, or nothing to measure)."""
    by_room: dict[str, list[dict]] = {}
    for q in queries:
        by_room.setdefault(q["space"] or "", []).append(q)
    first, second = [], []
    for room in sorted(by_room):
        photos = sorted(by_room[room], key=lambda q: q["name"])
        if len(photos) < 2:
            continue
        for i, q in enumerate(photos):
            (first if i % 2 == 0 else second).append(q)
    return first, second


def write_posed_photos(photos: list[dict], queries: Path, out: Path) -> Path:
    """The photos ``photos`` of the query set ``queries`` as a keyframes dataset without depth
    (``photo_`` + name, the rows of their poses.csv, their images as they are) at ``out``."""
    manifest = json.loads((queries / "manifest.json").read_text())
    names = {q["name"] for q in photos}
    (out / "rgb").mkdir(parents=True)
    with open(queries / "poses.csv", newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        rows = [r for r in reader if r["name"] in names]
        fields = reader.fieldnames
    with open(out / "poses.csv", "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        for r in rows:
            writer.writerow({**r, "name": "photo_" + r["name"]})
    for q in photos:
        shutil.copy(q["image"], out / "rgb" / ("photo_" + q["name"] + q["image"].suffix))
    posed = {
        "format": manifest["format"],
        "version": manifest["version"],
        "role": "keyframes",
        "units": manifest.get("units", "m"),
        "camera": manifest["camera"],
        "source": {"capture": f"posed photos of {queries} at their true poses, no depth"},
    }
    (out / "manifest.json").write_text(json.dumps(posed, indent=1))
    return out


def localize_one(client, project: str, q: dict, prior: dict | None, options: dict):
    mime = "image/png" if q["image"].suffix == ".png" else "image/jpeg"
    data = {"intrinsics": json.dumps(q["intrinsics"]), "options": json.dumps(options)}
    sent_prior = None
    if prior:
        sent_prior = seeded_prior(q["truth"], q["name"], prior["metres"], prior["degrees"], prior["seed"])
        data["prior"] = json.dumps(sent_prior)
    started = time.perf_counter()
    res = client.post(
        f"/v1/projects/{project}/localize",
        files={"image": (q["image"].name, q["image"].read_bytes(), mime)},
        data=data,
    )
    client_ms = (time.perf_counter() - started) * 1000.0
    if res.status_code != 200:
        raise RuntimeError(f"localize {q['name']}: {res.status_code} {res.text[:500]}")
    return res.json(), sent_prior, client_ms


def run(args: argparse.Namespace) -> dict:
    binary = Path(args.bin) if args.bin else default_binary()
    manifest, queries = read_queries(args.queries)
    if args.limit:
        queries = queries[: args.limit]
    if args.only:
        queries = [q for q in queries if q["name"] in args.only]
    teach: list[dict] = []
    if args.halves != "off":
        first, second = split_halves(queries)
        queries = second
        teach = first if args.halves in ("teach", "teach-posed") else []
    controls = read_controls(args.keyframes, args.controls)
    kf_cam = json.loads((args.keyframes / "manifest.json").read_text())["camera"]
    cam = manifest["camera"]
    prior = prior_settings(args)
    load_at_start = os.getloadavg()
    work = Path(tempfile.mkdtemp(prefix="bimloc-accuracy-"))
    service = start_rust(binary, work)
    client = httpx.Client(base_url=service.base, timeout=600.0)
    try:
        project = "bench"
        imported, model = set_up_rust(service, args.keyframes, args.model, work, project, args.features)
        # Captures of the real building added to the set (`mode=append`), before any photo.
        appended = [append_keyframes(service, project, d, work) for d in args.append]
        # The first half given to the map at its true poses, depth from the set's mesh.
        posed = None
        if args.halves == "teach-posed":
            photos = write_posed_photos(teach, args.queries, work / "posed")
            posed = append_keyframes(service, project, photos, work)
        # The first half kept as keyframes (`options.keep`), before the measured photos.
        taught = []
        for q in teach if args.halves == "teach" else []:
            answer, _, _ = localize_one(client, project, q, prior, {"store": False, "keep": True})
            error = pose_error(answer, q["truth"])
            kept = answer.get("kept") or {}
            taught.append(
                {
                    "name": q["name"],
                    "space": q["space"],
                    "refined": answer["refined"],
                    "reason": answer.get("reason"),
                    "inliers": answer["inliers"],
                    "error_m": error[0],
                    "error_deg": error[1],
                    "kept_keyframe": kept.get("keyframe_id"),
                    "kept_reason": kept.get("reason"),
                    "kept_visible_share": kept.get("visible_share"),
                    "kept_features": kept.get("features"),
                }
            )
            if args.verbose:
                print(json.dumps(taught[-1]), file=sys.stderr)
        poses = keyframe_poses(client, project)
        rows = []
        for q in queries + controls:
            answer, sent_prior, client_ms = localize_one(client, project, q, prior, {"store": False})
            coarse = pose_error({"pose": answer["coarse_pose"]}, q["truth"])
            final = pose_error(answer, q["truth"])
            space = (answer.get("space") or {}).get("number")
            retrieval = answer.get("retrieval")
            rows.append(
                {
                    "name": q["name"],
                    "refined": answer["refined"],
                    "reason": answer.get("reason"),
                    "inliers": answer["inliers"],
                    "hidden_inliers": answer.get("hidden_inliers"),
                    "correspondences": answer["correspondences"],
                    "coarse_source": answer.get("coarse_source"),
                    "coarse_error_m": coarse[0],
                    "coarse_error_deg": coarse[1],
                    "error_m": final[0],
                    "error_deg": final[1],
                    "space_true": q["space"],
                    "space_answered": space,
                    "control": bool(q.get("control")),
                    "prior": sent_prior,
                    "client_ms": client_ms,
                    "timings_ms": answer["timings_ms"],
                    "position_std_m": answer.get("position_std_m"),
                    "pose": answer.get("pose"),
                    # the keyframes that gave inliers, most first
                    "keyframes": sorted(
                        (
                            {k: kf[k] for k in ("name", "source", "matches", "inliers")}
                            for kf in answer.get("keyframes") or []
                            if kf.get("inliers")
                        ),
                        key=lambda kf: -kf["inliers"],
                    ),
                    "places_tried": [
                        {k: p[k] for k in ("source", "score", "outcome", "inliers")} for p in retrieval["places"]
                    ]
                    if retrieval
                    else None,
                    **({"place_rank": place_rank(retrieval["ranked"], poses, q["truth"])} if retrieval else {}),
                }
            )
            if args.verbose:
                print(json.dumps(rows[-1]), file=sys.stderr)
    finally:
        client.close()
        service.stop()
        if args.log:
            shutil.copyfile(service.log, args.log)
        shutil.rmtree(work, ignore_errors=True)

    control_rows = [r for r in rows if r["control"]]
    rows = [r for r in rows if not r["control"]]
    n = len(rows)
    with_space = [r for r in rows if r["space_true"]]
    return {
        "benchmark": "accuracy",
        "name": args.name,
        "command": " ".join(["bench/accuracy/run.py", *(sys.argv[1:] if args.argv is None else args.argv)]),
        "machine": {
            **machine_load(),
            "load_avg_at_start": list(load_at_start),
            "platform": platform.platform(),
        },
        "binary": str(binary),
        "prior": prior,
        "features": args.features,
        "keyframes": {
            "dataset": str(args.keyframes),
            "count": appended[-1]["job_result"]["set_keyframes"] if appended else imported["keyframes"],
            "import": imported["job_result"],
            "camera": kf_cam,
            "import_seconds_client": imported["client_seconds"],
            "features_sent": args.features,
            "appended": [
                {"dataset": str(d), "count": a["keyframes"], "import": a["job_result"]}
                for d, a in zip(args.append, appended)
            ],
        },
        "queries": {"dataset": str(args.queries), "count": n, "camera": cam},
        "model": {"file": str(args.model), "sha256": model.get("sha256")} if args.model else None,
        "halves": args.halves,
        "taught": taught if args.halves == "teach" else None,
        "taught_posed": (
            {"count": len(teach), "names": [q["name"] for q in teach], "import": posed["job_result"]}
            if posed
            else None
        ),
        "kept": sum(1 for t in taught if t["kept_keyframe"] is not None),
        "kept_wrong": sum(
            1 for t in taught if t["kept_keyframe"] is not None and (t["error_m"] > 0.25 or t["error_deg"] > 5.0)
        ),
        **accuracy_summary(rows),
        "place_recall": place_recall(rows, poses, queries),
        "server_total_ms_p50": sorted(r["timings_ms"]["total"] for r in rows)[len(rows) // 2] if rows else None,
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
    prior = result["prior"]
    coarse = (
        f"coarse (prior {prior['metres']:g} m / {prior['degrees']:g} deg off)"
        if prior
        else ("coarse (PoseNet alone)" if result["model"] else "coarse (first ranked keyframe)")
    )
    load = result["machine"]["load_avg"]
    lines = [
        f"{result['name']}: {result['queries']['count']} queries, {result['keyframes']['count']} keyframes,"
        f" features {result['features'] or 'service default'},"
        f" prior {'seed ' + str(prior['seed']) if prior else 'none'}, model {'yes' if result['model'] else 'none'};"
        f" load {load[0]:.2f} on {result['machine']['nproc']} cores",
        *summary_lines(result, coarse),
        f"room correct: {result['space_correct']}; server total p50 {result['server_total_ms_p50']:.0f} ms",
    ]
    pr = result.get("place_recall")
    if pr:
        lines.append(
            "place recall (a keyframe within 2 m / 45 deg among the first N ranked): "
            + ", ".join(f"@{c} {100 * pr[f'at_{c}']:.0f} %" for c in PLACE_CUTOFFS)
            + f"; reachable {100 * pr['reachable']:.0f} %"
        )
    if result.get("taught") is not None:
        t = result["taught"]
        lines.append(
            f"taught first (options.keep): {len(t)} photos, {sum(1 for r in t if r['refined'])} refined,"
            f" {result['kept']} kept ({result['kept_wrong']} of them over 25 cm or 5 deg off); not kept: "
            + ", ".join(sorted({str(r['kept_reason']) for r in t if r['kept_keyframe'] is None}))
        )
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
    p.add_argument(
        "--model",
        type=Path,
        help="PoseNet ONNX model (posenet-v1); without it and without a prior, place recognition alone",
    )
    p.add_argument("--name", default="run")
    p.add_argument("--bin", help="the bimloc binary (default: target/release/bimloc)")
    p.add_argument("--out", type=Path, help="JSON result file (default bench/results/accuracy-NAME.json)")
    p.add_argument("--limit", type=int, help="only the first N queries")
    p.add_argument("--log", type=Path, help="keep the service's log here")
    p.add_argument("--only", nargs="+", metavar="NAME", help="only the queries of these names")
    p.add_argument(
        "--controls",
        type=int,
        default=0,
        help="also send N keyframe images as photos (must refine; reported apart)",
    )
    p.add_argument("--prior-m", type=float, help="send each photo a prior this many metres off its true pose")
    p.add_argument(
        "--prior-deg", type=float, help="... and turned this many degrees off its true orientation"
    )
    p.add_argument("--prior-seed", type=int, default=0, help="seed of the priors' directions and axes")
    p.add_argument(
        "--features",
        choices=("orb", "sift"),
        help="the keyframe import's `features` field (not sent when not given: the service's default)",
    )
    p.add_argument(
        "--append",
        type=Path,
        action="append",
        default=[],
        metavar="DIR",
        help="after the import, add this keyframe dataset (a capture of the building, in BIM "
        "coordinates) to the set with mode=append (repeatable)",
    )
    p.add_argument(
        "--halves",
        choices=("off", "measure", "teach", "teach-posed"),
        default="off",
        help="split the queries into two halves taken in the same rooms (per room, alternately); "
        "measure: only the second half; teach: localize the first half with options.keep first "
        "(the map learns), then measure the second (the keyframes need a mesh.ply); teach-posed: "
        "append the first half at its true poses without depth (registered photos), then measure",
    )
    p.add_argument("--smoke", action="store_true", help="the committed demo, seconds; writes only --out")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    args.argv = argv
    if args.smoke:
        demo = ROOT / "demo"
        args.keyframes = args.keyframes or demo / "keyframes"
        args.queries = args.queries or demo / "queries"
        if not with_prior(args):
            args.model = args.model or demo / "model.onnx"
        args.name = "smoke" if args.name == "run" else args.name
        args.controls = args.controls or 2
    if not (args.keyframes and args.queries):
        p.error("--keyframes and --queries are required (or --smoke)")
    for flag, value in (("--prior-m", args.prior_m), ("--prior-deg", args.prior_deg)):
        if value is not None and value < 0:
            p.error(f"{flag} must be >= 0")
    result = run(args)
    out = args.out or (None if args.smoke else ROOT / "bench" / "results" / f"accuracy-{args.name}.json")
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1) + "\n")
    print(table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Runs alternative PnP solvers on the 2D-3D correspondences the service pools, and compares
them with ours (src/vision/pnp.rs) for accuracy and time.

The dump comes from the bench example (examples/bench.rs):

    cargo build --release --example bench
    target/release/examples/bench correspondences --synthetic --out target/pnp/synthetic.json
    target/release/examples/bench correspondences demo/keyframes demo/queries --out target/pnp/fzk.json
    .venv-bench/bin/python bench/pnp/compare.py target/pnp/synthetic.json --name synthetic

Every solver gets the same correspondences (uv_in_image: pixels of the image PnP sees, OpenCV
convention; point_in_world: metres), the same pinhole intrinsics, the same inlier threshold
(the service's, 2 px) and iteration budget (10000) where it takes them. Ours is not re-run here:
its pose, inliers and time come from the dump (timed in Rust, same machine, median over the
dump's repeats). The others are timed here, median over --repeat calls, around the solver call
only (the arrays are built beforehand), on one thread (cv2.setNumThreads(1); poselib and
pycolmap with one thread), as the service runs one PnP per CPU worker.

World points are centred before every alternative solver (ours centres them inside; --no-centre
turns it off), and each solver's camera_from_world is turned back into world coordinates and
inverted to world_from_camera in one place, `world_from_camera()`.

Scoring is the same for all: inliers = correspondences within the threshold under the returned
pose; success = a pose with at least min_inliers (the dump's PnP config: 20) of them; errors
against the true pose: rotation angle (deg) and camera-centre distance (cm), over the
successful cases.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

try:
    import poselib
except ImportError:  # pragma: no cover - reported as a skipped solver
    poselib = None
try:
    import pycolmap
except ImportError:  # pragma: no cover
    pycolmap = None

ROOT = Path(__file__).resolve().parents[2]
RECALL = (0.05, 5.0)  # metres, degrees
# Ours comes from the dump; the second is an emulated fix of it (see ours_lo_converged).
OURS = {
    "ours": "src/vision/pnp.rs: LO-RANSAC, AP3P samples, solvePnPRefineLM (timed in Rust)",
    "ours+lo-converged": "ours, then LM + rescoring until the inlier set stops changing (emulated here)",
}


# --- conventions -------------------------------------------------------------------------------


def world_from_camera(r_cw: np.ndarray, t_cw: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The 4x4 world_from_camera of a solver's camera_from_world (R, t), solved on world points
    shifted by -centre: point_in_camera = R (p - centre) + t = R p + (t - R centre)."""
    r = np.asarray(r_cw, dtype=float).reshape(3, 3)
    t = np.asarray(t_cw, dtype=float).reshape(3) - r @ centre
    pose = np.eye(4)
    pose[:3, :3] = r.T
    pose[:3, 3] = -r.T @ t
    return pose


def errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Camera-centre distance (m) and rotation angle (deg) between two world_from_camera."""
    dt = float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]))
    rel = estimate[:3, :3].T @ truth[:3, :3]
    cos = max(-1.0, min(1.0, (np.trace(rel) - 1.0) / 2.0))
    return dt, math.degrees(math.acos(cos))


def reprojection_errors(pose_wc: np.ndarray, k: np.ndarray, uv: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Pixels; infinite behind the camera (as src/vision/pnp.rs scores)."""
    r = pose_wc[:3, :3].T
    t = -r @ pose_wc[:3, 3]
    p = xyz @ r.T + t
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = k[0, 0] * p[:, 0] / z + k[0, 2]
        v = k[1, 1] * p[:, 1] / z + k[1, 2]
        e = np.hypot(u - uv[:, 0], v - uv[:, 1])
    e[~(z > 1e-9)] = np.inf
    return e


# --- the solvers: each takes (uv, xyz centred, K, width, height, cfg) -> (R, t) of
# camera_from_world or None ------------------------------------------------------------------


def _rodrigues(rvec):
    r, _ = cv2.Rodrigues(np.asarray(rvec, dtype=float))
    return r


def opencv_ransac(flag: int, refine_lm: bool = False):
    def solve(uv, xyz, k, w, h, cfg):
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            xyz,
            uv,
            k,
            None,
            iterationsCount=cfg["iterations"],
            reprojectionError=cfg["threshold"],
            confidence=cfg["confidence"],
            flags=flag,
        )
        if not ok or rvec is None:
            return None
        if refine_lm and inliers is not None and len(inliers) >= 4:
            idx = inliers.reshape(-1)
            rvec, tvec = cv2.solvePnPRefineLM(
                xyz[idx],
                uv[idx],
                k,
                None,
                rvec,
                tvec,
                (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 1e-10),
            )
        return _rodrigues(rvec), tvec

    return solve


def opencv_usac_magsac(uv, xyz, k, w, h, cfg):
    params = cv2.UsacParams()
    params.confidence = cfg["confidence"]
    params.maxIterations = cfg["iterations"]
    params.threshold = cfg["threshold"]
    params.sampler = cv2.SAMPLING_UNIFORM
    params.score = cv2.SCORE_METHOD_MAGSAC
    params.loMethod = cv2.LOCAL_OPTIM_SIGMA
    params.loIterations = 10
    params.loSampleSize = 50
    params.final_polisher = cv2.MAGSAC
    params.final_polisher_iterations = 20
    params.randomGeneratorState = 0
    ok, _, rvec, tvec, _ = cv2.solvePnPRansac(xyz, uv, k, None, params=params)
    if not ok or rvec is None:
        return None
    return _rodrigues(rvec), tvec


def poselib_solver(uv, xyz, k, w, h, cfg, min_iterations=None):
    camera = {"model": "PINHOLE", "width": int(w), "height": int(h), "params": [k[0, 0], k[1, 1], k[0, 2], k[1, 2]]}
    ransac = {
        "max_reproj_error": cfg["threshold"],
        "max_iterations": cfg["iterations"],
        "success_prob": cfg["confidence"],
        "seed": 0,
    }
    if min_iterations is not None:
        ransac["min_iterations"] = min_iterations
    pose, info = poselib.estimate_absolute_pose(uv, xyz, camera, ransac, {})
    if info.get("num_inliers", 0) == 0:
        return None
    return pose.R, pose.t


def pycolmap_solver(uv, xyz, k, w, h, cfg):
    camera = pycolmap.Camera(model="PINHOLE", width=int(w), height=int(h), params=[k[0, 0], k[1, 1], k[0, 2], k[1, 2]])
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = cfg["threshold"]
    options.ransac.max_num_trials = cfg["iterations"]
    options.ransac.confidence = cfg["confidence"]
    options.ransac.random_seed = 0
    options.ransac.num_threads = 1
    result = pycolmap.estimate_and_refine_absolute_pose(uv, xyz, camera, options)
    if result is None:
        return None
    m = result["cam_from_world"].matrix()
    return m[:, :3], m[:, 3]


def solvers() -> dict:
    """Name -> (function or None when unavailable, what it is)."""
    table = {
        "opencv-ap3p": (opencv_ransac(cv2.SOLVEPNP_AP3P), "solvePnPRansac AP3P (final fit EPnP on inliers)"),
        "opencv-ap3p+lm": (
            opencv_ransac(cv2.SOLVEPNP_AP3P, refine_lm=True),
            "solvePnPRansac AP3P, then solvePnPRefineLM on its inliers",
        ),
        "opencv-epnp": (opencv_ransac(cv2.SOLVEPNP_EPNP), "solvePnPRansac EPnP"),
        "opencv-iterative": (
            opencv_ransac(cv2.SOLVEPNP_ITERATIVE),
            "solvePnPRansac ITERATIVE (EPnP samples, LM final fit)",
        ),
        "opencv-sqpnp": (opencv_ransac(cv2.SOLVEPNP_SQPNP), "solvePnPRansac SQPnP"),
        "opencv-usac-default": (opencv_ransac(cv2.USAC_DEFAULT), "solvePnPRansac flags=USAC_DEFAULT"),
        "opencv-usac-accurate": (opencv_ransac(cv2.USAC_ACCURATE), "solvePnPRansac flags=USAC_ACCURATE (GC-RANSAC)"),
        "opencv-usac-magsac": (
            opencv_usac_magsac,
            "solvePnPRansac UsacParams: MAGSAC++ score, sigma LO, MAGSAC polisher",
        ),
        "poselib": (
            poselib_solver if poselib else None,
            "poselib.estimate_absolute_pose (LO-RANSAC P3P, Cauchy bundle refinement)",
        ),
        "poselib-min50": (
            (lambda *a: poselib_solver(*a, min_iterations=50)) if poselib else None,
            "the same with min_iterations 50 (default 1000), like ours, which has no minimum",
        ),
        "pycolmap": (
            pycolmap_solver if pycolmap else None,
            "pycolmap.estimate_and_refine_absolute_pose (LO-RANSAC P3P + Ceres refinement)",
        ),
    }
    return table


# --- running -----------------------------------------------------------------------------------


def run_case(case: dict, solver, cfg: dict, repeat: int, centre_points: bool) -> dict:
    uv = np.ascontiguousarray(case["uv_in_image"], dtype=np.float64).reshape(-1, 2)
    xyz = np.ascontiguousarray(case["point_in_world"], dtype=np.float64).reshape(-1, 3)
    k = case["intrinsics"]
    kmat = np.array([[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]])
    w, h = case["image_size"]
    if len(uv) < cfg["min_matches"]:
        return {"solved": False, "reason": "too_few_matches", "time_ms": None}
    centre = xyz.mean(axis=0) if centre_points else np.zeros(3)
    shifted = np.ascontiguousarray(xyz - centre)
    times, out = [], None
    for _ in range(max(1, repeat)):
        started = time.perf_counter()
        try:
            out = solver(uv, shifted, kmat, w, h, cfg)
        except cv2.error as e:
            out = None
            err = str(e).splitlines()[-1] if str(e) else "cv2.error"
            return {"solved": False, "reason": f"error: {err}", "time_ms": None}
        times.append((time.perf_counter() - started) * 1e3)
    result = {"time_ms": statistics.median(times)}
    if out is None:
        return {**result, "solved": False, "reason": "no_pose"}
    pose = world_from_camera(out[0], out[1], centre)
    if not np.all(np.isfinite(pose)):
        return {**result, "solved": False, "reason": "not_finite"}
    return {**result, **score(case, pose, kmat, uv, xyz, cfg)}


def score(case: dict, pose: np.ndarray, kmat, uv, xyz, cfg) -> dict:
    inliers = int(np.sum(reprojection_errors(pose, kmat, uv, xyz) <= cfg["threshold"]))
    dt, dr = errors(pose, np.array(case["world_from_camera_truth"]))
    solved = inliers >= cfg["min_inliers"]
    return {
        "solved": solved,
        "reason": None if solved else "too_few_inliers",
        "inliers": inliers,
        "error_m": dt,
        "error_deg": dr,
    }


def ours(case: dict, cfg: dict) -> dict:
    o = case["ours"]
    if not o["solved"]:
        return {"solved": False, "reason": o["reason"], "time_ms": o["time_ms"]}
    uv = np.asarray(case["uv_in_image"], dtype=np.float64).reshape(-1, 2)
    xyz = np.asarray(case["point_in_world"], dtype=np.float64).reshape(-1, 3)
    k = case["intrinsics"]
    kmat = np.array([[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]])
    return {"time_ms": o["time_ms"], **score(case, np.array(o["world_from_camera"]), kmat, uv, xyz, cfg)}


def ours_lo_converged(case: dict, cfg: dict, repeat: int) -> dict:
    """An emulation of a fix to ours: its pose from the dump, then solvePnPRefineLM on the
    inliers and rescoring, repeated until the inlier set stops changing (at most 10 rounds).
    Ours runs at most 3 such rounds per new best model inside RANSAC and none at the end. Its
    time is ours (Rust) plus these rounds (Python, OpenCV 5 here, not the service's 4.6)."""
    o = case["ours"]
    if not o["solved"]:
        return {"solved": False, "reason": o["reason"], "time_ms": o["time_ms"]}
    uv = np.ascontiguousarray(case["uv_in_image"], dtype=np.float64).reshape(-1, 2)
    xyz = np.ascontiguousarray(case["point_in_world"], dtype=np.float64).reshape(-1, 3)
    k = case["intrinsics"]
    kmat = np.array([[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]])
    centre = xyz.mean(axis=0)
    shifted = np.ascontiguousarray(xyz - centre)
    start = np.array(o["world_from_camera"])
    times = []
    for _ in range(max(1, repeat)):
        started = time.perf_counter()
        r = start[:3, :3].T
        t = -r @ start[:3, 3] + r @ centre
        rvec, _ = cv2.Rodrigues(r)
        tvec = t.reshape(3, 1)
        pose = start
        inliers = np.flatnonzero(reprojection_errors(pose, kmat, uv, xyz) <= cfg["threshold"])
        for _ in range(10):
            rvec, tvec = cv2.solvePnPRefineLM(
                shifted[inliers], uv[inliers], kmat, None, rvec, tvec,
                (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 1e-10),
            )
            refit = world_from_camera(_rodrigues(rvec), tvec, centre)
            more = np.flatnonzero(reprojection_errors(refit, kmat, uv, xyz) <= cfg["threshold"])
            if len(more) < len(inliers):
                break
            changed = not np.array_equal(more, inliers)
            pose, inliers = refit, more
            if not changed:
                break
        times.append((time.perf_counter() - started) * 1e3)
    return {"time_ms": o["time_ms"] + statistics.median(times), **score(case, pose, kmat, uv, xyz, cfg)}


def pct(values: list[float], p: float) -> float | None:
    if not values:
        return None
    values = sorted(values)
    return values[round((len(values) - 1) * p)]


def summarise(results: list[dict]) -> dict:
    n = len(results)
    ok = [r for r in results if r["solved"]]
    rot = [r["error_deg"] for r in ok]
    trans = [r["error_m"] * 100.0 for r in ok]
    times = [r["time_ms"] for r in results if r.get("time_ms") is not None]
    within = sum(1 for r in ok if r["error_m"] <= RECALL[0] and r["error_deg"] <= RECALL[1])
    return {
        "cases": n,
        "success_rate": len(ok) / n if n else None,
        "recall_5cm_5deg": within / n if n else None,
        "rotation_error_deg": {"median": pct(rot, 0.5), "p90": pct(rot, 0.9)},
        "translation_error_cm": {"median": pct(trans, 0.5), "p90": pct(trans, 0.9)},
        "inliers_median": pct([r["inliers"] for r in ok], 0.5),
        "time_ms": {"median": pct(times, 0.5), "p90": pct(times, 0.9)},
    }


def _loadavg() -> list[float] | None:
    try:
        return [float(v) for v in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return None


def fmt(v, digits=2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def table(summary: dict, names: list[str]) -> str:
    lines = []
    header = (
        f"{'solver':22} {'ok %':>6} {'<5cm5°':>7} {'rot° p50':>9} {'p90':>7} {'cm p50':>8} {'p90':>7} "
        f"{'inl p50':>8} {'ms p50':>8} {'p90':>8}"
    )
    for group, per_solver in summary.items():
        any_row = next(iter(per_solver.values()))
        lines.append(f"\n## {group} ({any_row['cases']} cases)")
        lines.append(header)
        for name in names:
            s = per_solver.get(name)
            if s is None:
                continue
            lines.append(
                f"{name:22} {fmt(100 * s['success_rate'], 0):>6} {fmt(100 * s['recall_5cm_5deg'], 0):>7} "
                f"{fmt(s['rotation_error_deg']['median'], 3):>9} {fmt(s['rotation_error_deg']['p90'], 3):>7} "
                f"{fmt(s['translation_error_cm']['median']):>8} {fmt(s['translation_error_cm']['p90']):>7} "
                f"{fmt(s['inliers_median'], 0):>8} {fmt(s['time_ms']['median']):>8} {fmt(s['time_ms']['p90']):>8}"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dump", type=Path, help="JSON written by `bench correspondences`")
    parser.add_argument("--name", help="results go to bench/results/pnp-NAME.json (default: the dump's stem)")
    parser.add_argument("--out", type=Path, help="write the results here instead")
    parser.add_argument("--repeat", type=int, default=5, help="timed calls per solver and case (median)")
    parser.add_argument("--solvers", help="comma-separated subset (default: all)")
    parser.add_argument("--groups", help="comma-separated subset of case groups (default: all)")
    parser.add_argument("--no-centre", action="store_true", help="do not centre the world points")
    args = parser.parse_args(argv)

    cv2.setNumThreads(1)
    dump = json.loads(args.dump.read_text())
    lc = dump["localize_config"]
    cfg = {
        "threshold": float(lc["pnp"]["reprojection_threshold_px"]),
        "iterations": int(lc["pnp"]["iterations"]),
        "confidence": float(lc["pnp"]["confidence"]),
        "min_inliers": int(lc["pnp"]["min_inliers"]),
        "min_matches": int(lc["min_matches"]),
    }
    available = solvers()
    wanted = args.solvers.split(",") if args.solvers else list(available)
    unknown = [s for s in wanted if s not in available and s not in OURS]
    if unknown:
        parser.error(f"unknown solvers {unknown}; known: {[*OURS, *available]}")
    cases = dump["cases"]
    if args.groups:
        keep = set(args.groups.split(","))
        cases = [c for c in cases if c["group"] in keep]

    names = ["ours", *(s for s in wanted if s not in OURS)]
    if not args.solvers or "ours+lo-converged" in wanted:
        names.insert(1, "ours+lo-converged")
    skipped = {s: "not installed" for s in names if s not in OURS and available[s][0] is None}
    names = [s for s in names if s not in skipped]
    per_case = []
    for i, case in enumerate(cases):
        row = {"name": case["name"], "group": case["group"], "count": case["count"], "truth_inliers": case["truth_inliers"]}
        row["ours"] = ours(case, cfg)
        if "ours+lo-converged" in names:
            row["ours+lo-converged"] = ours_lo_converged(case, cfg, args.repeat)
        for s in (n for n in names if n not in OURS):
            row[s] = run_case(case, available[s][0], cfg, args.repeat, not args.no_centre)
        per_case.append(row)
        print(f"[{i + 1}/{len(cases)}] {case['name']}", file=sys.stderr, flush=True)

    groups: dict[str, list[dict]] = {}
    for row in per_case:
        groups.setdefault(row["group"], []).append(row)
    summary = {g: {s: summarise([r[s] for r in rows]) for s in names} for g, rows in groups.items()}
    print(table(summary, names))

    name = args.name or args.dump.stem
    out = args.out or ROOT / "bench" / "results" / f"pnp-{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    report = {
        "benchmark": "pnp",
        "name": name,
        "dump": str(args.dump),
        "source": dump.get("source"),
        "settings": {**cfg, "centred": not args.no_centre, "repeat": args.repeat, "recall": {"m": RECALL[0], "deg": RECALL[1]}},
        "machine": {"loadavg_at_end": _loadavg(), "cpus": os.cpu_count(), "dump": dump.get("machine_at_end")},
        "versions": {
            "opencv": cv2.__version__,
            "poselib": getattr(poselib, "__version__", None),
            "pycolmap": getattr(pycolmap, "__version__", None),
            "numpy": np.__version__,
        },
        "solvers": {s: OURS[s] for s in names if s in OURS} | {s: available[s][1] for s in names if s not in OURS},
        "skipped": skipped,
        "summary": summary,
        "cases": per_case,
    }
    out.write_text(json.dumps(report, indent=1))
    print(f"\nwrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

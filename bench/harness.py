"""What the benchmarks share: the Rust service started on a fresh database, a keyframe set and a
model set up in it over HTTP, query datasets, seeded priors, pose errors and the accuracy
summary (bench/accuracy, bench/latency, bench/peer)."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import tarfile
import time
import zlib
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_status(pid, key):
    """A /proc/PID/status value in MiB (VmHWM, VmRSS), or None."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def descendants(pid):
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            kids = [
                int(c)
                for t in os.listdir(f"/proc/{p}/task")
                for c in Path(f"/proc/{p}/task/{t}/children").read_text().split()
            ]
        except OSError:
            kids = []
        out += kids
        todo += kids
    return out


def cpu_seconds(pids):
    total = 0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])  # utime, stime
        except OSError:
            pass
    return total / os.sysconf("SC_CLK_TCK")


def pose_error(answer, truth):
    """(position error m, rotation error deg) of an answer's pose."""
    p, o = answer["pose"]["position"], answer["pose"]["orientation"]
    q = np.array([o["qw"], o["qx"], o["qy"], o["qz"]])
    dp = float(np.linalg.norm(np.array([p["x"], p["y"], p["z"]]) - truth["position"]))
    dot = min(1.0, abs(float(q @ np.asarray(truth["orientation"])) / np.linalg.norm(q)))
    return dp, math.degrees(2 * math.acos(dot))


def quat_multiply(a, b):
    """The Hamilton product a * b of quaternions (w, x, y, z)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def seeded_prior(truth, name, metres, degrees, seed):
    """The prior of the photo ``name``: its true pose (``truth``: position, unit orientation
    (qw, qx, qy, qz), world_from_camera) with the camera centre moved by exactly ``metres`` in a
    random direction (uniform on the sphere) and the orientation turned by exactly ``degrees``
    about a random axis, composed on the right (``q_prior = q_true * q(axis, degrees)``: the
    axis is in the camera frame, so the angle between the two orientations is ``degrees``).

    The draw depends on (``seed``, ``name``) only, not on the order or number of photos, so every
    benchmark that draws a prior for the same photo with the same seed sends the same one. The
    answer is the localize request's ``prior`` field (JSON-ready)."""
    rng = np.random.default_rng([int(seed), zlib.crc32(name.encode("utf-8"))])
    direction = rng.standard_normal(3)
    direction /= np.linalg.norm(direction)
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    half = math.radians(degrees) / 2.0
    turn = np.concatenate([[math.cos(half)], math.sin(half) * axis])
    q = quat_multiply(np.asarray(truth["orientation"], float), turn)
    q /= np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    position = np.asarray(truth["position"], float) + metres * direction
    return {
        "position": dict(zip("xyz", position.tolist(), strict=True)),
        "orientation": dict(zip(("qw", "qx", "qy", "qz"), q.tolist(), strict=True)),
    }


def pose_apart(a, b, key="pose"):
    pa, pb = a[key]["position"], b[key]["position"]
    qa = np.array([a[key]["orientation"][c] for c in ("qw", "qx", "qy", "qz")])
    qb = np.array([b[key]["orientation"][c] for c in ("qw", "qx", "qy", "qz")])
    dp = math.dist((pa["x"], pa["y"], pa["z"]), (pb["x"], pb["y"], pb["z"]))
    return dp, math.degrees(2 * math.acos(min(1.0, abs(float(qa @ qb)))))


class Service:
    def __init__(self, name, base, process, log):
        self.name, self.base, self.process, self.log = name, base, process, log

    def pids(self):
        return [self.process.pid] + descendants(self.process.pid)

    def wait_healthy(self, timeout=120.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(
                    f"{self.name} exited ({self.process.returncode}); see {self.log}:\n"
                    + Path(self.log).read_text()[-3000:]
                )
            try:
                if httpx.get(self.base + "/healthz", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.05)
        raise RuntimeError(f"{self.name} did not answer /healthz within {timeout} s; see {self.log}")

    def wait_idle(self, timeout=60.0):
        """Until its processes stop using CPU (work left over from a load test finishes)."""
        deadline = time.monotonic() + timeout
        last = cpu_seconds(self.pids())
        while time.monotonic() < deadline:
            time.sleep(0.25)
            now = cpu_seconds(self.pids())
            if now - last < 0.02:
                return
            last = now

    def stop(self):
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def start_rust(binary, tmp, cpu_workers=None, env=None):
    """``bimloc serve`` on a free loopback port with a fresh database in ``tmp``; ``cpu_workers``
    unset leaves the service's default (one per core); ``env`` adds variables to its environment."""
    port = free_port()
    env = {**os.environ, **(env or {})}
    env.setdefault("ORT_DYLIB_PATH", str(ROOT / ".ort" / "lib" / "libonnxruntime.so"))
    (tmp / "work").mkdir(exist_ok=True)
    command = [
        str(binary),
        "serve",
        "--bind",
        f"127.0.0.1:{port}",
        "--db",
        str(tmp / "bimloc.db"),
        "--work-dir",
        str(tmp / "work"),
    ]
    if cpu_workers is not None:
        command += ["--cpu-workers", str(cpu_workers)]
    log = tmp / "rust.log"
    with open(log, "wb") as out:  # the child keeps its own descriptor
        process = subprocess.Popen(
            command, env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
        )
    service = Service("rust", f"http://127.0.0.1:{port}", process, log)
    service.command = command
    service.wait_healthy()
    return service


def tar_of(path, tmp):
    if path.is_file():
        return path
    archive = tmp / "keyframes.tar"
    with tarfile.open(archive, "w") as tar:
        # A pipeline output directory holds its query set as queries/: not keyframes.
        tar.add(path, arcname="set", filter=lambda t: None if t.name.startswith("set/queries") else t)
    return archive


def set_up_rust(rust, keyframes, model, tmp, project, features=None):
    """Creates ``project``, imports ``keyframes`` (with the multipart text field ``features``
    beside ``archive`` when given: `orb` or `sift`) and uploads ``model`` unless it is None.
    Returns (import numbers, the model's answer or {})."""
    client = httpx.Client(base_url=rust.base, timeout=3600)
    res = client.post("/v1/projects", json={"name": project, "id": project})
    res.raise_for_status()
    imported = import_keyframes(client, project, keyframes, tmp, {"features": features} if features else None)
    if features:
        imported["features"] = features
    if model is None:
        return imported, {}
    with open(model, "rb") as f:
        res = client.put(f"/v1/projects/{project}/model", files={"model": (Path(model).name, f)})
    if res.status_code != 200:
        raise RuntimeError(f"model refused: {res.status_code} {res.text}")
    return imported, res.json()


def append_keyframes(rust, project, keyframes, tmp):
    """Adds the dataset ``keyframes`` (a capture) to the project's keyframe set (``mode=append``);
    the import numbers."""
    client = httpx.Client(base_url=rust.base, timeout=3600)
    return import_keyframes(client, project, keyframes, tmp, {"mode": "append"})


def import_keyframes(client, project, keyframes, tmp, fields):
    """``POST .../keyframes`` of the dataset directory as a tar archive with the text ``fields``,
    then the job until it ends; the import numbers."""
    archive = tar_of(keyframes, tmp)
    started = time.perf_counter()
    while True:
        with open(archive, "rb") as f:
            res = client.post(
                f"/v1/projects/{project}/keyframes", files={"archive": (archive.name, f)}, data=fields
            )
        if res.status_code != 503:
            break
        # Busy (every CPU worker taken, e.g. under the soak's load): as a client should.
        time.sleep(float(res.headers.get("retry-after", 1)))
    if res.status_code != 202:
        raise RuntimeError(f"import refused: {res.status_code} {res.text}")
    job_id = res.json()["id"]
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] == "succeeded":
            break
        if job["status"] == "failed":
            raise RuntimeError(f"import failed: {job}")
        time.sleep(0.02)
    wall = time.perf_counter() - started
    result = job["result"]
    n = int(result["keyframes"])
    return {
        "keyframes": n,
        "archive_bytes": archive.stat().st_size,
        "client_seconds": wall,
        "server_seconds": result.get("seconds"),
        "keyframes_per_s_client": n / wall,
        "keyframes_per_s_server": n / result["seconds"] if result.get("seconds") else None,
        "job_result": result,
    }


def default_binary():
    target = Path(os.environ.get("CARGO_TARGET_DIR") or ROOT / "target")
    for candidate in (
        os.environ.get("BIMLOC_BIN"),
        target / "release" / "bimloc",
        target / "debug" / "bimloc",
    ):
        if candidate and Path(candidate).is_file():
            return Path(candidate)
    raise SystemExit("no bimloc binary: build one (cargo build --release --bin bimloc) or pass --bin")


# -- query datasets and the accuracy summary (bench/accuracy, bench/peer) ----------------------

RECALLS = ((0.05, 5.0), (0.25, 2.0), (1.0, 10.0))
# A photo answered `refined: true` further than this from the truth is a false accept: the
# answer claims a precise pose it does not have.
FALSE_ACCEPT_M, FALSE_ACCEPT_DEG = 0.25, 5.0


def truth_of(row):
    """A poses.csv row's world_from_camera, as pose_error takes it (unit quaternion)."""
    q = [float(row[k]) for k in ("qw", "qx", "qy", "qz")]
    norm = sum(c * c for c in q) ** 0.5
    return {"position": [float(row[k]) for k in "xyz"], "orientation": [c / norm for c in q]}


def image_in(dataset, name):
    """rgb/<name>.png|.jpg|.jpeg of a dataset directory, or None."""
    for ext in (".png", ".jpg", ".jpeg"):
        if (dataset / "rgb" / f"{name}{ext}").exists():
            return dataset / "rgb" / f"{name}{ext}"
    return None


def intrinsics_of(row, camera):
    """A row's intrinsics: its own fx, fy, cx, cy columns, else the manifest camera's."""
    return {k: float(row[k]) if row.get(k) else float(camera[k]) for k in ("fx", "fy", "cx", "cy")}


def read_queries(queries):
    """(manifest, photos) of a dataset directory of role `queries`: name, image, intrinsics,
    truth and space of each row of poses.csv."""
    manifest = json.loads((queries / "manifest.json").read_text())
    if manifest.get("role") != "queries":
        sys.exit(f"{queries}: manifest role is {manifest.get('role')!r}, not 'queries'")
    rows = []
    with open(queries / "poses.csv", newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            image = image_in(queries, row["name"])
            if image is None:
                sys.exit(f"{queries}: no rgb image for {row['name']}")
            rows.append(
                {
                    "name": row["name"],
                    "image": image,
                    "intrinsics": intrinsics_of(row, manifest["camera"]),
                    "truth": truth_of(row),
                    "space": row.get("space"),
                }
            )
    return manifest, rows


def read_controls(keyframes, count):
    """``count`` keyframe images (evenly spread) as photos: a control that must refine to
    millimetres, reported apart from the queries."""
    if count <= 0:
        return []
    camera = json.loads((keyframes / "manifest.json").read_text())["camera"]
    with open(keyframes / "poses.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    picked = rows[:: max(1, len(rows) // count)][:count]
    return [
        {
            "name": row["name"],
            "image": image_in(keyframes, row["name"]),
            "intrinsics": intrinsics_of(row, camera),
            "truth": truth_of(row),
            "space": None,
            "control": True,
        }
        for row in picked
    ]


def summarize(errors, count):
    """Medians, means and recalls over ``count`` queries; ``errors`` (m, deg) may be shorter
    (the missing ones count as misses in the recalls)."""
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


def is_false_accept(row):
    return row["refined"] and (row["error_m"] > FALSE_ACCEPT_M or row["error_deg"] > FALSE_ACCEPT_DEG)


def accuracy_summary(rows):
    """What bench/accuracy and bench/peer both report over their query rows (each with
    `refined`, `reason`, `error_m`, `error_deg`, `coarse_error_m`, `coarse_error_deg`): the
    coarse pose's and the answer's errors and recalls, the refined share and the refined
    answers' errors, the reasons of the rest, and the false accepts."""
    n = len(rows)
    refined = [r for r in rows if r["refined"]]
    reasons = {}
    for r in rows:
        if not r["refined"]:
            reasons[r["reason"] or "unknown"] = reasons.get(r["reason"] or "unknown", 0) + 1
    false = [r for r in refined if is_false_accept(r)]
    return {
        "coarse": summarize([(r["coarse_error_m"], r["coarse_error_deg"]) for r in rows], n),
        "answer": summarize([(r["error_m"], r["error_deg"]) for r in rows], n),
        "refined_only": summarize([(r["error_m"], r["error_deg"]) for r in refined], n),
        "refined_count": len(refined),
        "refined_share": len(refined) / n if n else 0.0,
        "failure_reasons": reasons,
        "false_accepts": {
            "threshold_m": FALSE_ACCEPT_M,
            "threshold_deg": FALSE_ACCEPT_DEG,
            "count": len(false),
            "photos": [
                {
                    "name": r["name"],
                    "error_m": r["error_m"],
                    "error_deg": r["error_deg"],
                    "inliers": r.get("inliers"),
                }
                for r in false
            ],
        },
    }


def summary_lines(result, coarse_label):
    """The printed table of an accuracy summary (bench/accuracy, bench/peer)."""

    def row(label, s):
        if not s.get("count"):
            return f"| {label} | - | - | - | - | - | - | - |"
        r = s["recall"]
        errors = f"{s['median_m']:.3f} | {s['mean_m']:.3f} | {s['median_deg']:.2f} | {s['mean_deg']:.2f}"
        recalls = " | ".join(f"{100 * r[k]:.0f} %" for k in ("0.05m_5deg", "0.25m_2deg", "1m_10deg"))
        return f"| {label} | {errors} | {recalls} |"

    ro = result["refined_only"]
    fa = result["false_accepts"]
    refined_median = (
        f"median {ro['median_m']:.3f} m / {ro['median_deg']:.2f} deg" if ro.get("count") else "none refined"
    )
    named = ", ".join(f"{p['name']} ({p['error_m']:.2f} m, {p['error_deg']:.1f} deg)" for p in fa["photos"])
    return [
        "| stage | median m | mean m | median deg | mean deg"
        " | R(5 cm, 5 deg) | R(25 cm, 2 deg) | R(1 m, 10 deg) |",
        "|---|---|---|---|---|---|---|---|",
        row(coarse_label, result["coarse"]),
        row("answer (refined, else coarse)", result["answer"]),
        row("refined only", result["refined_only"]),
        f"refined: {result['refined_count']} of {result['queries']['count']}"
        f" ({100 * result['refined_share']:.0f} %), {refined_median};"
        f" not refined: {result['failure_reasons'] or 'none'}",
        f"false accepts (refined, > {fa['threshold_m'] * 100:g} cm or > {fa['threshold_deg']:g} deg):"
        f" {fa['count']}" + (f": {named}" if named else ""),
    ]


def machine_load():
    return {"nproc": os.cpu_count(), "load_avg": list(os.getloadavg())}

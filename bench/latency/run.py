"""Latency and throughput of the Rust service against a comparator, on one machine, in one run:
the peer (bench/peer: the opencv-python + PoseLib script a user would write instead, behind
FastAPI) or the Python twin (bench/python_twin: the service's algorithm as of commit fcc46cd,
ported line by line and frozen there).

    .venv-bench/bin/python bench/latency/run.py KEYFRAMES QUERIES MODEL.onnx --name NAME
    .venv-bench/bin/python bench/latency/run.py out/institute-demo out/institute-demo/queries \\
        out/models/institute-cpu/posenet-cpu-mobilenet_v3_small-128-bauto.onnx --name institute
    .venv-bench/bin/python bench/latency/run.py demo/keyframes demo/queries --against peer \\
        --prior-m 0.5 --prior-deg 10 --features orb --name fzk-demo-peer-orb
    .venv-bench/bin/python bench/latency/run.py --smoke          # the demo against the peer, seconds

KEYFRAMES is a keyframe dataset (docs/dataset-format.md; a directory or a .tar/.tar.gz/.zip; the
peer needs a directory), QUERIES a dataset directory of role `queries` (its photos, intrinsics and
true poses), MODEL a posenet-v1 ONNX file (optional when every photo has a prior). The run:

1. starts `bimloc serve` (--bin; a fresh database and work dir in a temporary directory,
   --cpu-workers = the highest concurrency measured, so that load tests queue instead of
   answering 503 `busy`), creates a project, imports KEYFRAMES over HTTP (POST .../keyframes,
   with `features` when --features is given; polling the job: keyframes/s) and uploads MODEL;
2. starts the comparators of --against (default `twin`): the twin on a copy of the database
   (SQLite backup; uvicorn with --twin-workers worker processes, default one per core), the
   peer on KEYFRAMES (bench/peer/serve.py, uvicorn with --peer-workers processes, default 2,
   features of --features, default orb);
3. localizes every photo on every service, alternating between them photo by photo
   (--repeats times): client latency p50/p95/p99, the answers' timings_ms per stage,
   refined/failed counts and the refined share, accuracy against the true poses, and (with the
   twin) how far its poses are from the service's;
4. runs `wrk` at each --concurrency for --duration seconds on every service, alternating,
   cycling through the query photos: requests/s and latency percentiles;
5. reads peak RSS (VmHWM; the comparators' summed over their worker processes), and writes
   bench/results/latency-NAME.json and a table on stdout.

Photos carry no prior (PoseNet gives the coarse pose) unless --prior-m/--prior-deg gives every
photo the seeded prior of bench/accuracy and bench/peer (harness.seeded_prior); the peer has no
PoseNet and needs one. --keyframe-photos N also sends N keyframe images (evenly spaced) as
photos; with --keyframe-prior-offset M (and no --prior-m) they carry a prior M metres and 10
degrees off their true pose. --smoke uses demo/ against the peer: 3 queries and 3 keyframe photos,
all with a seeded prior 0.3 m / 10 deg off, --png, 2-second load tests and --repeats 1.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from harness import (  # bench/harness.py, shared with bench/accuracy
    ROOT,
    Service,
    default_binary,
    descendants,
    free_port,
    pose_apart,
    pose_error,
    proc_status,
    seeded_prior,
    set_up_rust,
    start_rust,
)

TWIN_DIR = ROOT / "bench" / "python_twin"
PEER_DIR = ROOT / "bench" / "peer"
COMPARATORS = ("twin", "peer")
STAGES = ("decode", "coarse", "features", "retrieval", "matching", "pnp", "total")


# --- small helpers --------------------------------------------------------------------------


def percentiles(values):
    """p50/p95/p99 (nearest rank on the sorted values), mean and count; None when empty."""
    if not values:
        return None
    v = np.sort(np.asarray(values, dtype=float))
    pick = lambda p: float(v[min(len(v) - 1, max(0, math.ceil(p / 100 * len(v)) - 1))])  # noqa: E731
    return {
        "p50": pick(50),
        "p95": pick(95),
        "p99": pick(99),
        "mean": float(v.mean()),
        "max": float(v[-1]),
        "n": len(v),
    }


def machine():
    cpu = next(
        (
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        ),
        platform.processor(),
    )
    mem = next(
        (
            int(line.split()[1])
            for line in Path("/proc/meminfo").read_text().splitlines()
            if line.startswith("MemTotal")
        ),
        0,
    )
    import cv2
    import onnxruntime

    return {
        "nproc": os.cpu_count(),
        "usable_cpus": len(os.sched_getaffinity(0)),
        "cpu_model": cpu,
        "mem_total_gib": round(mem / 2**20, 1),
        "loadavg_at_start": list(os.getloadavg()),
        "kernel": platform.release(),
        "python": platform.python_version(),
        "opencv_python": cv2.__version__,
        "onnxruntime_python": onnxruntime.__version__,
        "numpy": np.__version__,
    }


# --- photos ---------------------------------------------------------------------------------


def read_dataset(path):
    """(manifest, rows of poses.csv) of a dataset directory."""
    manifest = json.loads((path / "manifest.json").read_text())
    with open(path / "poses.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return manifest, rows


def image_of(path, name):
    for ext in (".png", ".jpg", ".jpeg"):
        if (path / "rgb" / (name + ext)).exists():
            return path / "rgb" / (name + ext)
    raise FileNotFoundError(f"{path}/rgb/{name}.(png|jpg)")


def rotate_about(q, axis, degrees):
    """q * rotation(axis, degrees), quaternions (w, x, y, z)."""
    h = math.radians(degrees) / 2
    ax = np.asarray(axis, float) / np.linalg.norm(axis)
    w2, (x2, y2, z2) = math.cos(h), ax * math.sin(h)
    w1, x1, y1, z1 = q
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def photos_of(path, group, limit=None, every=None, prior_offset=None, prior=None):
    """Photos of a dataset directory: name, file, intrinsics, true pose, optional prior: with
    ``prior`` (metres, degrees, seed), harness.seeded_prior's (as bench/accuracy and bench/peer
    draw it), else with ``prior_offset`` M, M metres along (1, 1, 0) and 10 degrees off."""
    manifest, rows = read_dataset(path)
    cam = manifest["camera"]
    if every:
        rows = [rows[(i * len(rows)) // every] for i in range(min(every, len(rows)))]
    if limit:
        rows = rows[:limit]
    out = []
    for r in rows:
        k = {key: float(r[key]) if r.get(key) else float(cam[key]) for key in ("fx", "fy", "cx", "cy")}
        position = np.array([float(r[c]) for c in ("x", "y", "z")])
        q = np.array([float(r[c]) for c in ("qw", "qx", "qy", "qz")])
        photo = {
            "name": r["name"],
            "group": group,
            "file": str(image_of(path, r["name"])),
            "intrinsics": k,
            "truth": {"position": position.tolist(), "orientation": (q / np.linalg.norm(q)).tolist()},
            "prior": None,
        }
        if prior is not None:
            photo["prior"] = seeded_prior(photo["truth"], r["name"], *prior)
        elif prior_offset is not None:
            off = position + prior_offset * np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0)
            qp = rotate_about(q / np.linalg.norm(q), [0.0, 1.0, 0.2], 10.0)
            photo["prior"] = {
                "position": dict(zip("xyz", off.tolist(), strict=False)),
                "orientation": dict(zip(("qw", "qx", "qy", "qz"), qp.tolist(), strict=False)),
            }
        out.append(photo)
    return out


def as_png(photos, folder):
    """Re-encodes the JPEG photos losslessly as PNG in `folder` (EXIF orientation kept as stored:
    the demo's photos have none)."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for photo in photos:
        if not photo["file"].endswith(".png"):
            path = folder / f"{photo['group']}-{photo['name']}.png"
            image = cv2.imread(photo["file"], cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
            cv2.imwrite(str(path), image)
            photo["file"] = str(path)


def multipart(photo, boundary):
    """The localize request's body: `image`, `intrinsics` and (when set) `prior`."""
    data = Path(photo["file"]).read_bytes()
    kind = "image/png" if photo["file"].endswith(".png") else "image/jpeg"
    parts = [
        (
            f'Content-Disposition: form-data; name="image"; filename="{Path(photo["file"]).name}"\r\n'
            f"Content-Type: {kind}\r\n\r\n"
        ).encode()
        + data,
        b'Content-Disposition: form-data; name="intrinsics"\r\n\r\n'
        + json.dumps(photo["intrinsics"]).encode(),
    ]
    if photo["prior"] is not None:
        parts.append(
            b'Content-Disposition: form-data; name="prior"\r\n\r\n' + json.dumps(photo["prior"]).encode()
        )
    sep = f"--{boundary}\r\n".encode()
    return b"".join(sep + p + b"\r\n" for p in parts) + f"--{boundary}--\r\n".encode()


# --- the services ---------------------------------------------------------------------------


def start_twin(db, tmp, workers, pnp):
    env = dict(os.environ, BIMLOC_TWIN_DB=str(db), BIMLOC_TWIN_PNP=pnp)
    # Every worker has loaded the keyframes and the model (BIMLOC_TWIN_PRELOAD) when it says so.
    return start_uvicorn("twin", "twin:app", TWIN_DIR, env, tmp, workers, timeout=120)


def start_peer(keyframes, features, tmp, workers):
    """bench/peer/serve.py under uvicorn with ``workers`` worker processes, each of which has
    extracted the keyframes' features when it reports its start-up complete."""
    env = dict(os.environ, BIMLOC_PEER_KEYFRAMES=str(keyframes), BIMLOC_PEER_FEATURES=features)
    return start_uvicorn("peer", "serve:app", PEER_DIR, env, tmp, workers, timeout=600)


def start_uvicorn(name, app, app_dir, env, tmp, workers, timeout):
    """``app`` (module:attribute in ``app_dir``) under uvicorn with ``workers`` worker processes
    on a free loopback port, once it answers /healthz and every worker has reported its start-up
    complete (within ``timeout`` seconds)."""
    port = free_port()
    command = [sys.executable, "-m", "uvicorn", app, "--app-dir", str(app_dir)]
    command += ["--host", "127.0.0.1", "--port", str(port), "--workers", str(workers)]
    log = tmp / f"{name}.log"
    with open(log, "wb") as out:  # the child keeps its own descriptor
        process = subprocess.Popen(
            command, env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
        )
    service = Service(name, f"http://127.0.0.1:{port}", process, log)
    service.command = command
    service.wait_healthy(timeout=timeout)
    deadline = time.monotonic() + timeout
    while Path(log).read_text().count("Application startup complete") < workers:
        if time.monotonic() > deadline or process.poll() is not None:
            raise RuntimeError(f"the {name}'s workers did not all start; see {log}")
        time.sleep(0.1)
    return service


def copy_db(src, dst):
    with sqlite3.connect(src) as s, sqlite3.connect(dst) as d:
        s.backup(d)


# --- measurements ---------------------------------------------------------------------------


def localize(client, project, body, boundary):
    started = time.perf_counter()
    res = client.post(
        f"/v1/projects/{project}/localize",
        content=body,
        headers={"content-type": f"multipart/form-data; boundary={boundary}"},
    )
    ms = (time.perf_counter() - started) * 1000
    return (
        res.status_code,
        (res.json() if res.headers.get("content-type", "").startswith("application/json") else None),
        ms,
    )


def sequential(services, photos, bodies, boundary, project, repeats, warmup):
    """Every photo on every service in turn (interleaved against drifting background load)."""
    clients = {s.name: httpx.Client(base_url=s.base, timeout=600) for s in services}
    for s in services:
        for i in range(warmup):
            localize(clients[s.name], project, bodies[i % len(bodies)], boundary)
        s.wait_idle()
    records = []
    for rep in range(repeats):
        for photo, body in zip(photos, bodies, strict=False):
            rec = {"photo": photo["name"], "group": photo["group"], "repeat": rep}
            for s in services:
                status, answer, ms = localize(clients[s.name], project, body, boundary)
                rec[s.name] = {"status": status, "client_ms": ms, "answer": answer}
            records.append(rec)
    return records


def summarize(records, photos, name):
    truth = {p["name"]: p["truth"] for p in photos}
    ok = [r[name] for r in records if r[name]["status"] == 200]
    first = [r for r in records if r["repeat"] == 0]
    refined = [r for r in first if r[name]["status"] == 200 and r[name]["answer"]["refined"]]
    errors = [pose_error(r[name]["answer"], truth[r["photo"]]) for r in refined]
    reasons = {}
    for r in first:
        if r[name]["status"] == 200 and not r[name]["answer"]["refined"]:
            reasons[r[name]["answer"]["reason"]] = reasons.get(r[name]["answer"]["reason"], 0) + 1
    return {
        "requests": len(records),
        "http_errors": len(records) - len(ok),
        "refined_share": len(refined) / len(first) if first else 0.0,
        "client_ms": percentiles([r[name]["client_ms"] for r in records]),
        "server_ms": {st: percentiles([a["answer"]["timings_ms"].get(st, 0.0) for a in ok]) for st in STAGES},
        "photos": len(first),
        "refined": len(refined),
        "failed": len(first) - len(refined),
        "failure_reasons": reasons,
        "refined_position_error_m": percentiles([e[0] for e in errors]),
        "refined_rotation_error_deg": percentiles([e[1] for e in errors]),
    }


def agreement(records, other="twin"):
    """How far apart the service's and the twin's answers are, per photo (first repeat).
    `same_keyframes`: the same keyframes matched against, in the same order (the shortlist, then
    retrieval's). The twin is frozen at the algorithm of commit fcc46cd (bench/python_twin), so
    these numbers say how far the service has moved since, not whether the twin is broken."""
    both, coarse, same_flag, same_corr, same_kf = [], [], 0, 0, 0
    first = [
        r for r in records if r["repeat"] == 0 and r["rust"]["status"] == 200 and r[other]["status"] == 200
    ]
    for r in first:
        a, b = r["rust"]["answer"], r[other]["answer"]
        same_flag += a["refined"] == b["refined"]
        same_corr += a["correspondences"] == b["correspondences"]
        same_kf += [k.get("id") for k in a["keyframes"]] == [k.get("id") for k in b["keyframes"]]
        coarse.append(pose_apart(a, b, "coarse_pose"))
        if a["refined"] and b["refined"]:
            both.append((r["photo"],) + pose_apart(a, b) + (a["inliers"], b["inliers"]))
    return {
        "photos": len(first),
        "same_refined_flag": same_flag,
        "same_correspondences": same_corr,
        "same_keyframes": same_kf,
        "refined_by_both": len(both),
        "position_apart_m": percentiles([x[1] for x in both]),
        "rotation_apart_deg": percentiles([x[2] for x in both]),
        "coarse_position_apart_m": percentiles([x[0] for x in coarse]),
        "per_photo": [
            {
                "photo": x[0],
                "position_apart_m": x[1],
                "rotation_apart_deg": x[2],
                "inliers_rust": x[3],
                "inliers_twin": x[4],
            }
            for x in both
        ],
    }


LUA = r"""
local bodies = {}
for _, path in ipairs({%(paths)s}) do
  local f = assert(io.open(path, "rb")); bodies[#bodies + 1] = f:read("*a"); f:close()
end
local i = 0
wrk.method = "POST"
wrk.headers["Content-Type"] = "multipart/form-data; boundary=%(boundary)s"
request = function()
  i = (i %% #bodies) + 1
  return wrk.format(nil, "%(path)s", nil, bodies[i])
end
done = function(summary, latency, requests)
  local e = summary.errors
  io.write(string.format('WRK_JSON {"requests": %%d, "duration_us": %%d, '
    .. '"errors": {"connect": %%d, "read": %%d, "write": %%d, "status": %%d, "timeout": %%d}, '
    .. '"latency_us": {"min": %%f, "mean": %%f, "p50": %%f, "p95": %%f, "p99": %%f, "max": %%f}}\n',
    summary.requests, summary.duration, e.connect, e.read, e.write, e.status, e.timeout,
    latency.min, latency.mean, latency:percentile(50), latency:percentile(95),
    latency:percentile(99), latency.max))
end
"""


def load_test(service, script, concurrency, duration):
    """One wrk run; a run in which no request completed is repeated (after the service is idle
    again) with twice the duration, up to 4 times as long, so that a loaded machine still gives
    a number."""
    for factor in (1, 2, 4):
        result = wrk(service, script, concurrency, duration * factor)
        if result["requests"] > 0:
            break
        service.wait_idle()
    return result


def wrk(service, script, concurrency, duration):
    command = [
        "wrk",
        "-t",
        "1",
        "-c",
        str(concurrency),
        "-d",
        f"{max(1, round(duration))}s",
        "--timeout",
        "120s",
        "-s",
        str(script),
        service.base,
    ]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed ({done.returncode}):\n{done.stdout}{done.stderr}")
    out = done.stdout
    line = next((x for x in out.splitlines() if x.startswith("WRK_JSON ")), None)
    if line is None:
        raise RuntimeError(f"wrk printed no summary:\n{out}")
    r = json.loads(line[len("WRK_JSON ") :])
    seconds = r["duration_us"] / 1e6
    ok = r["requests"] - r["errors"]["status"]
    lat = r["latency_us"]
    return {
        "concurrency": concurrency,
        "duration_s": seconds,
        "requests": r["requests"],
        "errors": r["errors"],
        "requests_per_s": ok / seconds,
        "latency_ms": {k: lat[k] / 1000 for k in ("p50", "p95", "p99", "mean", "max")},
    }


def cmdline(pid):
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def peak_rss(service, workers_only):
    """VmHWM in MiB: of the process; for the twin, summed over the uvicorn worker processes
    (spawned by multiprocessing), with the supervisor and helpers (resource tracker) apart."""
    if not workers_only:
        pid = service.process.pid
        return {"peak_rss_mib": proc_status(pid, "VmHWM"), "rss_now_mib": proc_status(pid, "VmRSS")}
    children = descendants(service.process.pid)
    workers = [p for p in children if "spawn_main" in cmdline(p)]
    others = [p for p in children if p not in workers]
    hwm = lambda pids: [v for v in (proc_status(p, "VmHWM") for p in pids) if v is not None]  # noqa: E731
    return {
        "peak_rss_mib": sum(hwm(workers)),
        "peak_rss_mib_per_worker": hwm(workers),
        "peak_rss_mib_supervisor": proc_status(service.process.pid, "VmHWM"),
        "peak_rss_mib_helpers": sum(hwm(others)),
        "rss_now_mib": sum(proc_status(p, "VmRSS") or 0 for p in workers),
    }


# --- the report -----------------------------------------------------------------------------


def table(result):
    names = ["rust", *result["config"]["against"]]
    services = result["services"]
    imp = result["import"]
    fmt = lambda x, d=1: "-" if x is None else f"{x:.{d}f}"  # noqa: E731
    lines = [
        f"# bimloc latency: {result['name']}  ({result['machine']['nproc']} cores, "
        f"{result['machine']['cpu_model']}, load {result['machine']['loadavg_at_start'][0]:.2f} at start, "
        f"{result['machine']['loadavg_at_end'][0]:.2f} at end)",
        f"import: {imp['keyframes']} keyframes, {fmt(imp['keyframes_per_s_server'])} keyframes/s (server), "
        f"{fmt(imp['keyframes_per_s_client'])} keyframes/s (client, upload included); "
        f"features {result['config']['features'] or 'service default'}",
        f"photos: {services['rust']['sequential']['photos']} x {result['config']['repeats']}; prior "
        + (
            "{metres:g} m / {degrees:g} deg (seed {seed})".format(**result["config"]["prior"])
            if result["config"]["prior"]
            else "none (PoseNet) for the queries"
        ),
    ]
    if "twin" in services:
        lines.append(f"twin: {services['twin']['workers']} uvicorn workers, PnP {services['twin']['pnp']}")
    if "peer" in services:
        lines.append(
            f"peer: {services['peer']['workers']} uvicorn workers, features {services['peer']['features']}"
        )
    lines += [
        "",
        f"{'':26}" + "".join(f"{n:>12}" for n in names) + "".join(f"{'rust/' + n:>12}" for n in names[1:]),
    ]

    def row(label, values, d=1):
        a = values[0]
        ratios = [f"{a / b:.3f}" if a is not None and b not in (None, 0) else "-" for b in values[1:]]
        lines.append(
            f"{label:26}" + "".join(f"{fmt(v, d):>12}" for v in values) + "".join(f"{x:>12}" for x in ratios)
        )

    seq = {n: services[n]["sequential"] for n in names}
    for p in ("p50", "p95", "p99"):
        row(f"client latency {p} ms", [seq[n]["client_ms"][p] for n in names])
    for st in STAGES:
        row(
            f"  server {st} p50 ms",
            [seq[n]["server_ms"][st] and seq[n]["server_ms"][st]["p50"] for n in names],
        )
    row("refined (of photos)", [seq[n]["refined"] for n in names], 0)
    row("refined share", [seq[n]["refined_share"] for n in names], 2)
    row("failed", [seq[n]["failed"] for n in names], 0)
    for i, level in enumerate(services["rust"]["load"]):
        c = level["concurrency"]
        loads = [services[n]["load"][i] for n in names]
        row(f"c={c} requests/s", [x["requests_per_s"] for x in loads], 2)
        row(f"c={c} latency p50 ms", [x["latency_ms"]["p50"] for x in loads])
        row(f"c={c} latency p99 ms", [x["latency_ms"]["p99"] for x in loads])
    row("peak RSS MiB", [services[n]["memory"]["peak_rss_mib"] for n in names])
    ag = result.get("agreement")
    if ag:
        lines.append("")
        lines.append(
            f"agreement with the frozen twin: {ag['refined_by_both']} photos refined by both, "
            f"same refined flag on {ag['same_refined_flag']} of {ag['photos']}, same correspondences on "
            f"{ag['same_correspondences']}, same keyframes on {ag['same_keyframes']}; poses apart median "
            f"{fmt(ag['position_apart_m'] and ag['position_apart_m']['p50'], 6)} m / "
            f"{fmt(ag['rotation_apart_deg'] and ag['rotation_apart_deg']['p50'], 4)} deg, max "
            f"{fmt(ag['position_apart_m'] and ag['position_apart_m']['max'], 6)} m"
        )
    return "\n".join(lines)


def ratios(rust, other):
    """Rust over ``other``: client latency p50, throughput and load latency p50 per
    concurrency, peak RSS."""
    return {
        "latency_p50": rust["sequential"]["client_ms"]["p50"] / other["sequential"]["client_ms"]["p50"],
        "throughput": {
            str(a["concurrency"]): (
                a["requests_per_s"] / b["requests_per_s"] if b["requests_per_s"] else None
            )
            for a, b in zip(rust["load"], other["load"], strict=False)
        },
        "load_latency_p50": {
            str(a["concurrency"]): a["latency_ms"]["p50"] / b["latency_ms"]["p50"]
            for a, b in zip(rust["load"], other["load"], strict=False)
        },
        "peak_rss": (
            rust["memory"]["peak_rss_mib"] / other["memory"]["peak_rss_mib"]
            if rust["memory"]["peak_rss_mib"] and other["memory"]["peak_rss_mib"]
            else None
        ),
    }


ANSWER_KEYS = (
    "refined",
    "reason",
    "inliers",
    "correspondences",
    "keyframes",
    "pose",
    "coarse_pose",
    "timings_ms",
)


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("keyframes", nargs="?", type=Path, help="keyframe dataset (directory or archive)")
    ap.add_argument("queries", nargs="?", type=Path, help="query dataset directory (role queries)")
    ap.add_argument(
        "model", nargs="?", type=Path, help="posenet-v1 ONNX model (optional with --prior-m/--prior-deg)"
    )
    ap.add_argument("--name", help="results name: bench/results/latency-NAME.json")
    ap.add_argument("--out", type=Path, help="results file (default bench/results/latency-NAME.json)")
    ap.add_argument(
        "--bin", type=Path, help="bimloc binary (default $BIMLOC_BIN, target/release, target/debug)"
    )
    ap.add_argument("--smoke", action="store_true", help="seconds-long run on demo/, against the peer")
    ap.add_argument(
        "--against",
        help="comma-separated comparators: twin (bench/python_twin, frozen at fcc46cd; the default), "
        "peer (bench/peer, needs a prior)",
    )
    ap.add_argument(
        "--features", choices=("orb", "sift"), help="keyframe import's `features` field and the peer's kind"
    )
    ap.add_argument("--prior-m", type=float, help="send every photo a seeded prior this many metres off")
    ap.add_argument("--prior-deg", type=float, help="... and this many degrees off (harness.seeded_prior)")
    ap.add_argument("--prior-seed", type=int, default=0)
    ap.add_argument("--max-queries", type=int, help="use the first N query photos only")
    ap.add_argument("--keyframe-photos", type=int, default=0, help="also send N keyframe images as photos")
    ap.add_argument(
        "--keyframe-prior-offset",
        type=float,
        help="send keyframe photos with a prior this many metres (and 10 deg) off (without --prior-m)",
    )
    ap.add_argument("--repeats", type=int, default=3, help="sequential passes over the photos")
    ap.add_argument("--concurrency", default="1,2,4,8", help="wrk concurrency levels")
    ap.add_argument("--duration", type=int, default=20, help="seconds per wrk run")
    ap.add_argument(
        "--twin-workers", type=int, default=os.cpu_count(), help="uvicorn worker processes (default: cores)"
    )
    ap.add_argument("--twin-pnp", default="lo-ransac", choices=("lo-ransac", "opencv"))
    ap.add_argument("--peer-workers", type=int, default=2, help="the peer's uvicorn worker processes")
    ap.add_argument(
        "--png",
        action="store_true",
        help="send JPEG photos re-encoded losslessly as PNG (both services then decode the same pixels)",
    )
    ap.add_argument("--keep", action="store_true", help="keep the temporary directory (databases, logs)")
    args = ap.parse_args(argv)
    if args.smoke:
        args.keyframes = args.keyframes or ROOT / "demo/keyframes"
        args.queries = args.queries or ROOT / "demo/queries"
        args.name = args.name or "smoke"
        args.against = args.against or "peer"
        args.max_queries = args.max_queries or 3
        args.keyframe_photos = args.keyframe_photos or 3
        if args.prior_m is None and args.prior_deg is None:
            args.prior_m, args.prior_deg = 0.3, 10.0
        args.repeats, args.duration, args.png = 1, 2, True
    against = [a for a in (args.against or "twin").split(",") if a]
    if not against or any(a not in COMPARATORS for a in against) or len(set(against)) != len(against):
        ap.error(f"--against takes a comma-separated subset of {COMPARATORS}")
    with_prior = args.prior_m is not None or args.prior_deg is not None
    prior = (args.prior_m or 0.0, args.prior_deg or 0.0, args.prior_seed) if with_prior else None
    if not (args.keyframes and args.queries and (args.model or with_prior)):
        ap.error("give KEYFRAMES QUERIES MODEL (MODEL optional with --prior-m/--prior-deg), or --smoke")
    if "peer" in against and not with_prior:
        ap.error("the peer has no PoseNet: give --prior-m/--prior-deg (or --against twin)")
    if "twin" in against:
        if args.features not in (None, "orb"):
            ap.error("the twin (frozen at fcc46cd) reads ORB keyframe sets only: --features orb")
        args.features = "orb"  # whatever the service's default kind is now
    if "peer" in against and not args.keyframes.is_dir():
        ap.error("the peer reads KEYFRAMES as a directory")
    args.name = args.name or args.keyframes.name
    out = args.out or ROOT / f"bench/results/latency-{args.name}.json"
    binary = (args.bin or default_binary()).resolve()
    levels = [int(c) for c in args.concurrency.split(",")]
    project = "bench"

    facts = machine()
    photos = photos_of(args.queries, "queries", limit=args.max_queries, prior=prior)
    if args.keyframe_photos:
        kf_dir = args.keyframes if args.keyframes.is_dir() else None
        if kf_dir is None:
            ap.error("--keyframe-photos needs KEYFRAMES as a directory")
        photos += photos_of(
            kf_dir,
            "keyframes",
            every=args.keyframe_photos,
            prior_offset=args.keyframe_prior_offset,
            prior=prior,
        )
    boundary = "bimloc-bench-" + uuid.uuid4().hex
    tmp = Path(tempfile.mkdtemp(prefix="bimloc-latency-"))
    if args.png:
        as_png(photos, tmp / "photos")
    bodies = [multipart(p, boundary) for p in photos]
    services, started = [], {}
    try:
        print(f"rust: {binary}; temporary files in {tmp}", file=sys.stderr)
        rust = start_rust(binary, tmp, max(levels))
        services.append(rust)
        imported, model_info = set_up_rust(rust, args.keyframes, args.model, tmp, project, args.features)
        rust_after_import = peak_rss(rust, False)
        print(
            f"imported {imported['keyframes']} keyframes in {imported['server_seconds']:.2f} s",
            file=sys.stderr,
        )
        if "twin" in against:
            copy_db(tmp / "bimloc.db", tmp / "twin.db")
            started["twin"] = start_twin(tmp / "twin.db", tmp, args.twin_workers, args.twin_pnp)
            services.append(started["twin"])
        if "peer" in against:
            t0 = time.perf_counter()
            started["peer"] = start_peer(args.keyframes, args.features or "orb", tmp, args.peer_workers)
            started["peer"].start_seconds = time.perf_counter() - t0
            services.append(started["peer"])

        print(
            f"localizing {len(photos)} photos x {args.repeats} on {len(services)} services", file=sys.stderr
        )
        workers = max(
            [args.twin_workers if "twin" in against else 1, args.peer_workers if "peer" in against else 1]
        )
        records = sequential(
            services, photos, bodies, boundary, project, args.repeats, warmup=max(2, 2 * workers)
        )

        # Load tests: the query photos (without a prior unless --prior-m/--prior-deg), cycling.
        load_photos = [i for i, p in enumerate(photos) if p["group"] == "queries"] or list(range(len(photos)))
        paths = []
        for i in load_photos:
            path = tmp / f"body-{i}.bin"
            path.write_bytes(bodies[i])
            paths.append(path)
        script = tmp / "localize.lua"
        script.write_text(
            LUA
            % {
                "paths": ", ".join(json.dumps(str(p)) for p in paths),
                "boundary": boundary,
                "path": f"/v1/projects/{project}/localize",
            }
        )
        load = {s.name: [] for s in services}
        for c in levels:
            for s in services:
                s.wait_idle()
                print(f"wrk {s.name} c={c} {args.duration:g} s", file=sys.stderr)
                load[s.name].append(load_test(s, script, c, args.duration))
        for s in services:
            s.wait_idle()
        memory = {"rust": dict(peak_rss(rust, False), after_import=rust_after_import)}
        for name, s in started.items():
            memory[name] = peak_rss(s, True)
    finally:
        for s in services:
            s.stop()
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)

    facts["loadavg_at_end"] = list(os.getloadavg())
    result = {
        "name": args.name,
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": [sys.executable, *sys.argv] if argv is None else ["run.py", *argv],
        "machine": facts,
        "config": {
            "keyframes": str(args.keyframes),
            "queries": str(args.queries),
            "model": str(args.model) if args.model else None,
            "model_sha256": model_info.get("sha256"),
            "against": against,
            "features": args.features,
            "prior": dict(zip(("metres", "degrees", "seed"), prior, strict=True)) if prior else None,
            "photos": len(photos),
            "keyframe_photos": args.keyframe_photos,
            "keyframe_prior_offset_m": args.keyframe_prior_offset,
            "repeats": args.repeats,
            "concurrency": levels,
            "duration_s": args.duration,
            "load_test_photos": len(load_photos),
            "photos_as_png": args.png,
            "smoke": args.smoke,
        },
        "import": imported,
        "services": {
            "rust": {
                "binary": str(binary),
                "build": "debug" if "/debug/" in str(binary) else "release",
                "command": rust.command,
                "cpu_workers": max(levels),
                "onnx_threads": 1,
                "sequential": summarize(records, photos, "rust"),
                "load": load["rust"],
                "memory": memory["rust"],
            },
        },
    }
    if "twin" in started:
        result["services"]["twin"] = {
            "command": started["twin"].command,
            "workers": args.twin_workers,
            "pnp": args.twin_pnp,
            "onnx_threads": 1,
            "sequential": summarize(records, photos, "twin"),
            "load": load["twin"],
            "memory": memory["twin"],
        }
        result["agreement"] = agreement(records, "twin")
    if "peer" in started:
        result["services"]["peer"] = {
            "command": started["peer"].command,
            "workers": args.peer_workers,
            "features": args.features or "orb",
            "start_seconds": started["peer"].start_seconds,
            "sequential": summarize(records, photos, "peer"),
            "load": load["peer"],
            "memory": memory["peer"],
        }
    result["ratios"] = {
        name: ratios(result["services"]["rust"], result["services"][name]) for name in started
    }
    result["photos"] = [
        {
            "photo": r["photo"],
            "group": r["group"],
            "repeat": r["repeat"],
            **{
                s: {
                    "status": r[s]["status"],
                    "client_ms": r[s]["client_ms"],
                    **(
                        {k: r[s]["answer"].get(k) for k in ANSWER_KEYS}
                        if r[s]["answer"] and r[s]["status"] == 200
                        else {"error": r[s]["answer"]}
                    ),
                }
                for s in ("rust", *started)
            },
        }
        for r in records
    ]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(table(result))
    print(f"\nwritten {out}")
    return result


if __name__ == "__main__":
    main()

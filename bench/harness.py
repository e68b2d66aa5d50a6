"""What the benchmarks share: the Rust service started on a fresh database, a keyframe set and a
model set up in it over HTTP, and pose errors (bench/accuracy, bench/latency)."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import tarfile
import time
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


def start_rust(binary, tmp, cpu_workers=None):
    """``bimloc serve`` on a free loopback port with a fresh database in ``tmp``; ``cpu_workers``
    unset leaves the service's default (one per core)."""
    port = free_port()
    env = dict(os.environ)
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


def set_up_rust(rust, keyframes, model, tmp, project):
    client = httpx.Client(base_url=rust.base, timeout=3600)
    res = client.post("/v1/projects", json={"name": project, "id": project})
    res.raise_for_status()
    archive = tar_of(keyframes, tmp)
    started = time.perf_counter()
    with open(archive, "rb") as f:
        res = client.post(f"/v1/projects/{project}/keyframes", files={"archive": (archive.name, f)})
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
    imported = {
        "keyframes": n,
        "archive_bytes": archive.stat().st_size,
        "client_seconds": wall,
        "server_seconds": result.get("seconds"),
        "keyframes_per_s_client": n / wall,
        "keyframes_per_s_server": n / result["seconds"] if result.get("seconds") else None,
        "job_result": result,
    }
    with open(model, "rb") as f:
        res = client.put(f"/v1/projects/{project}/model", files={"model": (Path(model).name, f)})
    if res.status_code != 200:
        raise RuntimeError(f"model refused: {res.status_code} {res.text}")
    return imported, res.json()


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

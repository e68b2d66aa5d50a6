"""Soak under hostile clients (issue 15): the checks of "what must hold", then mixed load for N
minutes against one `bimloc serve`, reporting errors by status, RSS over time and /healthz
latency. Not a test: it takes minutes and reports numbers.

    nice .venv-bench/bin/python bench/soak/run.py --minutes 10
    nice .venv-bench/bin/python bench/soak/run.py --minutes 1 --skip-checks --name quick

It starts the service (--bin, default the newest build under CARGO_TARGET_DIR; a fresh database
and work dir in a temporary directory; --cpu-workers 3 by default: one per localize client and
one for the imports, which otherwise would rarely find a worker free) and runs, in order:

1. `slow`: 5000 connections that send half a request line and stop. /healthz latency while they
   are open, when the service has closed them all, RSS before and after.
2. `big_png`: four concurrent 8000 x 8000 PNGs (a few hundred KB each) sent to localize: their
   statuses and codes, peak RSS (sampled every 10 ms) during them.
3. `projects`: three projects each imported (demo/keyframes), localized and deleted
   (bench/memory/run.py's steps): RSS before the first import (cold, and warm after a first such
   project), after each step, peak, after the last delete.
4. `soak`: for --minutes, at once: two localize clients (demo query photos, half stored; every
   tenth a truncated JPEG; after a 503 they wait its Retry-After), an import/localize/delete
   cycle on throw-away projects (an import refused 503 is sent again after its Retry-After), slow
   clients (bursts of half request lines and silent connections, a few hundred open at a time),
   and /healthz every 0.5 s. Errors by route kind and status, RSS every 5 s.

Writes bench/results/soak-NAME.json (default NAME: Nmin). "What must hold": 0 answers >= 500
other than 503 with Retry-After; RSS flat (the last minute's mean within 10 % of the second's).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
import statistics
import struct
import sys
import tempfile
import threading
import time
from collections import Counter
import zlib
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import harness  # noqa: E402
from memory import run as memory_run  # noqa: E402

ROOT = harness.ROOT
DEMO = ROOT / "demo"


def rss(service):
    return harness.proc_status(service.process.pid, "VmRSS")


def healthz_ms(base):
    started = time.perf_counter()
    try:
        status = httpx.get(base + "/healthz", timeout=30).status_code
    except httpx.HTTPError:
        status = None
    return status, (time.perf_counter() - started) * 1e3


def half_request(port, payload=b"GET /healthz HT"):
    s = socket.socket()
    s.setblocking(True)
    s.settimeout(5)
    s.connect(("127.0.0.1", port))
    if payload:
        s.sendall(payload)
    s.setblocking(False)
    return s


def is_closed(s):
    """Whether the service closed the socket (reading whatever it sent first)."""
    while True:
        try:
            data = s.recv(4096)
        except BlockingIOError:
            return False
        except OSError:
            return True
        if not data:
            return True


def check_slow(service, port, count, header_timeout):
    before = rss(service)
    started = time.monotonic()
    opened = [half_request(port) for _ in range(count)]
    open_s = time.monotonic() - started
    health = [healthz_ms(service.base) for _ in range(5)]
    peak = rss(service)
    deadline = time.monotonic() + header_timeout * 3 + 10
    all_closed_after = None
    while time.monotonic() < deadline:
        if all(is_closed(s) for s in opened):
            all_closed_after = time.monotonic() - started
            break
        time.sleep(0.25)
    still_open = sum(not is_closed(s) for s in opened)
    for s in opened:
        s.close()
    time.sleep(12)  # the service looks every 10 s whether many connections have closed
    after = rss(service)
    return {
        "connections": count,
        "seconds_to_open": round(open_s, 2),
        "healthz_while_open": [{"status": st, "ms": round(ms, 1)} for st, ms in health],
        "healthz_max_ms": round(max(ms for _, ms in health), 1),
        "header_timeout_s": header_timeout,
        "all_closed_after_s": None if all_closed_after is None else round(all_closed_after, 2),
        "still_open": still_open,
        "rss_mib": {"before": before, "while_open": peak, "after": after},
        "rss_after_vs_before": round(after / before, 3) if before and after else None,
    }


def big_png(width=8000, height=8000):
    """A grey 8-bit PNG of width x height: a few hundred KB that decode to width x height pixels."""

    def chunk(kind, data):
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    compressor = zlib.compressobj(9)
    row = b"\x00" + bytes([128]) * width
    idat = b"".join(compressor.compress(row) for _ in range(height)) + compressor.flush()
    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def check_big_png(service, project):
    png = big_png()
    peak = [rss(service)]
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            value = rss(service)
            if value:
                peak.append(value)
            time.sleep(0.01)

    results = []

    def send():
        res = httpx.post(
            f"{service.base}/v1/projects/{project}/localize",
            files={"image": ("big.png", png, "image/png")},
            data={"prior": json.dumps(PRIOR)},
            timeout=120,
        )
        code = res.json().get("error", {}).get("code") if res.status_code >= 400 else None
        results.append({"status": res.status_code, "code": code})

    sampler = threading.Thread(target=sample)
    sampler.start()
    threads = [threading.Thread(target=send) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    sampler.join()
    return {"file_bytes": len(png), "answers": results, "peak_rss_mib": max(peak)}


PRIOR = {"position": {"x": 5.32, "y": 2.62, "z": 1.75}, "orientation": {"qw": 0.32, "qx": -0.374, "qy": 0.667, "qz": -0.559}}


def photos():
    return sorted((DEMO / "queries" / "rgb").glob("*.jpg"))


def check_projects(service, archive, model):
    """RSS before, during and after three projects imported, localized and deleted (the steps of
    bench/memory/run.py): cold (nothing loaded yet) and warm (after one such project, which loads
    ONNX Runtime's session and arena, the thread pools and the SQLite caches, that stay)."""
    return memory_run.measure(service, archive, model)


def backoff(res):
    """A well-behaved client: after 503 it waits the Retry-After it was told."""
    if res.status_code == 503:
        time.sleep(min(float(res.headers.get("retry-after", 1)), 10))


class Tally:
    def __init__(self):
        self.lock = threading.Lock()
        self.counts = Counter()
        self.bad = []

    def add(self, kind, res=None, error=None):
        with self.lock:
            if res is None:
                self.counts[(kind, f"error:{type(error).__name__}")] += 1
                return
            self.counts[(kind, str(res.status_code))] += 1
            if res.status_code >= 500 and not (res.status_code == 503 and "retry-after" in res.headers):
                self.bad.append({"kind": kind, "status": res.status_code, "body": res.text[:300]})


LOCALIZE_CLIENTS = 2


def soak(service, port, archive, model, minutes):
    tally = Tally()
    stop = threading.Event()
    import_waits = []
    rss_series, health = [], []
    shots = [p.read_bytes() for p in photos()]
    main_project = "soak-main"
    harness.set_up_rust(service, archive, model, archive.parent, main_project)
    started = time.monotonic()

    def localizer(seed):
        rng = random.Random(seed)
        c = httpx.Client(base_url=service.base, timeout=600)
        while not stop.is_set():
            shot = rng.choice(shots)
            if rng.random() < 0.1:
                shot = shot[: len(shot) // 3]
            try:
                res = memory_run.localize(c, main_project, shot, store=rng.random() < 0.5)
                tally.add("localize", res)
                backoff(res)
            except httpx.HTTPError as e:
                tally.add("localize", error=e)

    def cycler():
        c = httpx.Client(base_url=service.base, timeout=600)
        n = 0
        while not stop.is_set():
            project = f"soak-cycle-{n}"
            n += 1
            try:
                tally.add("create", c.post("/v1/projects", json={"name": project, "id": project}))
                asked = time.monotonic()
                while True:
                    # Unpacking takes a CPU worker: when all are busy, 503 + Retry-After, and
                    # this client tries again after it, as a well-behaved one would.
                    with open(archive, "rb") as f:
                        res = c.post(f"/v1/projects/{project}/keyframes", files={"archive": ("set.tar", f)})
                    tally.add("import", res)
                    if res.status_code != 503 or stop.is_set():
                        break
                    backoff(res)
                if res.status_code == 202:
                    import_waits.append(time.monotonic() - asked)
                    job = res.json()["id"]
                    while not stop.is_set():
                        body = c.get(f"/v1/jobs/{job}").json()
                        if body["status"] in ("succeeded", "failed"):
                            tally.counts[("import_job", body["status"])] += 1
                            break
                        time.sleep(0.2)
                for shot in shots[:2]:
                    tally.add("localize_cycle", memory_run.localize(c, project, shot, store=True))
                tally.add("delete", c.delete(f"/v1/projects/{project}"))
            except httpx.HTTPError as e:
                tally.add("cycle", error=e)

    def slow_clients():
        held = []
        rng = random.Random(7)
        while not stop.is_set():
            try:
                for _ in range(50):
                    held.append(half_request(port, b"GET /v1/projects HT" if rng.random() < 0.7 else b""))
            except OSError as e:
                tally.counts[("slow_connect", type(e).__name__)] += 1
            held = [s for s in held if not is_closed(s) or s.close()]
            while len(held) > 400:
                held.pop(0).close()
            tally.counts[("slow_open_max", "n")] = max(tally.counts[("slow_open_max", "n")], len(held))
            time.sleep(1)
        for s in held:
            s.close()

    def sampler():
        while not stop.is_set():
            rss_series.append((round(time.monotonic() - started, 1), rss(service)))
            time.sleep(5)

    def prober():
        while not stop.is_set():
            health.append(healthz_ms(service.base))
            time.sleep(0.5)

    threads = [threading.Thread(target=f) for f in (cycler, slow_clients, sampler, prober)]
    threads += [threading.Thread(target=localizer, args=(s,)) for s in range(1, LOCALIZE_CLIENTS + 1)]
    for t in threads:
        t.start()
    time.sleep(minutes * 60)
    stop.set()
    for t in threads:
        t.join()
    lat = sorted(ms for _, ms in health)
    by_minute = {}
    for t, value in rss_series:
        by_minute.setdefault(int(t // 60), []).append(value)
    minute_means = {m: statistics.mean(v) for m, v in sorted(by_minute.items()) if v}
    second = minute_means.get(1)
    last = minute_means.get(max(minute_means)) if minute_means else None
    return {
        "minutes": minutes,
        "answers": {f"{k} {s}": n for (k, s), n in sorted(tally.counts.items())},
        "imports_accepted": len(import_waits),
        "import_seconds_to_accept": {
            "p50": round(statistics.median(import_waits), 1) if import_waits else None,
            "max": round(max(import_waits), 1) if import_waits else None,
        },
        "server_errors_without_retry_after": tally.bad[:50],
        "server_errors_without_retry_after_count": len(tally.bad),
        "healthz": {
            "count": len(lat),
            "failed": sum(1 for st, _ in health if st != 200),
            "p50_ms": round(lat[len(lat) // 2], 1) if lat else None,
            "p99_ms": round(lat[int(len(lat) * 0.99)], 1) if lat else None,
            "max_ms": round(lat[-1], 1) if lat else None,
        },
        "rss_mib_every_5s": rss_series,
        "rss_minute_means_mib": {str(m): round(v, 1) for m, v in minute_means.items()},
        "rss_last_minute_vs_second": round(last / second, 3) if second and last else None,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10)
    parser.add_argument("--bin", type=Path, default=None)
    parser.add_argument("--name", default=None)
    parser.add_argument("--slow-connections", type=int, default=5000)
    parser.add_argument("--skip-checks", action="store_true")
    parser.add_argument("--checks", default="slow,big_png,projects", help="which checks to run, comma-separated")
    parser.add_argument(
        "--cpu-workers",
        type=int,
        default=LOCALIZE_CLIENTS + 1,
        help="the service's --cpu-workers (default: one per localize client, and one for the imports)",
    )
    args = parser.parse_args()
    binary = args.bin or harness.default_binary()
    name = args.name or f"{args.minutes:g}min"
    report = {
        "binary": str(binary),
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "cpu_workers": args.cpu_workers,
        "load_average_before": os.getloadavg(),
    }
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        service = harness.start_rust(binary, tmp, cpu_workers=args.cpu_workers)
        port = int(service.base.rsplit(":", 1)[1])
        archive = harness.tar_of(DEMO / "keyframes", tmp)
        model = DEMO / "model.onnx"
        try:
            report["rss_start_mib"] = rss(service)
            checks = set() if args.skip_checks else set(args.checks.split(","))
            if "slow" in checks:
                print("slow: half request lines ...", flush=True)
                report["slow"] = check_slow(service, port, args.slow_connections, header_timeout=10)
                print(json.dumps(report["slow"]), flush=True)
            if "big_png" in checks:
                httpx.post(service.base + "/v1/projects", json={"name": "big", "id": "big"}).raise_for_status()
                print("big_png ...", flush=True)
                report["big_png"] = check_big_png(service, "big")
                print(json.dumps(report["big_png"]), flush=True)
            if "projects" in checks:
                print("projects ...", flush=True)
                report["projects"] = check_projects(service, archive, model)
                print(json.dumps(report["projects"]), flush=True)
            if args.minutes > 0:
                print(f"soak for {args.minutes} min ...", flush=True)
                report["soak"] = soak(service, port, archive, model, args.minutes)
                s = report["soak"]
                print(json.dumps({k: s[k] for k in ("answers", "server_errors_without_retry_after_count", "healthz", "rss_minute_means_mib", "rss_last_minute_vs_second")}), flush=True)
            report["peak_rss_mib"] = harness.proc_status(service.process.pid, "VmHWM")
        finally:
            service.stop()
    report["load_average_after"] = os.getloadavg()
    out = ROOT / "bench" / "results" / f"soak-{name}.json"
    out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

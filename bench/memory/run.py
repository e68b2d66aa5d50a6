"""Where the service's memory goes over three projects imported, localized and deleted (issue 15:
"RSS within 20 % of the RSS before the first import"). Not a test: it reports numbers.

    nice -n 15 .venv-bench/bin/python bench/memory/run.py
    nice -n 15 .venv-bench/bin/python bench/memory/run.py --env MALLOC_ARENA_MAX=2 --name arena2

It starts the service (--bin, default the newest build under CARGO_TARGET_DIR; a fresh database
and work dir in a temporary directory), then:

1. `cold start`: nothing imported yet.
2. `warm`: one project imported (demo/keyframes), its model uploaded, four photos localized
   (stored), deleted. What this loads stays by design: ONNX Runtime's library, session (the model
   cache, keyed by the model's hash) and arena, the thread pools, SQLite's page caches.
3. three projects, each imported, given the model and localized (all three held at once);
4. all three deleted (and, --settle seconds later, once more).

At each step: VmRSS, and from /proc/PID/smaps its anonymous and file-backed parts, the glibc heap
([heap] and the 64 MiB arenas of other threads), thread stacks and the threads. Peak RSS sampled
every 20 ms. Ratios: after the deletes / warm (the "before the first import" of a service that
has served once) and / cold.

Writes bench/results/memory-NAME.json (default NAME: projects).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import harness  # noqa: E402

ROOT = harness.ROOT
DEMO = ROOT / "demo"
ARENA = 64 << 20  # glibc's HEAP_MAX_SIZE on 64-bit: each non-main arena reserves this much
INTRINSICS = {"fx": 554.256258, "fy": 554.256258, "cx": 319.5, "cy": 239.5}


def mappings(pid):
    """/proc/PID/smaps as a list of dicts: start, end, perms, path, and its kB fields."""
    out = []
    try:
        lines = Path(f"/proc/{pid}/smaps").read_text().splitlines()
    except OSError:
        return out
    for line in lines:
        head = line.split(None, 5)
        if "-" in head[0] and len(head) >= 5 and not head[0].endswith(":"):
            start, end = (int(x, 16) for x in head[0].split("-"))
            out.append({"start": start, "end": end, "perms": head[1], "path": head[5] if len(head) > 5 else ""})
        elif out and len(head) >= 2 and head[0].endswith(":") and head[1].isdigit():
            out[-1][head[0][:-1]] = int(head[1])
    return out


def breakdown(pid):
    """RSS in MiB by kind of mapping. `arenas`: anonymous mappings inside a 64 MiB-aligned
    reservation (glibc's per-thread heaps); `stacks`: anonymous mappings right after a guard page
    (thread stacks); `anon_other`: other anonymous memory (large allocations glibc mmaps,
    ONNX Runtime's and OpenCV's own); `files`: file-backed (the libraries, mostly)."""
    maps = mappings(pid)
    kinds = {"heap": 0, "arenas": 0, "stacks": 0, "anon_other": 0, "files": 0}
    largest = []
    for i, m in enumerate(maps):
        rss = m.get("Rss", 0)
        if m["path"] == "[heap]":
            kinds["heap"] += rss
        elif m["path"] and not m["path"].startswith("["):
            kinds["files"] += rss
        elif m["path"] == "" or m["path"].startswith("[anon"):
            prev = maps[i - 1] if i else None
            guard_before = prev is not None and prev["end"] == m["start"] and prev["perms"].startswith("---")
            in_arena = m["start"] % ARENA == 0 and m["perms"].startswith("rw")
            if in_arena:
                kinds["arenas"] += rss
            elif guard_before and m["end"] - m["start"] <= (16 << 20):
                kinds["stacks"] += rss
            else:
                kinds["anon_other"] += rss
            if rss > 1024:
                largest.append((rss, m["end"] - m["start"], "arena" if in_arena else "stack?" if guard_before else "anon"))
        else:
            kinds["anon_other"] += rss
    out = {k: round(v / 1024, 1) for k, v in kinds.items()}
    out["largest_anon"] = [
        {"rss_mib": round(r / 1024, 1), "size_mib": round(s / (1 << 20), 1), "kind": k}
        for r, s, k in sorted(largest, reverse=True)[:8]
    ]
    return out


def malloc_stats(service):
    """glibc's own count (malloc_stats(), called in the service through gdb, printed to its log):
    MiB the allocator holds from the system and MiB of it in use, in total and per arena. The
    difference is freed memory glibc has kept (fragmentation, untrimmed tops)."""
    log = Path(service.log)
    offset = log.stat().st_size
    subprocess.run(
        ["gdb", "-p", str(service.process.pid), "-batch", "-ex", "call (void) malloc_stats()"],
        capture_output=True,
        timeout=120,
    )
    text = log.read_bytes()[offset:].decode("utf-8", "replace")
    arenas, total, current = [], None, None
    for line in text.splitlines():
        if line.startswith("Arena "):
            current = {"system_mib": 0.0, "in_use_mib": 0.0}
            arenas.append(current)
        elif line.startswith("Total"):
            current = total = {"system_mib": 0.0, "in_use_mib": 0.0}
        elif current is not None and "=" in line:
            key, value = (x.strip() for x in line.split("=", 1))
            if key == "system bytes":
                current["system_mib"] = round(int(value) / (1 << 20), 1)
            elif key == "in use bytes":
                current["in_use_mib"] = round(int(value) / (1 << 20), 1)
    return {"total": total, "arenas": arenas}


def threads(pid):
    try:
        return len(os.listdir(f"/proc/{pid}/task"))
    except OSError:
        return None


WITH_MALLOC_STATS = False


def snapshot(service, step, **extra):
    pid = service.process.pid
    out = {"step": step, "rss_mib": harness.proc_status(pid, "VmRSS"), "threads": threads(pid), **extra, "by_kind": breakdown(pid)}
    if WITH_MALLOC_STATS:
        out["malloc_stats"] = malloc_stats(service)
    return out


class PeakSampler:
    """The largest VmRSS seen while running, every 20 ms."""

    def __init__(self, service):
        self.service, self.peak, self.stop = service, 0.0, threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self):
        while not self.stop.is_set():
            self.peak = max(self.peak, harness.proc_status(self.service.process.pid, "VmRSS") or 0)
            time.sleep(0.02)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()


def localize(client, project, photo_bytes, store=True):
    return client.post(
        f"/v1/projects/{project}/localize",
        files={"image": ("photo.jpg", photo_bytes, "image/jpeg")},
        data={"intrinsics": json.dumps(INTRINSICS), "options": json.dumps({"store": store})},
    )


def measure(service, archive, model, projects=3, settle=10.0, photos=4):
    """The steps above on a running service; returns the report's `steps`, peak and ratios."""
    client = httpx.Client(base_url=service.base, timeout=600)
    shots = [p.read_bytes() for p in sorted((DEMO / "queries" / "rgb").glob("*.jpg"))[:photos]]
    steps = [snapshot(service, "cold start")]
    harness.set_up_rust(service, archive, model, archive.parent, "warm-up")
    statuses = [localize(client, "warm-up", s).status_code for s in shots]
    client.delete("/v1/projects/warm-up").raise_for_status()
    time.sleep(2)
    steps.append(snapshot(service, "warm: one project imported, localized, deleted", statuses=statuses))
    with PeakSampler(service) as peak:
        for i in range(projects):
            harness.set_up_rust(service, archive, model, archive.parent, f"three-{i}")
            statuses = [localize(client, f"three-{i}", s).status_code for s in shots]
            steps.append(snapshot(service, f"imported and localized three-{i}", statuses=statuses))
        for i in range(projects):
            client.delete(f"/v1/projects/three-{i}").raise_for_status()
    time.sleep(2)
    steps.append(snapshot(service, f"deleted all {projects} (2 s later)"))
    time.sleep(settle)
    steps.append(snapshot(service, f"deleted all {projects} ({settle + 2:g} s later)"))
    cold, warm, end = steps[0]["rss_mib"], steps[1]["rss_mib"], steps[-1]["rss_mib"]
    return {
        "steps": steps,
        "peak_rss_mib": round(peak.peak, 1),
        "rss_before_first_import_mib": {"cold": cold, "warm": warm},
        "rss_after_deletes_mib": end,
        "rss_after_deletes_vs_warm": round(end / warm, 3),
        "rss_after_deletes_vs_cold": round(end / cold, 3),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bin", type=Path, default=None)
    parser.add_argument("--name", default="projects")
    parser.add_argument("--projects", type=int, default=3)
    parser.add_argument("--settle", type=float, default=10.0, help="seconds to wait after the deletes before the last look")
    parser.add_argument("--cpu-workers", type=int, default=None)
    parser.add_argument("--env", action="append", default=[], help="KEY=VALUE for the service's environment (experiments)")
    parser.add_argument("--malloc-stats", action="store_true", help="at each step, glibc's malloc_stats() through gdb (pauses the service a moment)")
    args = parser.parse_args()
    global WITH_MALLOC_STATS
    WITH_MALLOC_STATS = args.malloc_stats
    binary = args.bin or harness.default_binary()
    env = dict(kv.split("=", 1) for kv in args.env)
    report = {
        "binary": str(binary),
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "env": env,
        "load_average_before": os.getloadavg(),
    }
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        service = harness.start_rust(binary, tmp, cpu_workers=args.cpu_workers, env=env)
        try:
            archive = harness.tar_of(DEMO / "keyframes", tmp)
            report.update(measure(service, archive, DEMO / "model.onnx", args.projects, args.settle))
            report["vm_hwm_mib"] = harness.proc_status(service.process.pid, "VmHWM")
        finally:
            service.stop()
    report["load_average_after"] = os.getloadavg()
    out = ROOT / "bench" / "results" / f"memory-{args.name}.json"
    out.write_text(json.dumps(report, indent=1) + "\n")
    for s in report["steps"]:
        k = s["by_kind"]
        print(
            f"{s['step']:<48} rss {s['rss_mib']:7.1f}  heap {k['heap']:6.1f} arenas {k['arenas']:6.1f} "
            f"stacks {k['stacks']:5.1f} anon {k['anon_other']:6.1f} files {k['files']:6.1f}  threads {s['threads']}"
            + (f"  malloc: system {s['malloc_stats']['total']['system_mib']} in use {s['malloc_stats']['total']['in_use_mib']}" if s.get("malloc_stats", {}).get("total") else "")
        )
    print(
        f"peak {report['peak_rss_mib']} MiB; after deletes / warm {report['rss_after_deletes_vs_warm']}, "
        f"/ cold {report['rss_after_deletes_vs_cold']}; wrote {out}"
    )


if __name__ == "__main__":
    main()

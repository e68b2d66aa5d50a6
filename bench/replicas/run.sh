#!/usr/bin/env bash
# Replicas on one PostgreSQL: localize throughput with 1 and 2 replicas, and the memory a
# replica's keyframe index takes per keyframe.
#
#   bench/replicas/run.sh [DURATION_SECS]      (default 20; BIMLOC_BIN: the binary, default the
#                                               debug build; results in bench/results/replicas.txt)
#
# A throw-away PostgreSQL (scripts/pg-throwaway.sh) gets the demo project (288 RootSIFT
# keyframes at 640x480, imported by replica A's --demo-dir on first start). Replica B then
# starts on the same database; its resident memory is read before and after its first localize
# loads the index (the request has a prior, so no PoseNet session is loaded). Then wrk POSTs the
# demo photo q00003_5 with its intrinsics and a prior 0.3 m off: at concurrency 2 to A alone, at
# 4 to A alone, and at 2 to each of A and B at once. Every replica has --cpu-workers 2.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
duration="${1:-20}"
bin="${BIMLOC_BIN:-${CARGO_TARGET_DIR:-$root/target}/debug/bimloc}"
[ -x "$bin" ] || { echo "no binary at $bin: cargo build first, or set BIMLOC_BIN" >&2; exit 1; }
export ORT_DYLIB_PATH="${ORT_DYLIB_PATH:-$root/.ort/lib/libonnxruntime.so}"
out="$root/bench/results/replicas.txt"
work="$(mktemp -d)"
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; rm -rf "$work"; }
trap cleanup EXIT

free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
rss_kib() { awk '/^VmRSS/ {print $2}' "/proc/$1/status"; }
wait_up() { for _ in $(seq 600); do curl -fsS "http://127.0.0.1:$1/healthz" >/dev/null 2>&1 && return 0; sleep 0.5; done; echo "no /healthz on $1" >&2; return 1; }

admin="$(scripts/pg-throwaway.sh "$(free_port)" $$)"
psql -q "$admin" -c 'create database bench'
db="${admin%/postgres}/bench"

start() { # start PORT NAME [ARGS...]: a replica in the background
  local port="$1" name="$2"; shift 2
  RUST_LOG=warn "$bin" serve --bind "127.0.0.1:$port" --db "$db" --cpu-workers 2 "$@" \
    2>"$work/$name.log" &
  pids+=("$!")
  wait_up "$port"
}

# The same import into each engine (bimloc import, the CLI), timed: what bytea costs against
# SQLite's blobs.
psql -q "$admin" -c 'create database import_check'
t=$(date +%s.%N); "$bin" import --db "$work/import.db" --project demo --create demo/keyframes >/dev/null 2>&1
import_sqlite=$(python3 -c "import time; print(f'{time.time() - $t:.1f}')")
t=$(date +%s.%N); "$bin" import --db "${admin%/postgres}/import_check" --project demo --create demo/keyframes >/dev/null 2>&1
import_pg=$(python3 -c "import time; print(f'{time.time() - $t:.1f}')")

pa="$(free_port)"; pb="$(free_port)"
t0=$(date +%s)
start "$pa" a --demo-dir demo
echo "replica A up with the demo imported in $(( $(date +%s) - t0 )) s"
start "$pb" b
pid_b="${pids[1]}"
set_mib=$(psql -tA "$db" -c "select round((pg_total_relation_size('keyframe') + pg_total_relation_size('keyframe_feature')) / 1048576.0)")

boundary=bimlocbench
body="$work/body"
{
  printf -- "--%s\r\nContent-Disposition: form-data; name=\"image\"; filename=\"q.jpg\"\r\nContent-Type: image/jpeg\r\n\r\n" "$boundary"
  cat demo/queries/rgb/q00003_5.jpg
  printf -- "\r\n--%s\r\nContent-Disposition: form-data; name=\"intrinsics\"\r\n\r\n%s\r\n" "$boundary" \
    '{"fx": 554.256258, "fy": 554.256258, "cx": 319.5, "cy": 239.5}'
  printf -- "--%s\r\nContent-Disposition: form-data; name=\"prior\"\r\n\r\n%s\r\n" "$boundary" \
    '{"position": {"x": 5.52, "y": 2.45, "z": 1.80}, "orientation": {"qw": 0.320318, "qx": -0.374262, "qy": 0.666804, "qz": -0.559193}}'
  printf -- "--%s--\r\n" "$boundary"
} >"$body"
cat >"$work/post.lua" <<LUA
local f = io.open("$body", "rb"); local body = f:read("*a"); f:close()
wrk.method = "POST"
wrk.body = body
wrk.headers["Content-Type"] = "multipart/form-data; boundary=$boundary"
LUA
localize() { curl -fsS "http://127.0.0.1:$1/v1/projects/demo/localize" -H "content-type: multipart/form-data; boundary=$boundary" --data-binary "@$body"; }

rss0=$(rss_kib "$pid_b")
localize "$pb" >"$work/first.json"
rss1=$(rss_kib "$pid_b")
keyframes=$(curl -fsS "http://127.0.0.1:$pb/v1/projects/demo" | python3 -c 'import json,sys; print(json.load(sys.stdin)["counts"]["keyframes"])')
refined=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["refined"])' "$work/first.json")
localize "$pa" >/dev/null # A's index too, before timing

rate() { # rate PORT CONCURRENCY: "OK/s BUSY/s" of one wrk run (200s, and the rest: 503 busy)
  wrk -t1 -c"$2" -d"${duration}s" --timeout 30s -s "$work/post.lua" "http://127.0.0.1:$1/v1/projects/demo/localize" \
    | awk -v d="$duration" '/requests in/ {n=$1} /Non-2xx/ {bad=$NF} END {printf "%.2f %.2f\n", (n-bad)/d, bad/d}'
}
one_c2=$(rate "$pa" 2)
one_c4=$(rate "$pa" 4)
rate "$pa" 2 >"$work/two_a" & wa=$!
rate "$pb" 2 >"$work/two_b" & wb=$!
wait "$wa" "$wb"
two_a=$(cat "$work/two_a"); two_b=$(cat "$work/two_b")

ok() { echo "$1" | cut -d' ' -f1; }
busy() { echo "$1" | cut -d' ' -f2; }
{
  echo "bench/replicas/run.sh ${duration}s runs, $(date -u +%FT%TZ), $(nproc) cores, binary $bin"
  echo "import of the demo's 288 keyframes (bimloc import): SQLite $import_sqlite s, PostgreSQL $import_pg s"
  echo "first localize on B refined: $refined"
  echo "the keyframe set in PostgreSQL (keyframe + keyframe_feature, with TOAST and indexes): $set_mib MiB"
  echo "index memory: B's RSS $rss0 KiB before its first localize, $rss1 KiB after; $keyframes keyframes"
  python3 -c "import sys; d=($rss1-$rss0)/1024; k=$keyframes; print(f'  = {d:.1f} MiB for {k} keyframes, {d/k*1000:.0f} MiB per 1000 keyframes')"
  echo "throughput (localize answered 200 per second; other answers, 503 busy, per second):"
  echo "  1 replica, concurrency 2: $(ok "$one_c2") (busy $(busy "$one_c2"))"
  echo "  1 replica, concurrency 4: $(ok "$one_c4") (busy $(busy "$one_c4"))"
  python3 -c "a, b = $(ok "$two_a"), $(ok "$two_b"); print(f'  2 replicas, concurrency 2 each: {a:.2f} + {b:.2f} = {a + b:.2f} (busy $(busy "$two_a") + $(busy "$two_b"))')"
} | tee "$out"

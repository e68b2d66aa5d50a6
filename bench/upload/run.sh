#!/usr/bin/env bash
# What storing an import's upload in the database costs (docs/deploy.md, "Measured"):
#   bench/upload/run.sh [BIMLOC_BINARY] [RUNS]
#
# Packs demo/keyframes as a .tar.gz, then per run: copies it into a work directory as the
# service's request does (no fsync; and once with fsync for comparison), and POSTs it to
# `bimloc serve` on a new SQLite file and on a throw-away PostgreSQL (scripts/pg-throwaway.sh),
# reading the service's own timings from its log: "import upload stored" (the chunks written
# into job_upload) and, on PostgreSQL, "import upload read back" (a second replica, the only one
# with an import worker, reading the chunks back to its disk). Prints one line per measurement.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
bin="${1:-$root/target/debug/bimloc}"
runs="${2:-3}"
export ORT_DYLIB_PATH="${ORT_DYLIB_PATH:-$root/.ort/lib/libonnxruntime.so}"
work="$(mktemp -d /tmp/bimloc-upload-bench.XXXXXX)"
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$work"' EXIT
archive="$work/demo-keyframes.tar.gz"
tar -czf "$archive" -C "$root/demo" keyframes
bytes=$(stat -c %s "$archive")
echo "archive: demo/keyframes as .tar.gz, $bytes bytes"

ms() { python3 -c 'import sys,time; print(f"{(float(sys.argv[2])-float(sys.argv[1]))*1000:.0f}")' "$1" "$2"; }
for i in $(seq "$runs"); do
  t0=$(date +%s.%N); cp "$archive" "$work/copy-$i"; t1=$(date +%s.%N)
  dd if="$archive" of="$work/sync-$i" bs=4M conv=fsync status=none; t2=$(date +%s.%N)
  echo "disk: copy $(ms "$t0" "$t1") ms, copy + fsync $(ms "$t1" "$t2") ms"
  rm -f "$work/copy-$i" "$work/sync-$i"
done

port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
serve() { # NAME DB EXTRA...: starts a replica, echoes its base URL
  local name="$1" db="$2"; shift 2
  local p; p=$(port)
  RUST_LOG=info "$bin" serve --log-format json --bind "127.0.0.1:$p" --db "$db" --admin-token bench \
    --work-dir "$work/wd-$name" --import-threads 1 "$@" >"$work/$name.log" 2>&1 &
  for _ in $(seq 600); do curl -sf "http://127.0.0.1:$p/healthz" >/dev/null && break; sleep 0.1; done
  curl -sf "http://127.0.0.1:$p/healthz" >/dev/null || { cat "$work/$name.log" >&2; exit 1; }
  echo "http://127.0.0.1:$p"
}
post() { # BASE PROJECT: creates the project, posts the archive, prints the request's ms
  curl -sf -H 'authorization: Bearer bench' -H 'content-type: application/json' \
    -d "{\"name\":\"$2\",\"id\":\"$2\"}" "$1/v1/projects" >/dev/null
  curl -s -o /dev/null -w '%{http_code} %{time_total}' -H 'authorization: Bearer bench' \
    -F "archive=@$archive" -F features=orb "$1/v1/projects/$2/keyframes" \
    | python3 -c 'import sys; c, t = sys.stdin.read().split(); print(f"{float(t)*1000:.0f} ms (HTTP {c})")'
}
logged() { grep -h "$2" "$work/$1.log" | sed -E 's/.*"ms":([0-9]+).*/\1/' | tr '\n' ' '; }

# Enough CPU workers that a request's unpacking never waits for the import running beside it.
a=$(serve sqlite "$work/bench.db" --cpu-workers 4)
for i in $(seq "$runs"); do echo "sqlite: request (stream, unpack, validate, store) $(post "$a" "p$i")"; sleep 1; done
echo "sqlite: upload stored, ms: $(logged sqlite 'import upload stored')"

url=$(bash "$root/scripts/pg-throwaway.sh" "$(port)" $$)
a=$(serve pg-a "$url" --import-workers 0 --cpu-workers 4)
b=$(serve pg-b "$url" --import-workers "$runs" --cpu-workers "$runs")
for i in $(seq "$runs"); do echo "postgres: request (stream, unpack, validate, store) $(post "$a" "p$i")"; sleep 3; done
sleep 5
echo "postgres: upload stored, ms: $(logged pg-a 'import upload stored')"
echo "postgres: upload read back by the other replica, ms: $(logged pg-b 'import upload read back')"

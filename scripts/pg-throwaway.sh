#!/usr/bin/env bash
# A throw-away PostgreSQL server for tests: scripts/pg-throwaway.sh PORT [PID]
#
# Creates a cluster in a new temporary directory (user `bimloc`, trust authentication, C
# locale, fsync off: nothing in it outlives the tests), starts it on 127.0.0.1:PORT and prints its
# URL, postgres://bimloc@127.0.0.1:PORT/postgres. With PID, a watcher stops the server and
# deletes its directory once that process has exited (the test binary that asked for it).
# initdb refuses to run as root: as root, the server runs as the `postgres` user.
set -euo pipefail
port="$1"
watch="${2:-}"
bindir="$(pg_config --bindir)"
if [ ! -x "$bindir/initdb" ]; then
  # pg_config can come from libpq-dev alone; the server's programs are in postgresql-NN.
  bindir="$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1)"
fi
[ -x "$bindir/initdb" ] || { echo "no PostgreSQL server programs (initdb) found: install the postgresql package (scripts/setup.sh does)" >&2; exit 1; }
dir="$(mktemp -d /tmp/bimloc-pg.XXXXXX)"
as_pg=()
if [ "$(id -u)" -eq 0 ]; then
  chown postgres "$dir"
  as_pg=(runuser -u postgres --)
fi
"${as_pg[@]}" "$bindir/initdb" -D "$dir/data" -A trust -U bimloc -E UTF8 --locale=C >"$dir/initdb.log" 2>&1 \
  || { cat "$dir/initdb.log" >&2; exit 1; }
"${as_pg[@]}" "$bindir/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w -t 60 \
  -o "-p $port -k $dir -c listen_addresses=127.0.0.1 -c max_connections=500 -c fsync=off -c synchronous_commit=off" \
  start >/dev/null || { cat "$dir/server.log" >&2; exit 1; }
if [ -n "$watch" ]; then
  stop="${as_pg[*]} $bindir/pg_ctl -D $dir/data -m immediate stop"
  nohup setsid bash -c "while kill -0 $watch 2>/dev/null; do sleep 1; done; $stop >/dev/null 2>&1; rm -rf $dir" \
    >/dev/null 2>&1 </dev/null &
fi
echo "postgres://bimloc@127.0.0.1:$port/postgres"

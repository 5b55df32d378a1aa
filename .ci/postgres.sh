#!/usr/bin/env bash
# A throw-away local PostgreSQL server for the distributed-tuning test (tests/test_tune.py).
#
#   eval "$(.ci/postgres.sh start)"   # prints: export PIEZO_LAB_PG_URL=postgresql://piezo@127.0.0.1:PORT/piezo_lab
#   .venv/bin/python -m pytest tests/test_tune.py
#   .ci/postgres.sh stop
#
# start: installs Debian's postgresql if no server binaries are found (apt-get, needs root),
# installs the Python driver psycopg (v3, 'psycopg[binary]': SQLAlchemy 2.1's default for
# postgresql:// URLs) into $PYTHON's environment if missing,
# initdb's a cluster in $PIEZO_LAB_PG_DIR (default /tmp/piezo-lab-pg), starts it on
# 127.0.0.1:$PIEZO_LAB_PG_PORT (default 55432) as a non-root user (the server refuses root:
# we use the 'postgres' system user, or create 'piezopg'), creates the database piezo_lab
# and prints the export line on stdout (everything else goes to stderr). Trust
# authentication, bound to 127.0.0.1 only: for CI, not for production. Idempotent.
# stop: stops the server and removes the directory.  url: prints the export line.
set -euo pipefail

cmd=${1:-start}
PGROOT=${PIEZO_LAB_PG_DIR:-/tmp/piezo-lab-pg}
PORT=${PIEZO_LAB_PG_PORT:-55432}
DBNAME=piezo_lab
DBUSER=piezo
HERE=$(cd "$(dirname "$0")/.." && pwd)
PYTHON=${PYTHON:-$HERE/.venv/bin/python}
URL="postgresql://$DBUSER@127.0.0.1:$PORT/$DBNAME"

log() { echo "postgres.sh: $*" >&2; }

find_bindir() {
    local d
    for d in $(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V -r); do
        if [ -x "$d/initdb" ] && [ -x "$d/pg_ctl" ]; then echo "$d"; return 0; fi
    done
    if command -v initdb >/dev/null 2>&1 && command -v pg_ctl >/dev/null 2>&1; then
        dirname "$(command -v initdb)"; return 0
    fi
    return 1
}

run_as() {   # run_as USER CMD...: as USER when we are root, else as ourselves
    local user=$1; shift
    if [ "$(id -u)" -eq 0 ]; then
        su "$user" -s /bin/sh -c "$(printf '%q ' "$@")"
    else
        "$@"
    fi
}

server_user() {
    if [ "$(id -u)" -ne 0 ]; then id -un; return; fi
    if id postgres >/dev/null 2>&1; then echo postgres; return; fi
    if ! id piezopg >/dev/null 2>&1; then
        log "creating system user piezopg (PostgreSQL refuses to run as root)"
        useradd --system --no-create-home --shell /usr/sbin/nologin piezopg
    fi
    echo piezopg
}

case "$cmd" in
start)
    if ! BIN=$(find_bindir); then
        if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
            log "no PostgreSQL server found: apt-get install postgresql"
            DEBIAN_FRONTEND=noninteractive apt-get -y -q install postgresql >&2 || {
                apt-get -q update >&2 && DEBIAN_FRONTEND=noninteractive apt-get -y -q install postgresql >&2; }
            BIN=$(find_bindir) || { log "postgresql installed but initdb/pg_ctl not found"; exit 1; }
        else
            log "no PostgreSQL server binaries (initdb, pg_ctl) and cannot apt-get install (need root + apt-get)"
            exit 1
        fi
    fi
    log "server binaries: $BIN ($("$BIN/postgres" --version 2>/dev/null || echo unknown version))"
    if [ -x "$PYTHON" ] && ! "$PYTHON" -c "import psycopg" 2>/dev/null; then
        log "installing the Python driver psycopg[binary] into $("$PYTHON" -c 'import sys; print(sys.prefix)')"
        "$PYTHON" -m pip install -q "psycopg[binary]" >&2
    fi
    U=$(server_user)
    mkdir -p "$PGROOT"
    chown "$U" "$PGROOT"
    chmod 700 "$PGROOT"
    if [ ! -s "$PGROOT/data/PG_VERSION" ]; then
        log "initdb in $PGROOT/data (user $U)"
        run_as "$U" "$BIN/initdb" -D "$PGROOT/data" -U "$DBUSER" -A trust -E UTF8 --no-locale >/dev/null
    fi
    if run_as "$U" "$BIN/pg_ctl" -D "$PGROOT/data" status >/dev/null 2>&1; then
        log "already running"
    else
        run_as "$U" "$BIN/pg_ctl" -D "$PGROOT/data" -l "$PGROOT/server.log" -w -t 60 \
            -o "-p $PORT -k $PGROOT -c listen_addresses=127.0.0.1 -c max_connections=100 -c fsync=off" start >&2 || {
            log "server did not start; its log:"; tail -n 30 "$PGROOT/server.log" >&2 || true; exit 1; }
    fi
    if ! run_as "$U" "$BIN/psql" -h 127.0.0.1 -p "$PORT" -U "$DBUSER" -d postgres -tAc \
            "SELECT 1 FROM pg_database WHERE datname='$DBNAME'" | grep -q 1; then
        run_as "$U" "$BIN/createdb" -h 127.0.0.1 -p "$PORT" -U "$DBUSER" "$DBNAME"
    fi
    log "running: $URL"
    echo "export PIEZO_LAB_PG_URL=$URL"
    ;;
stop)
    if BIN=$(find_bindir) && [ -d "$PGROOT/data" ]; then
        U=$(stat -c %U "$PGROOT/data")
        run_as "$U" "$BIN/pg_ctl" -D "$PGROOT/data" -m fast -w stop >&2 || true
    fi
    rm -rf "$PGROOT"
    log "stopped and removed $PGROOT"
    ;;
url)
    echo "export PIEZO_LAB_PG_URL=$URL"
    ;;
*)
    echo "usage: $0 start|stop|url" >&2
    exit 2
    ;;
esac

#!/usr/bin/env bash
# Throw-away PostgreSQL + Redis + MinIO on loopback, without docker.
#
#   services.sh start DIR    start all three with data under DIR, on free ports; prints
#                            `export NAME=value` lines (also written to DIR/env) and
#                            nothing else on stdout:  eval "$(services.sh start DIR)"
#   services.sh stop DIR     stop them (tolerates already-stopped ones) and remove DIR
#                            (keep it with KEEP_SERVICES_DIR=1)
#   services.sh status DIR   which are up (exit 0 only when all three are)
#   services.sh stop-one DIR NAME   stop one of them (postgres|redis|minio), keeping its data
#   services.sh start-one DIR NAME  start it again on the same port with the same credentials
#                            (the fault tests' server restarts; redis comes back empty)
#
# A toxiproxy server (the fault tests' network faults) starts beside them when its binary
# exists (TOXIPROXY_BIN, default: the one install-deps.sh caches): DREAM_TOXIPROXY_URL.
#
# Knobs: MINIO_BIN (default: the binary deploy/scripts/install-deps.sh caches, from
# MINIO_VERSION and DREAM_CACHE_DIR), PG_BIN_DIR (default: newest
# /usr/lib/postgresql/*/bin), SERVICES_TIMEOUT (seconds to wait for each, default 60).
# Passwords are random per start and appear only in DIR/env (mode 600) and on stdout.
set -euo pipefail

MINIO_VERSION="${MINIO_VERSION:-v0.0.0-20260212201848-7aac2a2c5b7c}"
CACHE_DIR="${DREAM_CACHE_DIR:-$HOME/.cache/dream}"
MINIO_BIN="${MINIO_BIN:-$CACHE_DIR/bin/minio-$MINIO_VERSION}"
TOXIPROXY_VERSION="${TOXIPROXY_VERSION:-v2.11.0}"
TOXIPROXY_BIN="${TOXIPROXY_BIN:-$CACHE_DIR/bin/toxiproxy-server-$TOXIPROXY_VERSION}"
SERVICES_TIMEOUT="${SERVICES_TIMEOUT:-60}"
MARKER=".dream-services"

log() { echo "services: $*" >&2; }
die() { echo "services: error: $*" >&2; exit 1; }

usage() {
  echo "usage: $0 {start|stop|status} DIR | {stop-one|start-one} DIR {postgres|redis|minio}" >&2
  exit 2
}

is_root() { [ "$(id -u)" = 0 ]; }

# Run a command as the PostgreSQL OS user (postgres refuses to run as root).
as_pg() {
  if is_root; then
    (cd / && runuser -u postgres -- "$@")
  else
    "$@"
  fi
}

pg_bin_dir() {
  if [ -n "${PG_BIN_DIR:-}" ]; then
    echo "$PG_BIN_DIR"
    return
  fi
  local d
  d="$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1 || true)"
  if [ -z "$d" ] && command -v pg_config >/dev/null 2>&1; then
    d="$(pg_config --bindir)"
  fi
  if [ -z "$d" ] && command -v initdb >/dev/null 2>&1; then
    d="$(dirname "$(command -v initdb)")"
  fi
  [ -n "$d" ] || die "no PostgreSQL binaries found; set PG_BIN_DIR or run deploy/scripts/install-deps.sh"
  echo "$d"
}

random_hex() { python3 -c "import secrets, sys; print(secrets.token_hex(int(sys.argv[1])))" "$1"; }

# N distinct free loopback ports (all sockets held open together so they differ).
free_ports() {
  python3 - "$1" <<'EOF'
import socket, sys
socks = []
for _ in range(int(sys.argv[1])):
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    socks.append(s)
print(" ".join(str(s.getsockname()[1]) for s in socks))
for s in socks:
    s.close()
EOF
}

show_log_tail() {
  local f="$1"
  if [ -f "$f" ]; then
    echo "----- last lines of $f -----" >&2
    tail -n 30 "$f" >&2 || true
    echo "-----" >&2
  else
    echo "(no log at $f)" >&2
  fi
}

log_says_port_in_use() {
  [ -f "$1" ] && grep -qiE "address already in use|bind: address|could not bind|port is already" "$1"
}

# wait_for NAME LOGFILE PID CMD...: poll CMD until it succeeds. Gives up after
# SERVICES_TIMEOUT, or at once when the log reports a port clash or PID (if not "-") died.
wait_for() {
  local name="$1" logf="$2" pid="$3"
  shift 3
  local deadline=$((SECONDS + SERVICES_TIMEOUT))
  while ! "$@" >/dev/null 2>&1; do
    if log_says_port_in_use "$logf"; then
      return 1
    fi
    if [ "$pid" != - ] && ! kill -0 "$pid" 2>/dev/null; then
      echo "services: error: $name exited during start" >&2
      return 1
    fi
    if [ "$SECONDS" -ge "$deadline" ]; then
      echo "services: error: $name not ready after ${SERVICES_TIMEOUT}s" >&2
      return 1
    fi
    sleep 0.2
  done
}

# Before a retry, keep the failed attempt's log aside so a fresh log tells the new story.
rotate_log() {
  local f="$1" n="$2"
  if [ -f "$f" ]; then mv -f "$f" "$f.attempt$n"; fi
}

pid_alive_as() {  # pid_alive_as PID WORD: the process exists and its command line has WORD
  local pid="$1" word="$2"
  [ -n "$pid" ] && [ -r "/proc/$pid/cmdline" ] && tr '\0' ' ' <"/proc/$pid/cmdline" | grep -q -- "$word"
}

state_get() {  # state_get DIR KEY
  local f="$1/state"
  [ -f "$f" ] || return 0
  sed -n "s/^$2=//p" "$f" | tail -n 1
}

abs_dir() { python3 -c "import os, sys; print(os.path.abspath(sys.argv[1]))" "$1"; }

# ---------------------------------------------------------------------------- postgres

PG_BIN=""
PG_PORT=""
PG_PASS=""

pg_start() {
  local dir="$1" attempt
  PG_BIN="$(pg_bin_dir)"
  [ -x "$PG_BIN/initdb" ] || die "$PG_BIN/initdb not found (set PG_BIN_DIR)"
  local base="$dir/pg" data="$dir/pg/data" sock="$dir/pg/run" logf="$dir/pg/postgres.log"
  mkdir -p "$base"
  chmod 700 "$base"
  if is_root; then
    id postgres >/dev/null 2>&1 || die "running as root but there is no 'postgres' OS user to run PostgreSQL as"
    chown postgres: "$base"
    if ! runuser -u postgres -- test -x "$dir"; then
      die "the postgres OS user cannot enter $dir (a parent directory is not searchable by others); use a DIR under /tmp"
    fi
  fi
  as_pg mkdir -p "$sock"
  as_pg chmod 700 "$sock"

  PG_PASS="$(random_hex 16)"
  local pwfile="$base/pwfile"
  (umask 077 && printf '%s\n' "$PG_PASS" >"$pwfile")
  is_root && chown postgres: "$pwfile"
  log "postgres: initdb ($PG_BIN)"
  if ! as_pg "$PG_BIN/initdb" -D "$data" -U dream --pwfile="$pwfile" \
        --auth-host=scram-sha-256 --auth-local=trust --encoding=UTF8 --locale=C \
        --no-sync --no-instructions >"$dir/pg-initdb.log" 2>&1; then
    rm -f "$pwfile"
    echo "services: error: initdb failed" >&2
    show_log_tail "$dir/pg-initdb.log"
    return 1
  fi
  rm -f "$pwfile"

  for attempt in 1 2 3; do
    PG_PORT="$(free_ports 1)"
    as_pg tee -a "$data/postgresql.conf" >/dev/null <<EOF

# --- services.sh (throw-away test instance) ---
port = $PG_PORT
listen_addresses = '127.0.0.1'
unix_socket_directories = '$sock'
unix_socket_permissions = 0700
max_connections = 200
fsync = off
synchronous_commit = off
full_page_writes = off
EOF
    log "postgres: starting on 127.0.0.1:$PG_PORT"
    if as_pg "$PG_BIN/pg_ctl" -D "$data" -l "$logf" -w -t "$SERVICES_TIMEOUT" start >/dev/null 2>&1 \
       && wait_for postgres "$logf" - "$PG_BIN/pg_isready" -q -h 127.0.0.1 -p "$PG_PORT"; then
      break
    fi
    if [ "$attempt" -lt 3 ] && log_says_port_in_use "$logf"; then
      log "postgres: port $PG_PORT was taken meanwhile, picking another"
      rotate_log "$logf" "$attempt"
      continue
    fi
    echo "services: error: postgres did not start" >&2
    show_log_tail "$logf"
    return 1
  done
  echo "pg_port=$PG_PORT" >>"$dir/state"
  echo "pg_bin=$PG_BIN" >>"$dir/state"

  if ! as_pg "$PG_BIN/psql" -X -q -h "$sock" -p "$PG_PORT" -U dream -d postgres \
        -v ON_ERROR_STOP=1 -c "CREATE DATABASE dream" >>"$dir/pg-initdb.log" 2>&1; then
    echo "services: error: could not create database dream" >&2
    show_log_tail "$dir/pg-initdb.log"
    return 1
  fi
}

pg_stop() {
  local dir="$1" bin data="$1/pg/data"
  bin="$(state_get "$dir" pg_bin)"
  [ -n "$bin" ] || bin="$(pg_bin_dir 2>/dev/null || true)"
  if [ -f "$data/postmaster.pid" ] && [ -x "$bin/pg_ctl" ]; then
    log "postgres: stopping"
    as_pg "$bin/pg_ctl" -D "$data" -m fast -w -t 30 stop >/dev/null 2>&1 || {
      local pid
      pid="$(head -n 1 "$data/postmaster.pid" 2>/dev/null || true)"
      if pid_alive_as "$pid" postgres; then
        log "postgres: pg_ctl stop failed; sending SIGQUIT to $pid"
        kill -QUIT "$pid" 2>/dev/null || true
      fi
    }
  fi
}

pg_start_again() {  # the same data directory, port and password
  local dir="$1" bin port logf="$1/pg/postgres.log"
  bin="$(state_get "$dir" pg_bin)"
  port="$(state_get "$dir" pg_port)"
  log "postgres: starting again on 127.0.0.1:$port"
  as_pg "$bin/pg_ctl" -D "$dir/pg/data" -l "$logf" -w -t "$SERVICES_TIMEOUT" start >/dev/null 2>&1 \
    && wait_for postgres "$logf" - "$bin/pg_isready" -q -h 127.0.0.1 -p "$port" \
    || { show_log_tail "$logf"; die "postgres did not start again"; }
}

pg_status() {
  local dir="$1" port bin
  port="$(state_get "$dir" pg_port)"
  bin="$(state_get "$dir" pg_bin)"
  [ -n "$port" ] && "${bin:-$(pg_bin_dir)}/pg_isready" -q -h 127.0.0.1 -p "$port" >/dev/null 2>&1
}

# ------------------------------------------------------------------------------- redis

REDIS_PORT=""
REDIS_PASS=""

redis_ping() {  # redis_ping PORT (password from REDISCLI_AUTH)
  [ "$(timeout 3 redis-cli --no-auth-warning -h 127.0.0.1 -p "$1" ping 2>/dev/null)" = PONG ]
}

redis_pass() { sed -n 's/^requirepass //p' "$1/redis/secret.conf" 2>/dev/null || true; }

redis_start() {
  local dir="$1" attempt rdir="$1/redis"
  command -v redis-server >/dev/null 2>&1 || die "redis-server not found; run deploy/scripts/install-deps.sh"
  mkdir -p "$rdir"
  chmod 700 "$rdir"
  REDIS_PASS="$(random_hex 16)"
  # The password goes in a mode-600 config file, not on the command line (visible in ps).
  (umask 077 && printf 'requirepass %s\n' "$REDIS_PASS" >"$rdir/secret.conf")
  local logf="$rdir/redis.log"
  for attempt in 1 2 3; do
    REDIS_PORT="$(free_ports 1)"
    log "redis: starting on 127.0.0.1:$REDIS_PORT"
    redis-server "$rdir/secret.conf" --port "$REDIS_PORT" --bind 127.0.0.1 --save "" \
      --appendonly no --daemonize yes --dir "$rdir" --logfile "$logf" \
      --pidfile "$rdir/redis.pid" >/dev/null 2>>"$logf" || true
    if REDISCLI_AUTH="$REDIS_PASS" wait_for redis "$logf" - redis_ping "$REDIS_PORT"; then
      break
    fi
    if [ "$attempt" -lt 3 ] && log_says_port_in_use "$logf"; then
      log "redis: port $REDIS_PORT was taken meanwhile, picking another"
      rotate_log "$logf" "$attempt"
      continue
    fi
    echo "services: error: redis did not start" >&2
    show_log_tail "$logf"
    return 1
  done
  echo "redis_port=$REDIS_PORT" >>"$dir/state"
}

redis_stop() {
  local dir="$1" port pass pid rdir="$1/redis"
  port="$(state_get "$dir" redis_port)"
  pass="$(redis_pass "$dir")"
  pid="$(cat "$rdir/redis.pid" 2>/dev/null || true)"
  if [ -n "$port" ] && REDISCLI_AUTH="$pass" redis_ping "$port"; then
    log "redis: stopping"
    REDISCLI_AUTH="$pass" timeout 10 redis-cli --no-auth-warning -h 127.0.0.1 -p "$port" shutdown nosave \
      >/dev/null 2>&1 || true
  fi
  if pid_alive_as "$pid" redis-server; then
    local i
    for i in $(seq 50); do pid_alive_as "$pid" redis-server || break; sleep 0.1; done
    if pid_alive_as "$pid" redis-server; then
      log "redis: still running; killing $pid"
      kill "$pid" 2>/dev/null || true
    fi
  fi
}

redis_start_again() {  # the same port and password; the queues come back empty
  local dir="$1" port rdir="$1/redis" logf="$1/redis/redis.log"
  port="$(state_get "$dir" redis_port)"
  log "redis: starting again on 127.0.0.1:$port"
  redis-server "$rdir/secret.conf" --port "$port" --bind 127.0.0.1 --save "" \
    --appendonly no --daemonize yes --dir "$rdir" --logfile "$logf" \
    --pidfile "$rdir/redis.pid" >/dev/null 2>>"$logf" || true
  REDISCLI_AUTH="$(redis_pass "$dir")" wait_for redis "$logf" - redis_ping "$port" \
    || { show_log_tail "$logf"; die "redis did not start again"; }
}

redis_status() {
  local dir="$1" port pass
  port="$(state_get "$dir" redis_port)"
  pass="$(redis_pass "$dir")"
  [ -n "$port" ] && REDISCLI_AUTH="$pass" redis_ping "$port"
}

# ------------------------------------------------------------------------------- minio

MINIO_PORT=""
MINIO_USER=""
MINIO_PASS=""

minio_ready() { curl -fsS -o /dev/null --max-time 2 "http://127.0.0.1:$1/minio/health/ready"; }

minio_start() {
  local dir="$1" attempt mdir="$1/minio" ports console pid
  [ -x "$MINIO_BIN" ] || die "MinIO binary $MINIO_BIN not found; run deploy/scripts/install-deps.sh (or set MINIO_BIN)"
  mkdir -p "$mdir/data"
  chmod 700 "$mdir"
  MINIO_USER="dream$(random_hex 8)"
  MINIO_PASS="$(random_hex 20)"
  local logf="$mdir/minio.log"
  for attempt in 1 2 3; do
    ports="$(free_ports 2)"
    MINIO_PORT="${ports% *}"
    console="${ports#* }"
    log "minio: starting on 127.0.0.1:$MINIO_PORT (console $console)"
    # Credentials through the environment (readable only by this user), not argv.
    MINIO_ROOT_USER="$MINIO_USER" MINIO_ROOT_PASSWORD="$MINIO_PASS" \
      MINIO_UPDATE=off MINIO_BROWSER=on \
      nohup "$MINIO_BIN" server "$mdir/data" --quiet \
        --address "127.0.0.1:$MINIO_PORT" --console-address "127.0.0.1:$console" \
        </dev/null >>"$logf" 2>&1 &
    pid=$!
    echo "$pid" >"$mdir/minio.pid"
    if wait_for minio "$logf" "$pid" minio_ready "$MINIO_PORT"; then
      break
    fi
    kill "$pid" 2>/dev/null || true
    if [ "$attempt" -lt 3 ] && log_says_port_in_use "$logf"; then
      log "minio: port $MINIO_PORT or $console was taken meanwhile, picking others"
      rotate_log "$logf" "$attempt"
      continue
    fi
    echo "services: error: minio did not start" >&2
    show_log_tail "$logf"
    return 1
  done
  echo "minio_port=$MINIO_PORT" >>"$dir/state"
  echo "minio_console_port=$console" >>"$dir/state"

  # Create the bucket with curl's SigV4 signing; credentials via a config on stdin. A busy
  # machine can report ready before the S3 layer takes writes (503): retry until the timeout.
  local code deadline=$((SECONDS + SERVICES_TIMEOUT))
  while :; do
    code="$(printf 'user = "%s:%s"\n' "$MINIO_USER" "$MINIO_PASS" | curl -sS -K - \
      --aws-sigv4 "aws:amz:us-east-1:s3" -X PUT -o /dev/null -w '%{http_code}' \
      "http://127.0.0.1:$MINIO_PORT/dream" 2>>"$logf" || true)"
    case "$code" in
      200|409) code=200; break ;;  # 409: the bucket exists already
      000|5??) [ "$SECONDS" -lt "$deadline" ] || break; sleep 0.5 ;;
      *) break ;;
    esac
  done
  if [ "$code" != 200 ]; then
    echo "services: error: could not create bucket dream (HTTP $code)" >&2
    show_log_tail "$logf"
    return 1
  fi
}

minio_stop() {
  local pid i
  pid="$(cat "$1/minio/minio.pid" 2>/dev/null || true)"
  if pid_alive_as "$pid" minio; then
    log "minio: stopping"
    kill "$pid" 2>/dev/null || true
    for i in $(seq 100); do pid_alive_as "$pid" minio || break; sleep 0.1; done
    if pid_alive_as "$pid" minio; then
      log "minio: still running after 10s; SIGKILL $pid"
      kill -9 "$pid" 2>/dev/null || true
    fi
  fi
}

minio_start_again() {  # the same data, ports and credentials
  local dir="$1" mdir="$1/minio" logf="$1/minio/minio.log" port console user pass pid
  port="$(state_get "$dir" minio_port)"
  console="$(state_get "$dir" minio_console_port)"
  user="$(sed -n 's/^export DREAM_S3_ACCESS_KEY=//p' "$dir/env")"
  pass="$(sed -n 's/^export DREAM_S3_SECRET_KEY=//p' "$dir/env")"
  log "minio: starting again on 127.0.0.1:$port"
  MINIO_ROOT_USER="$user" MINIO_ROOT_PASSWORD="$pass" MINIO_UPDATE=off MINIO_BROWSER=on \
    nohup "$MINIO_BIN" server "$mdir/data" --quiet \
      --address "127.0.0.1:$port" --console-address "127.0.0.1:$console" \
      </dev/null >>"$logf" 2>&1 &
  pid=$!
  echo "$pid" >"$mdir/minio.pid"
  wait_for minio "$logf" "$pid" minio_ready "$port" \
    || { show_log_tail "$logf"; die "minio did not start again"; }
}

minio_status() {
  local port
  port="$(state_get "$1" minio_port)"
  [ -n "$port" ] && minio_ready "$port" >/dev/null 2>&1
}

# --------------------------------------------------------------------------- toxiproxy

TOXIPROXY_PORT=""

toxiproxy_ready() { curl -fsS -o /dev/null --max-time 2 "http://127.0.0.1:$1/version"; }

toxiproxy_start() {  # optional: only when its binary is there (install-deps.sh builds it)
  local dir="$1" tdir="$1/toxiproxy" pid
  if [ ! -x "$TOXIPROXY_BIN" ]; then
    log "toxiproxy: $TOXIPROXY_BIN not found (run deploy/scripts/install-deps.sh); not started"
    return 0
  fi
  mkdir -p "$tdir"
  TOXIPROXY_PORT="$(free_ports 1)"
  log "toxiproxy: starting on 127.0.0.1:$TOXIPROXY_PORT"
  nohup "$TOXIPROXY_BIN" -host 127.0.0.1 -port "$TOXIPROXY_PORT" </dev/null \
    >>"$tdir/toxiproxy.log" 2>&1 &
  pid=$!
  echo "$pid" >"$tdir/toxiproxy.pid"
  if ! wait_for toxiproxy "$tdir/toxiproxy.log" "$pid" toxiproxy_ready "$TOXIPROXY_PORT"; then
    show_log_tail "$tdir/toxiproxy.log"
    return 1
  fi
  echo "toxiproxy_port=$TOXIPROXY_PORT" >>"$dir/state"
}

toxiproxy_stop() {
  local pid
  pid="$(cat "$1/toxiproxy/toxiproxy.pid" 2>/dev/null || true)"
  if pid_alive_as "$pid" toxiproxy; then
    log "toxiproxy: stopping"
    kill "$pid" 2>/dev/null || true
  fi
}

# ---------------------------------------------------------------------------- commands

stop_all() {
  local dir="$1"
  toxiproxy_stop "$dir"
  minio_stop "$dir"
  redis_stop "$dir"
  pg_stop "$dir"
}

START_DIR=""
on_start_exit() {
  local rc=$?
  if [ "$rc" -ne 0 ] && [ -n "$START_DIR" ]; then
    echo "services: start failed; stopping what started (logs kept in $START_DIR)" >&2
    stop_all "$START_DIR" || true
  fi
}

cmd_start() {
  local dir
  dir="$(abs_dir "$1")"
  if [ -e "$dir" ] && [ -n "$(ls -A "$dir" 2>/dev/null)" ]; then
    die "$dir exists and is not empty (stop it first: $0 stop $dir)"
  fi
  # Preflight: fail before starting anything when a binary is missing.
  local pgb
  pgb="$(pg_bin_dir)"
  [ -x "$pgb/initdb" ] && [ -x "$pgb/pg_ctl" ] || die "no initdb/pg_ctl in $pgb (set PG_BIN_DIR)"
  command -v redis-server >/dev/null 2>&1 && command -v redis-cli >/dev/null 2>&1 \
    || die "redis-server/redis-cli not found; run deploy/scripts/install-deps.sh"
  [ -x "$MINIO_BIN" ] || die "MinIO binary $MINIO_BIN not found; run deploy/scripts/install-deps.sh (or set MINIO_BIN)"
  command -v curl >/dev/null 2>&1 || die "curl not found"
  if is_root; then
    id postgres >/dev/null 2>&1 || die "running as root but there is no 'postgres' OS user to run PostgreSQL as"
  fi
  mkdir -p "$dir"
  # The postgres OS user must be able to enter DIR to reach DIR/pg.
  chmod 711 "$dir"
  : >"$dir/$MARKER"
  : >"$dir/state"
  local t0=$SECONDS

  START_DIR="$dir"
  trap on_start_exit EXIT
  # Called plainly (not with ||) so that set -e stays in force inside them.
  pg_start "$dir"
  redis_start "$dir"
  minio_start "$dir"
  toxiproxy_start "$dir"

  local q_dir
  q_dir="$(printf '%q' "$dir")"
  local envtext
  envtext="export DREAM_DATABASE_URL=postgresql+psycopg://dream:$PG_PASS@127.0.0.1:$PG_PORT/dream
export DREAM_BROKER_URL=redis://:$REDIS_PASS@127.0.0.1:$REDIS_PORT/0
export DREAM_S3_ENDPOINT=127.0.0.1:$MINIO_PORT
export DREAM_S3_ACCESS_KEY=$MINIO_USER
export DREAM_S3_SECRET_KEY=$MINIO_PASS
export DREAM_S3_BUCKET=dream
export DREAM_S3_SECURE=false
export DREAM_ENV=development
export DREAM_SERVICES_DIR=$q_dir"
  [ -z "$TOXIPROXY_PORT" ] || envtext="$envtext
export DREAM_TOXIPROXY_URL=http://127.0.0.1:$TOXIPROXY_PORT"
  (umask 077 && printf '%s\n' "$envtext" >"$dir/env")
  trap - EXIT
  log "all up in $((SECONDS - t0))s; env in $dir/env; stop with: $0 stop $dir"
  printf '%s\n' "$envtext"
}

cmd_stop() {
  local dir
  dir="$(abs_dir "$1")"
  if [ ! -d "$dir" ]; then
    log "$dir does not exist; nothing to stop"
    return 0
  fi
  [ -f "$dir/$MARKER" ] || die "$dir was not made by services.sh start (no $MARKER); refusing to touch it"
  stop_all "$dir"
  if [ "${KEEP_SERVICES_DIR:-0}" = 1 ]; then
    log "stopped; kept $dir"
  else
    rm -rf -- "$dir"
    log "stopped; removed $dir"
  fi
}

cmd_status() {
  local dir all=0
  dir="$(abs_dir "$1")"
  [ -f "$dir/$MARKER" ] || { echo "no services in $dir"; return 1; }
  if pg_status "$dir"; then echo "postgres: up 127.0.0.1:$(state_get "$dir" pg_port)"; else echo "postgres: down"; all=1; fi
  if redis_status "$dir"; then echo "redis: up 127.0.0.1:$(state_get "$dir" redis_port)"; else echo "redis: down"; all=1; fi
  if minio_status "$dir"; then echo "minio: up 127.0.0.1:$(state_get "$dir" minio_port) (console $(state_get "$dir" minio_console_port))"; else echo "minio: down"; all=1; fi
  return "$all"
}

cmd_one() {  # cmd_one stop|start DIR NAME
  local dir
  dir="$(abs_dir "$2")"
  [ -f "$dir/$MARKER" ] || die "$dir was not made by services.sh start (no $MARKER)"
  case "$1:$3" in
    stop:postgres) pg_stop "$dir" ;;
    stop:redis) redis_stop "$dir" ;;
    stop:minio) minio_stop "$dir" ;;
    start:postgres) pg_start_again "$dir" ;;
    start:redis) redis_start_again "$dir" ;;
    start:minio) minio_start_again "$dir" ;;
    *) usage ;;
  esac
}

case "${1:-}:$#" in
  start:2) cmd_start "$2" ;;
  stop:2) cmd_stop "$2" ;;
  status:2) cmd_status "$2" ;;
  stop-one:3) cmd_one stop "$2" "$3" ;;
  start-one:3) cmd_one start "$2" "$3" ;;
  *) usage ;;
esac

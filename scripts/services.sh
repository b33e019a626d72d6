#!/usr/bin/env bash
# start | stop | status of the local Prefect server, MLflow server and process worker, and of the
# private PostgreSQL cluster behind MLflow when BACKEND=postgres.
#
#   BACKEND=sqlite|postgres   MLflow's tracking store (default sqlite)
#   SECL_HOST                 bind address of both servers (default 127.0.0.1); anything but
#                             127.0.0.1/localhost/::1 needs authentication on both (see check_config)
#   SECL_PG_PORT              port of the private cluster on 127.0.0.1 (default 5433)
#   SECL_PG_DATA              its data directory (default $SECL_STATE/pg, or /var/tmp/secl-pg-<hash>
#                             when the postgres user cannot reach $SECL_STATE)
#   SECL_MLFLOW_ALLOWED_HOSTS passed to `mlflow server --allowed-hosts` when set
set -euo pipefail
. "$(dirname "$0")/env.sh"
RUN=$SECL_STATE/run LOGS=$SECL_STATE/logs
PG_PATH_FILE=$SECL_STATE/pg.path     # which data directory this state's cluster lives in
PG_PASSFILE=$SECL_STATE/pg.pgpass    # the generated password of role mlflow (libpq passfile, mode 600)
AUTH_INI=$SECL_STATE/mlflow/basic_auth.ini

die() { echo "[services] $*" >&2; exit "${EXIT:-1}"; }

alive() { # a pid file whose process exists and is not a zombie (PID 1 may reap late)
  local pid
  [ -f "$RUN/$1.pid" ] && pid=$(cat "$RUN/$1.pid") && kill -0 "$pid" 2>/dev/null \
    && [ "$(ps -o stat= -p "$pid" 2>/dev/null | cut -c1)" != Z ]
}

wait_http() { # name url seconds
  local i
  for i in $(seq 1 "$3"); do
    if curl -fsS -o /dev/null "$2" 2>/dev/null; then return 0; fi
    if ! alive "$1"; then echo "[services] $1 exited; last log lines:"; tail -20 "$LOGS/$1.log"; return 1; fi
    sleep 1
  done
  echo "[services] $1 did not answer at $2 within $3 s"; tail -20 "$LOGS/$1.log"; return 1
}

start_one() { # name health-url seconds command...
  local name=$1 url=$2 secs=$3; shift 3
  if alive "$name"; then echo "[services] $name already running (pid $(cat "$RUN/$name.pid"))"; return 0; fi
  if curl -fsS -o /dev/null "$url" 2>/dev/null; then
    echo "[services] something already answers at $url; refusing to start $name over it"; return 1
  fi
  setsid "$@" >"$LOGS/$name.log" 2>&1 < /dev/null &
  echo $! >"$RUN/$name.pid"
  wait_http "$name" "$url" "$secs"
  echo "[services] $name up (pid $(cat "$RUN/$name.pid"), log $LOGS/$name.log)"
}

# --- exposure and authentication ---------------------------------------------------------------

mlflow_auth_on() { [ -n "${MLFLOW_TRACKING_USERNAME:-}" ] || [ -n "${MLFLOW_TRACKING_PASSWORD:-}" ]; }
prefect_auth_on() { [ -n "${PREFECT_SERVER_API_AUTH_STRING:-}" ]; }

check_config() { # everything that can be refused is refused here, before anything starts
  case $BACKEND in sqlite|postgres) ;; *) EXIT=2 die "BACKEND='$BACKEND' is not one of: sqlite, postgres" ;; esac
  case $SECL_PG_PORT in ''|*[!0-9]*) EXIT=2 die "SECL_PG_PORT='$SECL_PG_PORT' is not a port number" ;; esac
  if mlflow_auth_on; then
    [ -n "${MLFLOW_TRACKING_USERNAME:-}" ] || EXIT=2 die "MLFLOW_TRACKING_PASSWORD is set but MLFLOW_TRACKING_USERNAME is empty; set both (the MLflow admin user) or neither"
    [ -n "${MLFLOW_TRACKING_PASSWORD:-}" ] || EXIT=2 die "MLFLOW_TRACKING_USERNAME='$MLFLOW_TRACKING_USERNAME' is set but MLFLOW_TRACKING_PASSWORD is empty; set both or neither"
    [ "${#MLFLOW_TRACKING_PASSWORD}" -ge 12 ] || EXIT=2 die "MLFLOW_TRACKING_PASSWORD is ${#MLFLOW_TRACKING_PASSWORD} characters long; MLflow's basic-auth app needs at least 12"
  fi
  if [ -n "${PREFECT_API_AUTH_STRING:-}" ] && [ "${PREFECT_API_AUTH_STRING}" != "${PREFECT_SERVER_API_AUTH_STRING:-}" ]; then
    EXIT=2 die "PREFECT_API_AUTH_STRING (clients) and PREFECT_SERVER_API_AUTH_STRING (server) differ; set one of them (the other follows) or both to the same 'user:password'"
  fi
  case $SECL_HOST in 127.0.0.1|localhost|::1|"[::1]") return 0 ;; esac
  local missing=()
  [ -n "${MLFLOW_TRACKING_USERNAME:-}" ] || missing+=(MLFLOW_TRACKING_USERNAME)
  [ -n "${MLFLOW_TRACKING_PASSWORD:-}" ] || missing+=(MLFLOW_TRACKING_PASSWORD)
  prefect_auth_on || missing+=(PREFECT_SERVER_API_AUTH_STRING)
  if [ "${#missing[@]}" -gt 0 ]; then
    cat >&2 <<MSG
[services] refusing to start: SECL_HOST='$SECL_HOST' binds Prefect and MLflow beyond this machine,
  and authentication is not configured (unset: ${missing[*]}).
  Either bind to loopback (SECL_HOST=127.0.0.1, the default) or set all of:
    MLFLOW_TRACKING_USERNAME, MLFLOW_TRACKING_PASSWORD   MLflow basic-auth admin (password >= 12 characters);
                                                         MLflow clients send the same two variables
    PREFECT_SERVER_API_AUTH_STRING='user:password'       Prefect API auth; clients send PREFECT_API_AUTH_STRING,
                                                         which defaults to it
MSG
    exit 2
  fi
}

write_auth_ini() { # MLflow basic-auth config: admin from MLFLOW_TRACKING_USERNAME/PASSWORD, users in sqlite
  local user=${MLFLOW_TRACKING_USERNAME//%/%%} pass=${MLFLOW_TRACKING_PASSWORD//%/%%}  # configparser interpolation
  (umask 077 && cat >"$AUTH_INI" <<INI
# Written by scripts/services.sh from MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD.
# admin_password only bootstraps the admin on the first start against an empty user store.
[mlflow]
default_permission = READ
database_uri = sqlite:///$SECL_STATE/mlflow/basic_auth.db
admin_username = $user
admin_password = $pass
authorization_function = mlflow.server.auth:authenticate_request_basic_auth
grant_default_workspace_access = false
# Without the cache every request re-hashes the password (PBKDF2, ~0.35 s per request measured on
# 2 cores), which slows a SECL round by minutes. One server worker, so no cross-worker staleness.
auth_cache_ttl_seconds = 300
INI
  )
  chmod 600 "$AUTH_INI"
}

flask_secret() { # CSRF key of the basic-auth app: MLFLOW_FLASK_SERVER_SECRET_KEY, else one stored (mode 600)
  if [ -n "${MLFLOW_FLASK_SERVER_SECRET_KEY:-}" ]; then printf '%s' "$MLFLOW_FLASK_SERVER_SECRET_KEY"; return 0; fi
  local f=$SECL_STATE/mlflow/flask_secret_key
  if [ ! -s "$f" ]; then (umask 077 && od -An -tx1 -N32 /dev/urandom | tr -d ' \n' >"$f"); fi
  chmod 600 "$f"
  cat "$f"
}

basic_token() { printf '%s' "$1" | base64 -w0; }

check_mlflow_login() { # the admin in basic_auth.db must accept the configured credentials
  local code
  code=$(printf 'header = "Authorization: Basic %s"\n' "$(basic_token "$MLFLOW_TRACKING_USERNAME:$MLFLOW_TRACKING_PASSWORD")" |
    curl -sS -K - -o /dev/null -w '%{http_code}' "$MLFLOW_TRACKING_URI/api/2.0/mlflow/experiments/search?max_results=1" || true)
  [ "$code" = 200 ] && return 0
  die "MLflow answered $code to MLFLOW_TRACKING_USERNAME='$MLFLOW_TRACKING_USERNAME' with MLFLOW_TRACKING_PASSWORD; the admin's password is set on the first start only (user store $SECL_STATE/mlflow/basic_auth.db): use the password of that first start, or stop, remove that file and start again"
}

# --- the private PostgreSQL cluster --------------------------------------------------------------

if [ "$(id -u)" -eq 0 ]; then AS=(runuser -u postgres --); else AS=(); fi

pg_newest_bindir() { # newest Debian PostgreSQL with initdb and pg_ctl, or nothing
  local f
  for f in /usr/lib/postgresql/*/bin/initdb; do
    if [ -x "$f" ] && [ -x "${f%/initdb}/pg_ctl" ]; then echo "${f%/initdb}"; fi
  done | sort -V | tail -1
}

pg_bindir_for() { # data-dir -> the bin dir that matches its PG_VERSION (or the newest for a new one)
  local ver bin
  if [ -s "$1/PG_VERSION" ]; then
    ver=$(cat "$1/PG_VERSION"); bin=/usr/lib/postgresql/$ver/bin
    [ -x "$bin/pg_ctl" ] || die "the cluster in $1 was initialised by PostgreSQL $ver, but $bin/pg_ctl is not installed; install postgresql-$ver, or remove $1 (this loses the MLflow runs stored there)"
    echo "$bin"
  else
    bin=$(pg_newest_bindir)
    [ -n "$bin" ] || die "BACKEND=postgres needs PostgreSQL's initdb, found none under /usr/lib/postgresql/<version>/bin; run scripts/install.sh (installs Debian's postgresql package) or use BACKEND=sqlite"
    echo "$bin"
  fi
}

as_pg() { (cd / && "${AS[@]}" "$@"); }  # postgres may not be able to enter the current directory

pg_choose_datadir() { # -> sets PGDATA_DIR; records it in pg.path
  local fallback
  fallback=/var/tmp/secl-pg-$(printf '%s' "$SECL_STATE" | sha256sum | cut -c1-16)
  if [ -n "${SECL_PG_DATA:-}" ]; then
    PGDATA_DIR=$SECL_PG_DATA
  elif [ -s "$PG_PATH_FILE" ]; then
    PGDATA_DIR=$(cat "$PG_PATH_FILE")
  else
    PGDATA_DIR=$SECL_STATE/pg
    if [ "${#AS[@]}" -gt 0 ] && ! as_pg test -x "$SECL_STATE"; then
      echo "[services] the postgres user cannot reach $SECL_STATE; the cluster's data goes to $fallback"
      PGDATA_DIR=$fallback
    elif [ "$(printf '%s' "$PGDATA_DIR/.s.PGSQL.$SECL_PG_PORT" | wc -c)" -gt 100 ]; then
      echo "[services] $PGDATA_DIR is too long a path for PostgreSQL's unix socket; the cluster's data goes to $fallback"
      PGDATA_DIR=$fallback
    fi
    if [ "$PGDATA_DIR" = "$fallback" ] && [ -e "$fallback" ]; then
      # Same hash, but this state has no pg.path: the state directory was recreated since.
      if [ -f "$fallback/postmaster.pid" ] && [ -s "$fallback/PG_VERSION" ] \
         && as_pg "$(pg_bindir_for "$fallback")/pg_ctl" status -D "$fallback" >/dev/null 2>&1; then
        die "$fallback (the cluster of an earlier $SECL_STATE) is still running; stop it with: ${AS[*]} $(pg_bindir_for "$fallback")/pg_ctl -D $fallback stop -m fast"
      fi
      echo "[services] removing $fallback, left by an earlier $SECL_STATE"
      rm -rf "$fallback"
    fi
  fi
  case $PGDATA_DIR in /*) ;; *) EXIT=2 die "SECL_PG_DATA='$PGDATA_DIR' must be an absolute path" ;; esac
  printf '%s\n' "$PGDATA_DIR" >"$PG_PATH_FILE"
}

pg_running() { [ -s "$1/PG_VERSION" ] && as_pg "$(pg_bindir_for "$1")/pg_ctl" status -D "$1" >/dev/null 2>&1; }
pg_pid_line() { sed -n "${2}p" "$1/postmaster.pid" 2>/dev/null || true; }  # 1: pid, 4: port

port_taken() { (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; }

pg_password() { # the stored password of role mlflow, generated (and stored, mode 600) once
  local pw=""
  if [ -s "$PG_PASSFILE" ]; then pw=$(cut -d: -f5- "$PG_PASSFILE"); fi
  if [ -z "$pw" ]; then
    pw=$(od -An -tx1 -N24 /dev/urandom | tr -d ' \n')   # 48 hex digits
    [ "${#pw}" -eq 48 ] || die "could not generate a password from /dev/urandom"
    (umask 077 && printf '127.0.0.1:*:mlflow:mlflow:%s\n' "$pw" >"$PG_PASSFILE")
  fi
  chmod 600 "$PG_PASSFILE"
  printf '%s' "$pw"
}

pg_start() {
  local data bin pid port q
  pg_choose_datadir; data=$PGDATA_DIR
  bin=$(pg_bindir_for "$data")
  if [ "${#AS[@]}" -gt 0 ]; then
    id -u postgres >/dev/null 2>&1 || die "running as root, the PostgreSQL server needs the 'postgres' system user (Debian's postgresql package creates it): run scripts/install.sh"
  fi
  if [ ! -s "$data/PG_VERSION" ]; then
    if [ "${#AS[@]}" -gt 0 ]; then install -d -m 700 -o postgres -g postgres "$data"; else mkdir -p -m 700 "$data"; fi
    echo "[services] initialising a private PostgreSQL $(basename "$(dirname "$bin")") cluster in $data"
    as_pg "$bin/initdb" -D "$data" -E UTF8 --locale=C --auth-local=peer --auth-host=scram-sha-256 \
      >"$LOGS/postgres-initdb.log" 2>&1 || { tail -20 "$LOGS/postgres-initdb.log"; die "initdb into $data failed (log $LOGS/postgres-initdb.log)"; }
    # The owner over the unix socket (inside the 0700 data dir), role mlflow over loopback TCP.
    as_pg tee "$data/pg_hba.conf" >/dev/null <<'HBA'
# Written by scripts/services.sh.
local  all     all                   peer
host   mlflow  mlflow  127.0.0.1/32  scram-sha-256
HBA
    printf "\ninclude_if_exists = 'secl.conf'\n" | as_pg tee -a "$data/postgresql.conf" >/dev/null
    printf '%s\n' "$SECL_STATE" | as_pg tee "$data/secl.state" >/dev/null
  fi
  ln -sfn "$data/postgres.log" "$LOGS/postgres.log"
  if pg_running "$data"; then
    pid=$(pg_pid_line "$data" 1); port=$(pg_pid_line "$data" 4)
    if [ "$port" != "$SECL_PG_PORT" ]; then
      die "the private PostgreSQL cluster in $data is already running (pid $pid, port $port, left from an earlier start?), but SECL_PG_PORT=$SECL_PG_PORT; run 'scripts/services.sh stop' first, or start with SECL_PG_PORT=$port"
    fi
    echo "[services] postgres already running (pid $pid, port $port, data $data)"
  else
    if port_taken "$SECL_PG_PORT"; then
      die "something already listens on 127.0.0.1:$SECL_PG_PORT; choose another SECL_PG_PORT (now '$SECL_PG_PORT') for the private PostgreSQL cluster"
    fi
    q=${data//\'/\'\'}
    as_pg tee "$data/secl.conf" >/dev/null <<CONF
# Written by scripts/services.sh on every start.
listen_addresses = '127.0.0.1'
port = $SECL_PG_PORT
unix_socket_directories = '$q'
password_encryption = 'scram-sha-256'
CONF
    as_pg "$bin/pg_ctl" -D "$data" -l "$data/postgres.log" -w -t 60 start >/dev/null \
      || { tail -20 "$data/postgres.log" 2>/dev/null || true; die "the private PostgreSQL cluster in $data did not start (log $LOGS/postgres.log)"; }
    echo "[services] postgres up (pid $(pg_pid_line "$data" 1), 127.0.0.1:$SECL_PG_PORT, data $data, log $LOGS/postgres.log)"
  fi
  # Role and database mlflow; the password is (re)set from the stored one on every start. Fed on
  # stdin so it shows up in no process list.
  local pw; pw=$(pg_password)
  as_pg "$bin/psql" -X -q -v ON_ERROR_STOP=1 -h "$data" -p "$SECL_PG_PORT" -d postgres >/dev/null <<SQL \
    || die "could not create role/database mlflow in the private PostgreSQL cluster ($data)"
DO \$\$ BEGIN
  IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = 'mlflow') THEN CREATE ROLE mlflow LOGIN; END IF;
END \$\$;
ALTER ROLE mlflow WITH LOGIN PASSWORD '$pw';
SELECT 'CREATE DATABASE mlflow OWNER mlflow' WHERE NOT EXISTS (SELECT FROM pg_database WHERE datname = 'mlflow')\gexec
SQL
}

pg_stop() {
  [ -s "$PG_PATH_FILE" ] || return 0
  local data; data=$(cat "$PG_PATH_FILE")
  if pg_running "$data"; then
    as_pg "$(pg_bindir_for "$data")/pg_ctl" -D "$data" stop -m fast -w -t 60 >/dev/null
    echo "[services] stopped postgres"
  fi
}

pg_status() {
  if [ ! -s "$PG_PATH_FILE" ]; then
    if [ "$BACKEND" = postgres ]; then echo "postgres: not initialised"; fi
    return 0
  fi
  local data; data=$(cat "$PG_PATH_FILE")
  if [ ! -s "$data/PG_VERSION" ]; then echo "postgres: not initialised (data $data)"
  elif pg_running "$data"; then echo "postgres: running (pid $(pg_pid_line "$data" 1), 127.0.0.1:$(pg_pid_line "$data" 4), data $data)"
  else echo "postgres: stopped (data $data)"; fi
}

# --- commands -------------------------------------------------------------------------------------

start() {
  check_config
  mkdir -p "$SECL_STATE/mlflow/artifacts"
  local store mlflow_env=(env -u MLFLOW_AUTH_ADMIN_USERNAME -u MLFLOW_AUTH_ADMIN_PASSWORD) mlflow_args=()
  if [ "$BACKEND" = postgres ]; then
    pg_start
    # Password from PGPASSFILE, not argv. The driver is named: SQLAlchemy 2.1's default for plain
    # postgresql:// is psycopg 3, while the project depends on psycopg2-binary.
    store="postgresql+psycopg2://mlflow@127.0.0.1:$SECL_PG_PORT/mlflow"
    mlflow_env+=(PGPASSFILE="$PG_PASSFILE")
  else
    store="sqlite:///$SECL_STATE/mlflow/mlflow.db"
  fi
  if alive mlflow && [ -f "$SECL_STATE/mlflow/backend" ] && [ "$(cat "$SECL_STATE/mlflow/backend")" != "$BACKEND" ]; then
    echo "[services] note: MLflow is already running on BACKEND=$(cat "$SECL_STATE/mlflow/backend"); BACKEND=$BACKEND applies after 'scripts/services.sh stop'"
  fi
  if mlflow_auth_on; then
    write_auth_ini
    mlflow_env+=(MLFLOW_AUTH_CONFIG_PATH="$AUTH_INI")
    mlflow_args+=(--app-name basic-auth)
  fi
  if [ -n "${SECL_MLFLOW_ALLOWED_HOSTS:-}" ]; then mlflow_args+=(--allowed-hosts "$SECL_MLFLOW_ALLOWED_HOSTS"); fi

  start_one prefect "$PREFECT_API_URL/health" 90 \
    "$VENV_BIN/prefect" server start --host "$SECL_HOST" --port "$PREFECT_PORT"
  if ! alive mlflow; then echo "$BACKEND" >"$SECL_STATE/mlflow/backend"; fi
  if mlflow_auth_on; then  # the basic-auth app's CSRF key: exported (not on a command line) after Prefect started
    local key; key=$(flask_secret); export MLFLOW_FLASK_SERVER_SECRET_KEY=$key
  fi
  # The first start on an empty database runs all of MLflow's migrations (a few seconds).
  start_one mlflow "$MLFLOW_TRACKING_URI/health" 180 \
    "${mlflow_env[@]}" "$VENV_BIN/mlflow" server --host "$SECL_HOST" --port "$MLFLOW_PORT" --workers 1 \
      --backend-store-uri "$store" \
      --artifacts-destination "$SECL_STATE/mlflow/artifacts" "${mlflow_args[@]}"
  if mlflow_auth_on; then check_mlflow_login; fi
}

worker() {
  "$VENV_BIN/prefect" work-pool inspect secl-process >/dev/null 2>&1 || \
    "$VENV_BIN/prefect" work-pool create secl-process --type process >/dev/null
  if alive worker; then echo "[services] worker already running"; return 0; fi
  cd "$SECL_ROOT"
  SECL_PROJECT_DIR=$SECL_ROOT setsid "$VENV_BIN/prefect" worker start --pool secl-process \
    >"$LOGS/worker.log" 2>&1 < /dev/null &
  echo $! >"$RUN/worker.pid"
  echo "[services] worker started (pid $(cat "$RUN/worker.pid"), log $LOGS/worker.log)"
}

stop() {
  local name pid
  for name in worker mlflow prefect; do
    if alive "$name"; then
      pid=$(cat "$RUN/$name.pid")
      kill -TERM -- "-$pid" 2>/dev/null || kill -TERM "$pid" 2>/dev/null || true
      for _ in $(seq 1 20); do kill -0 "$pid" 2>/dev/null || break; sleep 0.5; done
      kill -KILL -- "-$pid" 2>/dev/null || true
      echo "[services] stopped $name"
    fi
    rm -f "$RUN/$name.pid"
  done
  pg_stop
}

status() {
  local name
  for name in prefect mlflow worker; do
    if alive "$name"; then echo "$name: running (pid $(cat "$RUN/$name.pid"))"; else echo "$name: stopped"; fi
  done
  if [ -f "$SECL_STATE/mlflow/backend" ]; then echo "mlflow backend: $(cat "$SECL_STATE/mlflow/backend")"; fi
  pg_status
}

case "${1:-}" in
  start) start ;;
  worker) worker ;;
  stop) stop ;;
  status) status ;;
  *) echo "usage: $0 start|worker|stop|status"; exit 2 ;;
esac

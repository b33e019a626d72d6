#!/usr/bin/env bash
# start | stop | status of the local Prefect server, MLflow server and process worker.
set -euo pipefail
. "$(dirname "$0")/env.sh"
RUN=$SECL_STATE/run LOGS=$SECL_STATE/logs

alive() { [ -f "$RUN/$1.pid" ] && kill -0 "$(cat "$RUN/$1.pid")" 2>/dev/null; }

wait_http() { # name url seconds
  local i
  for i in $(seq 1 "$3"); do
    if curl -fsS -o /dev/null "$2" 2>/dev/null; then return 0; fi
    if ! alive "$1"; then echo "[services] $1 exited; last log lines:"; tail -20 "$LOGS/$1.log"; return 1; fi
    sleep 1
  done
  echo "[services] $1 did not answer at $2 within $3 s"; tail -20 "$LOGS/$1.log"; return 1
}

start_one() { # name health-url command...
  local name=$1 url=$2; shift 2
  if alive "$name"; then echo "[services] $name already running (pid $(cat "$RUN/$name.pid"))"; return 0; fi
  if curl -fsS -o /dev/null "$url" 2>/dev/null; then
    echo "[services] something already answers at $url; refusing to start $name over it"; return 1
  fi
  setsid "$@" >"$LOGS/$name.log" 2>&1 < /dev/null &
  echo $! >"$RUN/$name.pid"
  wait_http "$name" "$url" 90
  echo "[services] $name up (pid $(cat "$RUN/$name.pid"), log $LOGS/$name.log)"
}

start() {
  mkdir -p "$SECL_STATE/mlflow/artifacts"
  start_one prefect "$PREFECT_API_URL/health" \
    "$VENV_BIN/prefect" server start --host "$SECL_HOST" --port "$PREFECT_PORT"
  start_one mlflow "$MLFLOW_TRACKING_URI/health" \
    "$VENV_BIN/mlflow" server --host "$SECL_HOST" --port "$MLFLOW_PORT" --workers 1 \
      --backend-store-uri "sqlite:///$SECL_STATE/mlflow/mlflow.db" \
      --artifacts-destination "$SECL_STATE/mlflow/artifacts"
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
}

status() {
  local name
  for name in prefect mlflow worker; do
    if alive "$name"; then echo "$name: running (pid $(cat "$RUN/$name.pid"))"; else echo "$name: stopped"; fi
  done
}

case "${1:-}" in
  start) start ;;
  worker) worker ;;
  stop) stop ;;
  status) status ;;
  *) echo "usage: $0 start|worker|stop|status"; exit 2 ;;
esac

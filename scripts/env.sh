# Shared environment for the services, the worker and the CLI (sourced by the other scripts).
# Everything lives under .secl/ in the checkout; ports default to 4200 (Prefect) and 5000 (MLflow).
# BACKEND picks MLflow's tracking store: sqlite (a file under $SECL_STATE/mlflow) or postgres (a
# private PostgreSQL cluster that scripts/services.sh creates, on 127.0.0.1:$SECL_PG_PORT).
SECL_ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
export SECL_STATE=${SECL_STATE:-$SECL_ROOT/.secl}
export PREFECT_PORT=${PREFECT_PORT:-4200}
export MLFLOW_PORT=${MLFLOW_PORT:-5000}
export SECL_HOST=${SECL_HOST:-127.0.0.1}
export BACKEND=${BACKEND:-sqlite}
export SECL_PG_PORT=${SECL_PG_PORT:-5433}
# Clients reach a wildcard bind (0.0.0.0, ::) over loopback; IPv6 literals need brackets in URLs.
case $SECL_HOST in
  0.0.0.0) _secl_client_host=127.0.0.1 ;;
  ::|"[::]") _secl_client_host="[::1]" ;;
  \[*) _secl_client_host=$SECL_HOST ;;
  *:*) _secl_client_host="[$SECL_HOST]" ;;
  *) _secl_client_host=$SECL_HOST ;;
esac
export SECL_CLIENT_HOST=${SECL_CLIENT_HOST:-$_secl_client_host}
unset _secl_client_host
export PREFECT_HOME=${PREFECT_HOME:-$SECL_STATE/prefect}
export PREFECT_API_URL=${PREFECT_API_URL:-http://$SECL_CLIENT_HOST:$PREFECT_PORT/api}
export PREFECT_SERVER_ANALYTICS_ENABLED=false
# Flow runs started by the worker send a heartbeat this often; the zombie automation
# (python -m flows.cli ensure-automations) marks a run Crashed after 90 s without one, and
# Prefect's own default (180 s) would crash every run longer than that.
export PREFECT_FLOWS_HEARTBEAT_FREQUENCY=${PREFECT_FLOWS_HEARTBEAT_FREQUENCY:-30}
export PREFECT_UI_API_URL=${PREFECT_UI_API_URL:-$PREFECT_API_URL}
# Prefect API auth: the server checks PREFECT_SERVER_API_AUTH_STRING, clients (worker, CLI, flow
# runs) send PREFECT_API_AUTH_STRING; setting one of them sets the other (services.sh refuses two
# different values).
if [ -n "${PREFECT_SERVER_API_AUTH_STRING:-}" ] && [ -z "${PREFECT_API_AUTH_STRING:-}" ]; then
  export PREFECT_API_AUTH_STRING=$PREFECT_SERVER_API_AUTH_STRING
elif [ -n "${PREFECT_API_AUTH_STRING:-}" ] && [ -z "${PREFECT_SERVER_API_AUTH_STRING:-}" ]; then
  export PREFECT_SERVER_API_AUTH_STRING=$PREFECT_API_AUTH_STRING
fi
export MLFLOW_TRACKING_URI=${MLFLOW_TRACKING_URI:-http://$SECL_CLIENT_HOST:$MLFLOW_PORT}
export MLFLOW_DISABLE_TELEMETRY=true
export MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false
export MS_SKIP_ASSET_DOWNLOAD_PROMPT=1
if [ -z "${VK_ICD_FILENAMES:-}" ] && [ -f /usr/share/vulkan/icd.d/lvp_icd.json ] && [ ! -e /dev/nvidia0 ]; then
  export VK_ICD_FILENAMES=/usr/share/vulkan/icd.d/lvp_icd.json
fi
export SECL_CACHE=${SECL_CACHE:-$SECL_STATE/cache}
VENV_BIN=$SECL_ROOT/.venv/bin
mkdir -p "$SECL_STATE/logs" "$SECL_STATE/run"

# Shared environment for the services, the worker and the CLI (sourced by the other scripts).
# Everything lives under .secl/ in the checkout; ports default to 4200 (Prefect) and 5000 (MLflow).
SECL_ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
export SECL_STATE=${SECL_STATE:-$SECL_ROOT/.secl}
export PREFECT_PORT=${PREFECT_PORT:-4200}
export MLFLOW_PORT=${MLFLOW_PORT:-5000}
export SECL_HOST=${SECL_HOST:-127.0.0.1}
export PREFECT_HOME=${PREFECT_HOME:-$SECL_STATE/prefect}
export PREFECT_API_URL=${PREFECT_API_URL:-http://$SECL_HOST:$PREFECT_PORT/api}
export PREFECT_SERVER_ANALYTICS_ENABLED=false
export PREFECT_UI_API_URL=$PREFECT_API_URL
export MLFLOW_TRACKING_URI=${MLFLOW_TRACKING_URI:-http://$SECL_HOST:$MLFLOW_PORT}
export MLFLOW_DISABLE_TELEMETRY=true
export MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false
export MS_SKIP_ASSET_DOWNLOAD_PROMPT=1
if [ -z "${VK_ICD_FILENAMES:-}" ] && [ -f /usr/share/vulkan/icd.d/lvp_icd.json ] && [ ! -e /dev/nvidia0 ]; then
  export VK_ICD_FILENAMES=/usr/share/vulkan/icd.d/lvp_icd.json
fi
export SECL_CACHE=${SECL_CACHE:-$SECL_STATE/cache}
VENV_BIN=$SECL_ROOT/.venv/bin
mkdir -p "$SECL_STATE/logs" "$SECL_STATE/run"

#!/usr/bin/env bash
# make demo: servers -> work pool -> deployments -> automations -> worker -> pretrain if needed -> secl/loop.
# BACKEND=postgres puts MLflow's tracking store on a private PostgreSQL cluster (scripts/services.sh).
set -euo pipefail
. "$(dirname "$0")/env.sh"
PROFILE=${PROFILE:-default}
cd "$SECL_ROOT"
P="$VENV_BIN/prefect"

"$SECL_ROOT/scripts/services.sh" start
"$P" work-pool inspect secl-process >/dev/null 2>&1 || "$P" work-pool create secl-process --type process >/dev/null
# SECL_PROJECT_DIR must be unset here: the pull step resolves it from the worker's environment.
env -u SECL_PROJECT_DIR "$P" --no-prompt deploy --all >"$SECL_STATE/logs/deploy.log" 2>&1 \
  || { cat "$SECL_STATE/logs/deploy.log"; exit 1; }
echo "[demo] deployed secl/loop (nightly 02:00 UTC) and pretrain/offline"
"$VENV_BIN/python" -m flows.cli ensure-automations
"$SECL_ROOT/scripts/services.sh" worker

MODEL=$("$VENV_BIN/python" -c "from sentinel.config import loop_config as p; print(p('$PROFILE').tracking.model_name)")
if ! "$VENV_BIN/python" -m flows.cli has-model --profile "$PROFILE"; then
  echo "[demo] no '$MODEL@deployed' in the registry yet: running pretrain/offline (profile $PROFILE)"
  "$P" deployment run pretrain/offline -p profile="$PROFILE" --watch
fi
echo "[demo] running secl/loop (profile $PROFILE)"
"$P" deployment run secl/loop -p profile="$PROFILE" --watch

EXP=$("$VENV_BIN/python" -c "from sentinel.config import loop_config as p; print(p('$PROFILE').tracking.experiment)")
EXP_URL=$("$VENV_BIN/python" -c "
from mlflow.tracking import MlflowClient
from sentinel.tracking import ui_url
e = MlflowClient('$MLFLOW_TRACKING_URI').get_experiment_by_name('$EXP')
print(ui_url('$MLFLOW_TRACKING_URI', e.experiment_id) if e else '$MLFLOW_TRACKING_URI')")
cat <<MSG

[demo] done.
  MLflow UI:  $EXP_URL
              (experiment '$EXP': run 'lineage-$MODEL' draws sr/<setting> over rounds in its Model metrics tab;
               parent and round runs, the matrix, the HTML report under the parent run's report/; model '$MODEL'; store: $BACKEND)
  Report:     $VENV_BIN/python -m reports --experiment $EXP --out .secl/report
  Prefect UI: http://$SECL_CLIENT_HOST:$PREFECT_PORT  (deployment secl/loop with its nightly schedule)
  The servers and the worker keep running (the nightly schedule needs them); 'make stop' stops them.
MSG

#!/usr/bin/env bash
# make demo: servers -> work pool -> deployments -> worker -> pretrain if needed -> secl/loop.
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
"$SECL_ROOT/scripts/services.sh" worker

MODEL=$("$VENV_BIN/python" -c "from sentinel.config import loop_profile as p; print(p('$PROFILE').tracking.model_name)")
if ! "$VENV_BIN/python" -m flows.cli has-model --profile "$PROFILE"; then
  echo "[demo] no '$MODEL@deployed' in the registry yet: running pretrain/offline (profile $PROFILE)"
  "$P" deployment run pretrain/offline -p profile="$PROFILE" --watch
fi
echo "[demo] running secl/loop (profile $PROFILE)"
"$P" deployment run secl/loop -p profile="$PROFILE" --watch

cat <<MSG

[demo] done.
  MLflow UI:  http://$SECL_HOST:$MLFLOW_PORT   (experiment 'secl': parent run, round runs, matrix, heatmap; model '$MODEL')
  Prefect UI: http://$SECL_HOST:$PREFECT_PORT  (deployment secl/loop with its nightly schedule)
  The servers and the worker keep running (the nightly schedule needs them); 'make stop' stops them.
MSG

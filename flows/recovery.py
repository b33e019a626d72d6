"""Crashes end cleanly: Prefect's zombie automation, and reconciliation of what a crash left behind.

A flow-run process that dies outright (SIGKILL, the OOM killer, a lost machine) runs no
`except` block. Two mechanisms end what it left in Running:

1. Prefect: every flow run, subflows included, emits `prefect.flow-run.heartbeat` events every
   `PREFECT_FLOWS_HEARTBEAT_FREQUENCY` seconds (scripts/env.sh sets 30 for the worker and the
   CLI; Prefect's default is 180). The automation `ensure_zombie_automation` creates marks a flow
   run Crashed when its heartbeats stop for `zombie_after_s()` seconds (Prefect's documented
   zombie-flow recipe); `check_heartbeats` refuses to start a flow whose own heartbeats would be
   too slow for that window.
2. `reconcile`, at the start of every `secl` and `pretrain` flow run (and `python -m flows.cli
   reconcile`): subflows still Running under a parent that is already final are marked Crashed,
   and every MLflow run of the experiment still RUNNING whose `prefect.flow_run_id` names a flow
   run that is final (or unknown to Prefect) is marked FAILED, with the reason in `secl.error`.
"""
from __future__ import annotations

import os
from datetime import timedelta
from uuid import UUID

from mlflow.tracking import MlflowClient

ZOMBIE_AUTOMATION = "secl: crash flow runs whose heartbeats stopped"
ZOMBIE_AFTER_S = 90  # three missed heartbeats at the frequency scripts/env.sh sets (30 s)


def zombie_after_s() -> float:
    """The automation's window: `SECL_ZOMBIE_AFTER_S` if set (with a faster
    PREFECT_FLOWS_HEARTBEAT_FREQUENCY: `check_heartbeats` holds the two together), else 90 s."""
    raw = os.environ.get("SECL_ZOMBIE_AFTER_S")
    if raw is None:
        return float(ZOMBIE_AFTER_S)
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"SECL_ZOMBIE_AFTER_S: not a number of seconds: {raw!r}") from None
    if value <= 0:
        raise ValueError(f"SECL_ZOMBIE_AFTER_S: must be > 0, got {raw!r}")
    return value


def ensure_zombie_automation() -> str:
    """Create the zombie-flow automation unless one of that name exists; returns its id."""
    from prefect.automations import Automation
    from prefect.client.schemas.objects import StateType
    from prefect.events.actions import ChangeFlowRunState
    from prefect.events.schemas.automations import EventTrigger, Posture
    from prefect.events.schemas.events import ResourceSpecification

    try:
        return str(Automation.read(name=ZOMBIE_AUTOMATION).id)
    except ValueError:
        pass
    window = zombie_after_s()
    automation = Automation(
        name=ZOMBIE_AUTOMATION,
        description="A flow run that stops sending heartbeats (its process died) is marked Crashed.",
        trigger=EventTrigger(
            after={"prefect.flow-run.heartbeat"},
            expect={"prefect.flow-run.heartbeat", "prefect.flow-run.Completed", "prefect.flow-run.Failed",
                    "prefect.flow-run.Cancelled", "prefect.flow-run.Crashed"},
            match=ResourceSpecification({"prefect.resource.id": ["prefect.flow-run.*"]}),
            for_each={"prefect.resource.id"}, posture=Posture.Proactive, threshold=1,
            within=timedelta(seconds=window)),
        actions=[ChangeFlowRunState(state=StateType.CRASHED, force=True,
                                    message=f"no heartbeat for {window:g} s: the flow-run process died")],
    ).create()
    return str(automation.id)


def check_heartbeats() -> None:
    """Refuse to run where the zombie automation would take this flow run's own heartbeats for a
    death: heartbeats must come at least twice per automation window (Prefect's default is one
    per 180 s; scripts/env.sh sets PREFECT_FLOWS_HEARTBEAT_FREQUENCY=30)."""
    from prefect.automations import Automation
    from prefect.settings import get_current_settings

    try:
        window = Automation.read(name=ZOMBIE_AUTOMATION).trigger.within.total_seconds()
    except ValueError:
        return  # no automation on this server: nothing can crash a slow heartbeat
    freq = get_current_settings().flows.heartbeat_frequency
    if freq is not None and 2 * freq > window:
        raise ValueError(f"PREFECT_FLOWS_HEARTBEAT_FREQUENCY={freq}: the automation '{ZOMBIE_AUTOMATION}' marks "
                         f"a flow run Crashed after {window:.0f} s without a heartbeat, so this run would be crashed "
                         f"while alive; set PREFECT_FLOWS_HEARTBEAT_FREQUENCY to at most {int(window // 2)} "
                         f"(scripts/env.sh sets 30)")


def crash_orphaned_subflows() -> list[str]:
    """Mark Crashed every Running subflow whose parent flow run is already final."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (
        FlowRunFilter,
        FlowRunFilterParentTaskRunId,
        FlowRunFilterState,
        FlowRunFilterStateType,
    )
    from prefect.client.schemas.objects import StateType
    from prefect.states import Crashed

    crashed: list[str] = []
    with get_client(sync_client=True) as client:
        running = client.read_flow_runs(flow_run_filter=FlowRunFilter(
            state=FlowRunFilterState(type=FlowRunFilterStateType(any_=[StateType.RUNNING])),
            parent_task_run_id=FlowRunFilterParentTaskRunId(is_null_=False)))
        for fr in running:
            parent = client.read_flow_run(client.read_task_run(fr.parent_task_run_id).flow_run_id)
            if parent.state is not None and parent.state.is_final():
                client.set_flow_run_state(fr.id, Crashed(
                    message=f"parent flow run {parent.name} ({parent.id}) ended {parent.state.name} while this "
                            f"subflow was running (reconciled)"), force=True)
                crashed.append(str(fr.id))
    return crashed


def _prefect_state(flow_run_id: str) -> tuple[bool, str]:
    """(final, description) of a Prefect flow run; an unknown id counts as final."""
    from prefect.client.orchestration import get_client
    from prefect.exceptions import ObjectNotFound

    with get_client(sync_client=True) as client:
        try:
            fr = client.read_flow_run(UUID(flow_run_id))
        except (ObjectNotFound, ValueError):
            return True, f"Prefect flow run {flow_run_id} does not exist"
    if fr.state is None:
        return False, "no state"
    msg = f": {fr.state.message}" if fr.state.message else ""
    return fr.state.is_final(), f"Prefect flow run {fr.name} ({flow_run_id}) is {fr.state.name}{msg}"


def last_logged(client: MlflowClient, run) -> int:
    """When `run` last logged a metric (ms; its start without any): a crashed run's end, not the
    time a later flow run reconciles it, hours later if the machine stopped in between."""
    return max((m.timestamp for key in run.data.metrics for m in client.get_metric_history(run.info.run_id, key)),
               default=run.info.start_time)


def reconcile_mlflow(client: MlflowClient, experiment: str) -> list[str]:
    """Mark FAILED the RUNNING MLflow runs whose Prefect flow run is over, ended at their last logged
    metric (`last_logged`); returns their ids."""
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return []
    failed: list[str] = []
    for run in client.search_runs([exp.experiment_id], "attributes.status = 'RUNNING'", max_results=1000):
        fid = run.data.tags.get("prefect.flow_run_id")
        if not fid:
            continue
        final, why = _prefect_state(fid)
        if final:
            client.set_tag(run.info.run_id, "secl.status", "failed")
            client.set_tag(run.info.run_id, "secl.error", f"reconciled: {why}"[:4000])
            client.set_terminated(run.info.run_id, "FAILED", end_time=last_logged(client, run))
            failed.append(run.info.run_id)
    return failed


def reconcile(client: MlflowClient, experiment: str) -> dict[str, list[str]]:
    """Both sides, Prefect first (so MLflow sees the subflows' final states)."""
    subflows = crash_orphaned_subflows()
    runs = reconcile_mlflow(client, experiment)
    if subflows or runs:
        print(f"reconciled after a crash: {len(subflows)} orphaned subflow run(s) marked Crashed in Prefect, "
              f"{len(runs)} MLflow run(s) marked FAILED ({', '.join(runs) or '-'})")
    return {"subflows": subflows, "mlflow_runs": runs}

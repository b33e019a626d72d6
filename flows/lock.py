"""One writer per lineage: registration and alias moves hold a Prefect global concurrency lock.

Each registered model (a lineage) has a global concurrency limit `secl-lineage-<model>` with one
slot, so `pretrain/offline` and `secl/loop` never interleave their registry writes. The slot is
a lease that the holder renews; a holder that dies (SIGKILL, OOM) loses it within
`LEASE_S` seconds, so a crash never leaves the lineage locked.
"""
from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from prefect.concurrency.sync import concurrency

LEASE_S = 60.0


def lock_name(model_name: str) -> str:
    return f"secl-lineage-{model_name}"


def ensure_lock(model_name: str) -> str:
    """Create the lineage's one-slot limit if it does not exist yet (idempotent)."""
    from prefect.client.orchestration import get_client
    from prefect.exceptions import ObjectNotFound

    name = lock_name(model_name)
    with get_client(sync_client=True) as client:
        try:
            limit = client.read_global_concurrency_limit_by_name(name)
            if limit.limit != 1 or not limit.active:
                raise RuntimeError(f"Prefect global concurrency limit '{name}' exists with limit={limit.limit}, "
                                   f"active={limit.active}; the lineage lock needs limit=1 and active")
        except ObjectNotFound:
            client.upsert_global_concurrency_limit_by_name(name, 1)
    return name


@contextmanager
def writer(model_name: str, timeout_s: float) -> Iterator[None]:
    """Hold the lineage's writer lock; raises TimeoutError after `timeout_s` of waiting."""
    name = ensure_lock(model_name)
    print(f"lineage lock '{name}': acquiring")
    with concurrency(name, occupy=1, timeout_seconds=timeout_s, lease_duration=LEASE_S, strict=True):
        yield

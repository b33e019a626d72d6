"""Fan-out tasks start in the order the round submits them (`sentinel.secl.executor.submit_in_order`)."""
import time

import dask

from sentinel.secl.executor import submit_in_order


def test_each_submission_gets_a_lower_dask_priority_than_the_one_before():
    got = [submit_in_order(lambda: dask.get_annotations()["priority"]) for _ in range(5)]
    assert all(a > b for a, b in zip(got, got[1:]))
    assert "priority" not in dask.get_annotations()  # only inside the submission


def test_dask_runs_queued_tasks_by_that_priority():
    from distributed import Client, LocalCluster, wait

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as c, \
            Client(c) as client:
        gate = client.submit(time.sleep, 0.5, pure=False)  # holds the only thread while the rest queue
        # submitted at once (within fifo_timeout): without priorities their order would be a tie
        futures = [submit_in_order(lambda i=i: client.submit(started, i, pure=False)) for i in range(6)]
        wait([gate, *futures])
        starts = client.gather(futures)
    assert sorted(range(6), key=lambda i: starts[i]) == list(range(6))


def started(_i: int) -> float:
    return time.perf_counter()  # one process (processes=False): one clock

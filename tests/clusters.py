"""A one-worker Dask ``LocalCluster`` for the cluster tests (``distributed`` must be importable)."""

import contextlib

# Seconds the cluster tests wait for workers to come or tasks to go.
CLUSTER_WAIT = 120


@contextlib.contextmanager
def one_worker_cluster(worker_config):
    """``(cluster, client)``: a LocalCluster of one worker process, and a client
    of it once the worker is up. ``worker_config`` (``DASK_WORKER_CONFIG``)
    is held while the cluster lives, so the workers it restarts get it too."""
    import dask
    import distributed

    with dask.config.set(worker_config):
        with distributed.LocalCluster(n_workers=1, processes=True, threads_per_worker=1,
                                      dashboard_address=None, scheduler_port=0,
                                      silence_logs=40) as cluster:
            with distributed.Client(cluster) as client:
                client.wait_for_workers(1, timeout=CLUSTER_WAIT)
                yield cluster, client

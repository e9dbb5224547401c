"""Running the suite's units of work on a Dask cluster: the job function ``jobs.run_unit``, as
it is, on workers that may live on other machines (an optional extra:
``pip install -r requirements-cluster.txt``).

Why Dask: research groups already run it; the same client code drives a laptop's
``LocalCluster`` and a scheduler with workers on a Slurm or PBS cluster (started by hand or
by ``dask-jobqueue``); and it ships a plain Python function with its plain-data arguments,
which is what ``run_unit`` is (a list of ``vars(Job)`` dicts and ``vars(Suite)`` in, a dict
out). Nothing of the suite is written for Dask: ``jobs.run_units`` runs the same function on
a local process pool.

Without an address, ``run_units_on_cluster`` starts a ``LocalCluster`` of ``workers``
processes of one thread each and closes it at the end. With one, it connects to a running
scheduler:

    dask scheduler                                             # prints tcp://HOST:8786
    dask worker tcp://HOST:8786 --nthreads 1 --nworkers N      # on each machine, N jobs side by side

Each worker machine needs this project checked out at the same path as the machine that
submits, with ``requirements-cluster.txt`` installed, and the worker started with that
checkout importable (``cd CHECKOUT && PYTHONPATH=$PWD dask worker ...``). Every worker reads
and writes the command's ``--out`` and ``--runs`` (records, fingerprints, run folders, the
shared pretrainings), so both must lie on a filesystem that all machines share, mounted at
the same path; they are made absolute on the submitting machine. The records and the
fingerprint ledger are updated under ``flock``; a run folder's lock names a process of one
machine, so run one command at a time against a shared ``--runs``. One thread per worker
(``--nthreads 1``) runs one unit at a time; each unit sets its own torch threads
(``Suite.threads``, part of the train key).
"""
from __future__ import annotations

import os

from . import jobs

INSTALL = "pip install -r requirements-cluster.txt"


def run_units_on_cluster(payload: list[tuple[list, dict]], address: str | None, workers: int,
                         on_done=lambda result: None) -> list[dict]:
    """Run ``jobs.run_unit(*item)`` for each item of ``payload`` (a unit's job dicts and the
    suite dict, as ``jobs.run_units`` builds them, longest first) on the Dask scheduler at
    ``address``, or on a ``LocalCluster`` of ``workers`` one-thread processes started here when
    ``address`` is None. Calls ``on_done`` with each unit's result as it finishes and returns
    the results in the order they finished. Closes the client, and the cluster it started."""
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as e:
        missing = e.name or "distributed"
        raise ValueError(f"running the suite on a Dask cluster needs the module {missing!r}, which is not "
                         f"installed; accepted: {INSTALL}") from None
    if address is None and workers < 1:
        raise ValueError(f"workers={workers}; accepted: an integer >= 1 (the processes of the local cluster)")
    # The workers may run in other folders: they are given the folders as absolute paths.
    payload = [(unit, {**suite, "out": os.path.abspath(suite["out"]), "runs": os.path.abspath(suite["runs"])})
               for unit, suite in payload]
    cluster = None if address is not None else LocalCluster(n_workers=workers, threads_per_worker=1,
                                                            processes=True)
    results = []
    try:
        with Client(address if cluster is None else cluster) as client:
            # Higher priority first: the scheduler starts the units in the payload's order.
            futures = [client.submit(jobs.run_unit, unit, suite, pure=False, priority=len(payload) - i)
                       for i, (unit, suite) in enumerate(payload)]
            for i, future in enumerate(as_completed(futures)):
                results.append(future.result())
                print(f"=== {i + 1}/{len(futures)} units done: "
                      f"{', '.join(results[-1]['ran']) or results[-1]['left'] or 'nothing to run'}", flush=True)
                on_done(results[-1])
    finally:
        if cluster is not None:
            cluster.close()
    return results

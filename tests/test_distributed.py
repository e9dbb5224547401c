"""Tests of benchmarks/paper_tables/distributed.py: the suite's job function on a Dask cluster.

* Without the optional extra, the cluster engine refuses with the line that installs it.
* On a local cluster of two worker processes, two tiny real units (one job each) run, one per
  worker: each reports its job, the records file holds one record per job, and the callback
  sees each unit's result. (A monkeypatch does not reach worker processes, so the units are
  real, at the fingerprints' tiny sizes.)
"""
import sys

import pytest

from benchmarks.paper_tables import distributed as dist
from benchmarks.paper_tables import jobs, keys, records, spec

INSTALL = "pip install -r requirements-cluster.txt"


def test_without_distributed_the_engine_names_the_install_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # an import of it fails, as when absent
    with pytest.raises(ValueError, match="'distributed'.*accepted: pip install -r requirements-cluster.txt"):
        dist.run_units_on_cluster([], None, 2)


def test_two_units_run_on_a_local_two_worker_cluster(tmp_path):
    pytest.importorskip("distributed", reason=f"the cluster engine is an optional extra: {INSTALL}")
    suite = jobs.Suite(out=str(tmp_path / "out"), runs=str(tmp_path / "runs"), steps=2, episodes=50, threads=1,
                       fast=True)
    units = [[spec.Job("frame", "MoveBlockToOtherGrid", 1, 4, 10)],
             [spec.Job("intent_cnn", "MoveBlockToOtherGrid", 1, 4, 10)]]
    keys.Keys(suite.out).ensure([job for unit in units for job in unit])  # the workers read the ledger
    payload = [([vars(job) for job in unit], vars(suite)) for unit in units]
    seen = []
    results = dist.run_units_on_cluster(payload, None, 2, seen.append)
    names = sorted(job.name() for unit in units for job in unit)
    assert sorted(name for r in results for name in r["ran"]) == names
    assert all(r["left"] == "" and len(r["ran"]) == 1 for r in results)
    assert sorted(map(str, seen)) == sorted(map(str, results)) and len(seen) == 2
    stored = records.RecordStore(suite.out).read()
    assert sorted(spec.Job(r["row"], r["group"], r["cue_lag"], r["replan"], r["seed"]).name() for r in stored) == names

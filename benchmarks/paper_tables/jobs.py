"""Running the suite's jobs: each training once (under its train key), each evaluation once (under
its eval key), on a pool of worker processes.

A *unit of work* is one training and the evaluations that read it: the jobs that differ only
in r share their policy (training never reads r), so the replan table trains each row once and
runs it at every r. A unit trains into ``<runs>/train/<name>-<train key>`` unless a finished
training of that key is there (resumed from its checkpoints if it stopped part-way), then
evaluates each of its jobs that has no record counting for it (``keys.Keys.record_key``) and
appends the records to ``<out>/records.json`` (``records.RecordStore``). The geometry
pretrainings are shared across units through ``<runs>/stages`` (train_toy's stage cache).

``run_units`` runs the units longest first (estimated from the committed job times) on
``workers`` processes, one torch thread each unless told otherwise; processes of separate
commands may share one ``--out`` and ``--runs``: a training another process holds (its run
folder's lock) is left to it. ``run_unit`` is the one job function: it takes plain data and
returns plain data, so any process pool or cluster engine can run it (``distributed.py``).
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import multiprocessing
import os
import statistics
import subprocess
import sys
import threading
import time

import intentvla_mini as ivm
import intentvla_policy as ivp
import train_toy
from run_utils import FileLock, RunLock, read_json, write_json

from . import spec
from .keys import Keys, config_hash, key_of
from .records import RecordStore, job_of

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
JOB_SECONDS_FILE = "job_seconds.json"  # <out>: each finished job's wall seconds, by job name
TRAIN_SECONDS_FILE = "train_seconds.json"  # in a training folder: the wall time its training took
CLOCK_POLL_S = 5.0  # how often a running training's clock looks for a new checkpoint


@dataclasses.dataclass(frozen=True)
class Suite:
    """What every job of one command shares: its folders and sizes."""

    out: str
    """Results folder: records, fingerprints, tables, figures."""
    runs: str
    """Where trainings (run folders) and the pretrainings' stage cache go."""
    steps: int
    """Optimiser steps of every policy."""
    episodes: int
    """Closed-loop evaluation episodes per task."""
    threads: int
    """Torch threads of each job (>= 1: it is part of the train key)."""
    fast: bool = False
    """Tiny sizes everywhere (``spec.FAST_SIZES``)."""


def job_cfg(job: spec.Job, suite: Suite, out: str = "") -> train_toy.TrainConfig:
    cfg = spec.job_config(job, suite.steps, suite.episodes, suite.threads, suite.fast, out)
    return dataclasses.replace(cfg, stage_cache=os.path.join(suite.runs, "stages"))


def training_job(job: spec.Job) -> spec.Job:
    """The job whose training ``job`` reads (the same job at the training's r)."""
    return dataclasses.replace(job, replan=spec.TRAIN_REPLAN)


def training_of(job: spec.Job, suite: Suite, keys: Keys) -> tuple[spec.Job, str | None, str]:
    """The training ``job`` reads: its job (at the training's r), its train key under this code
    and its run folder, ``<runs>/train/<name>-<train key>``."""
    tjob = training_job(job)
    key = keys.train_key(tjob, job_cfg(tjob, suite))
    lag = "bench" if job.cue_lag == 0 else str(job.cue_lag)
    return tjob, key, os.path.join(suite.runs, "train", f"seed{job.seed}-{job.group}-lag{lag}-{job.row}-{key}")


def counted(job: spec.Job, suite: Suite, keys: Keys, records: list[dict]) -> list[dict]:
    """The records that count for ``job`` under this code: its own, made with this job's sizes,
    under the eval key this code computes for it (none while its fingerprints are unknown)."""
    cfg = job_cfg(job, suite)
    want = keys.eval_key(job, cfg, keys.train_key(job, cfg))
    if want is None:
        return []
    wanted_hash = config_hash(cfg)
    mine = [r for r in records if job_of(r) == (job.row, job.group, job.cue_lag, job.replan, job.seed)
            and r["train_steps"] == cfg.steps and r["n_episodes"] == cfg.eval_episodes
            and r.get("config_hash", wanted_hash) == wanted_hash]  # a record made before keys has none
    return [r for r in mine if keys.record_key(r, job, cfg) == want]


def trained_policy_dir(job: spec.Job, suite: Suite, keys: Keys | None = None) -> str | None:
    """The folder of ``job``'s finished trained policy under this code, or None: trained at the
    suite's thread count, else at any other from 1 to the cores (for a script that reads the
    policy, e.g. to trace it, any of them is this job's)."""
    keys = keys or Keys(suite.out)
    keys.ensure([training_job(job)])
    for threads in dict.fromkeys([suite.threads, *range(1, (os.cpu_count() or 1) + 1)]):
        at = dataclasses.replace(suite, threads=threads)
        tjob, _, folder = training_of(job, at, keys)
        if not train_toy.run_folder_mismatch(_training_cfg(tjob, at, folder)):
            return os.path.join(folder, spec.ROWS[job.row].variant)
    return None


def _training_cfg(tjob: spec.Job, suite: Suite, folder: str) -> train_toy.TrainConfig:
    return dataclasses.replace(job_cfg(tjob, suite, folder), eval_episodes=0)


def run_unit(jobs: list, suite: dict) -> dict:
    """Train once (unless done) and evaluate each of ``jobs`` (one training's jobs, as
    ``vars(Job)`` dicts) that no record counts for; ``suite`` is ``vars(Suite)``. Returns
    {"ran": [job names evaluated now], "left": why a training was left to another process, or ''}.
    Plain data in and out, so that any pool or cluster engine can call it."""
    suite = Suite(**suite)
    jobs = [spec.Job(**j) for j in jobs]
    import torch
    torch.set_num_threads(suite.threads)
    keys, store = Keys(suite.out), RecordStore(suite.out)
    keys.ensure(jobs)  # done already where the command started; a cluster worker may start bare
    records = store.read()
    todo = [job for job in jobs if not counted(job, suite, keys, records)]
    if not todo:
        return {"ran": [], "left": ""}
    tjob, train_key, folder = training_of(todo[0], suite, keys)
    cfg = _training_cfg(tjob, suite, folder)
    train_seconds = 0.0
    if train_toy.run_folder_mismatch(cfg):  # not trained yet (or stopped part-way)
        owner = RunLock(folder).busy()
        if owner is not None:
            return {"ran": [], "left": f"{folder} is in use by process {owner}; it is left to that run"}
        train_seconds = train(cfg)
    ran = []
    for job in todo:
        t0 = time.time()
        new = evaluate(job, suite, folder, keys, train_key)
        store.append(new)
        seconds = (train_seconds if not ran else 0.0) + time.time() - t0
        ran.append(job.name())
        with FileLock(os.path.join(suite.out, JOB_SECONDS_FILE + ".lock")):
            path = os.path.join(suite.out, JOB_SECONDS_FILE)
            kept = read_json(path) if os.path.exists(path) else {}
            kept[job.name()] = seconds
            write_json(path, kept)
    return {"ran": ran, "left": ""}


def check_training_folder(cfg: train_toy.TrainConfig) -> None:
    """Refuse a training folder that holds a run of other settings than its name (its train key)
    says: only a hand-made or damaged one can."""
    other = os.path.exists(os.path.join(cfg.out, "run.json")) and train_toy.run_folder_mismatch(cfg, False)
    if other:
        raise ValueError(f"{cfg.out}: not the training its name says ({other.split('; accepted')[0]}); accepted: "
                         "that folder removed, or another --runs")


def check_training_folders(jobs: list, suite: Suite, keys: Keys) -> None:
    """``check_training_folder`` for the training of every unit of ``jobs``, before any work."""
    for unit in units_of(jobs):
        tjob, _, folder = training_of(unit[0], suite, keys)
        check_training_folder(_training_cfg(tjob, suite, folder))


def train(cfg: train_toy.TrainConfig) -> float:
    """Train (train_toy, no evaluation) into ``cfg.out``, resumed if it stopped part-way; returns
    the training's wall seconds over all its parts, also kept in the folder (written again at
    each checkpoint, so a job killed outright keeps the time its resume does not redo)."""
    check_training_folder(cfg)
    partial = os.path.exists(os.path.join(cfg.out, "run.json"))
    path = os.path.join(cfg.out, TRAIN_SECONDS_FILE)
    before = read_json(path)["seconds"] if partial and os.path.exists(path) else 0.0
    policy_dir = os.path.join(cfg.out, cfg.variants()[0])
    kept = [os.path.join(policy_dir, name) for name in ("checkpoint.pt", "model.pt")]
    t0 = time.time()
    stop = threading.Event()
    clock = threading.Thread(target=keep_time_at_checkpoints, args=(path, before, t0, kept, stop), daemon=True)
    clock.start()
    try:  # a resumed training's time adds up over its parts
        train_toy.run(dataclasses.replace(cfg, resume=partial))
    finally:
        stop.set()
        clock.join()
        total = before + time.time() - t0
        write_json(path, {"seconds": total})
    return total


def keep_time_at_checkpoints(path: str, before: float, t0: float, kept: list[str], stop: threading.Event) -> None:
    """Until ``stop``: each time one of ``kept`` (the files a resume starts from) is written
    anew, write the training's time up to that write into ``path``. A job killed outright
    (SIGKILL, the end of a session) then keeps the time of the work its resume will not do
    again; the steps after its last checkpoint are done again, and counted, by the resumed
    part. (A kill within CLOCK_POLL_S of a checkpoint loses that checkpoint's time.)"""
    last = None
    while not stop.wait(CLOCK_POLL_S):
        written = [os.path.getmtime(f) for f in kept if os.path.exists(f)]
        newest = max(written, default=None)
        if newest is not None and newest > t0 and newest != last:
            last = newest
            write_json(path, {"seconds": before + newest - t0})


def evaluate(job: spec.Job, suite: Suite, folder: str, keys: Keys, train_key: str) -> list[dict]:
    """``job``'s records: its trained policy (in ``folder``) run at the job's r on each task."""
    variant = spec.ROWS[job.row].variant
    cfg = job_cfg(job, suite, folder)
    policy = ivp.IntentVLAPolicy.from_pretrained(os.path.join(folder, variant))
    policy.config = dataclasses.replace(policy.config, n_action_steps=job.replan)
    log = read_json(os.path.join(folder, variant, "train_log.json"))
    stage = {"demos": demos_key(cfg), **log.get("stage_keys", {}), "train": train_key,
             "eval": keys.eval_key(job, cfg, train_key)}
    out = []
    for r in train_toy.evaluation_records(cfg, variant, policy, log):
        rec = {k: v for k, v in r.items() if k != "config"}
        rec.update(row=job.row, group=job.group, cue_lag=job.cue_lag, task_cue_lag=r.get("cue_lag"),
                   replan=job.replan, train_steps=cfg.steps, train_steps_per_s=_steps_per_s(cfg.steps, log),
                   eval_key=stage["eval"], stage_keys=stage, config_hash=config_hash(cfg),
                   threads=cfg.threads, versions=keys.versions, source=keys.source)
        out.append(rec)
    return out


def demos_key(cfg: train_toy.TrainConfig) -> str:
    """The key of a job's demos: what ``toy_env.collect_demos`` caches them under (the tasks, their
    number, seed, image size, perturbation and cue lags, and the task code)."""
    import toy_env
    return key_of("demos", [(t, cfg.task_cue_lag(t)) for t in cfg.task_ids()], cfg.n_demos, cfg.seed,
              cfg.model.image_size, cfg.demo_perturb, toy_env._source_hash())


def _steps_per_s(steps: int, log: dict) -> float:
    seconds = log.get("train_seconds")
    return steps / seconds if seconds and math.isfinite(seconds) and seconds > 0 else float("nan")


def units_of(jobs: list) -> list[list]:
    """The jobs grouped by the training they read, in the order of their first job."""
    units: dict = {}
    for job in jobs:
        units.setdefault(training_job(job), []).append(job)
    return list(units.values())


def estimated_seconds(unit: list, kept: dict) -> float:
    """A unit's cost for ordering the pool: the median committed time of its row's jobs (a
    training and an evaluation each), else 1."""
    row = unit[0].row
    times = [v for k, v in kept.items() if k.rsplit("/", 1)[-1] == row and v]
    return (statistics.median(times) if times else 1.0) * (1 + 0.05 * (len(unit) - 1))


def run_units(jobs: list, suite: Suite, workers: int, on_done=lambda result: None, scheduler: str | None = None,
              engine: str = "local") -> list[dict]:
    """Run every unit of ``jobs`` longest first on ``workers`` processes (this one if 1), or with
    ``engine`` 'dask' on a Dask cluster (``scheduler``'s, else a local one of ``workers``),
    calling ``on_done`` after each."""
    path = os.path.join(suite.out, JOB_SECONDS_FILE)
    kept = read_json(path) if os.path.exists(path) else {}
    units = sorted(units_of(jobs), key=lambda u: -estimated_seconds(u, kept))
    payload = [([vars(j) for j in unit], vars(suite)) for unit in units]
    if engine == "dask":
        from .distributed import run_units_on_cluster  # imported here: it imports this module
        return run_units_on_cluster(payload, scheduler, workers, on_done)
    results = []
    if workers == 1:
        for i, args in enumerate(payload):
            print(f"\n=== unit {i + 1}/{len(payload)}: {', '.join(spec.Job(**j).name() for j in args[0])}", flush=True)
            results.append(run_unit(*args))
            on_done(results[-1])
        return results
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(run_unit, *args) for args in payload]
        for i, future in enumerate(concurrent.futures.as_completed(futures)):
            results.append(future.result())
            print(f"=== {i + 1}/{len(futures)} units done: {', '.join(results[-1]['ran']) or results[-1]['left'] or 'nothing to run'}",
                  flush=True)
            on_done(results[-1])
    return results


def efficiency_calls(fast: bool) -> int:
    return 3 if fast else 60


def efficiency_key(fast: bool, keys: Keys) -> str:
    """The efficiency table's key: the model, policy and benchmark code, the calls timed, the versions."""
    from run_utils import code_hash
    code = code_hash([ivm.__file__, ivp.__file__, os.path.join(ROOT, "benchmarks", "bench_model.py")])
    return key_of("efficiency", code, efficiency_calls(fast), keys.versions)


def run_efficiency(fast: bool) -> list[dict]:
    """The efficiency table's rows from bench_model.py (a fresh process per row)."""
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "bench_model.py"), "--json", "--calls",
           str(efficiency_calls(fast))]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT).stdout
    return json.loads(out.strip().splitlines()[-1])

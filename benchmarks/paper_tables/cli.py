"""The command line of the paper-tables suite: which tables, seeds and sizes; run what does not
count yet on a pool of workers; render the tables from the records after each unit of work."""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import cli_checks
from run_utils import FileLock, read_json, write_json

from . import jobs as jobs_mod
from .keys import Keys, prove
from .records import RecordStore
from .render import write_outputs
from .spec import FAMILY_GROUPS, FAST_GROUP, READS_MAIN, ROWS, SUITE_SEEDS, SUITE_STEPS, TABLE_ORDER, TABLES, jobs_to_run

ROOT = jobs_mod.ROOT


def build_parser() -> argparse.ArgumentParser:
    ap = cli_checks.ArgumentParser(
        description="Train and evaluate every row of the paper's tables at toy scale, and render them as "
                    "markdown and figures. Each training and evaluation is stored under a key of what it "
                    "depends on (its settings and a fingerprint of the code it runs): what counts already is "
                    "not run again, on this machine or from the committed records.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--seeds", type=cli_checks.int_range(0), nargs="+", default=list(SUITE_SEEDS),
                    help="seeds of every job (0-9 were used to develop and report the default job)")
    ap.add_argument("--tables", nargs="+", default=list(TABLE_ORDER), choices=TABLE_ORDER,
                    help="tables to run and render (targets, icc and p_switch read the main table's jobs too)")
    ap.add_argument("--groups", nargs="+", choices=FAMILY_GROUPS, help="run only the jobs on these families")
    ap.add_argument("--rows", nargs="+", choices=tuple(ROWS),
                    help="run only the jobs of these rows (e.g. leave out the slow raw-frame rows)")
    ap.add_argument("--steps", type=cli_checks.int_range(1), default=SUITE_STEPS,
                    help="optimiser steps of every policy (the same for all rows)")
    ap.add_argument("--episodes", type=cli_checks.int_range(1), default=50, help="closed-loop evaluation episodes per task")
    ap.add_argument("--workers", type=cli_checks.int_range(1), default=os.cpu_count() or 1,
                    help="worker processes running jobs side by side, longest first (default: the cores)")
    ap.add_argument("--threads", type=cli_checks.int_range(0), default=0,
                    help="torch threads per worker (0: the cores shared out over the workers); the thread "
                         "count changes numbers bit for bit, so it is part of each training's key")
    ap.add_argument("--engine", choices=("local", "dask"), default="local",
                    help="local: a process pool of --workers; dask: a Dask cluster (pip install -r "
                         "requirements-cluster.txt), a local one of --workers processes unless --scheduler")
    ap.add_argument("--scheduler", metavar="ADDRESS",
                    help="with --engine dask: the scheduler to send units to (tcp://HOST:8786); --out and --runs "
                         "must lie on a filesystem every worker shares, at the same path, and --threads must be given")
    ap.add_argument("--out", default=cli_checks.project_path("results", "paper_tables"),
                    help="results folder: records, fingerprints, tables, figures")
    ap.add_argument("--runs", default=cli_checks.project_path("runs", "paper_tables"),
                    help="where trainings (run folders, checkpoints) and the shared pretrainings go")
    ap.add_argument("--render", action="store_true",
                    help="run nothing: render the tables from the records that count for this code")
    ap.add_argument("--prove", metavar="COMMIT",
                    help="run nothing: check with the stage fingerprints that the code of COMMIT computes what "
                         "this code computes for the tables' jobs (its records then count), and say what differs")
    ap.add_argument("--fast", action="store_true",
                    help="tiny everything, one group per table: runs every code path in a few minutes "
                         "(its numbers mean nothing; written under runs/paper_tables_fast by default)")
    return ap


@cli_checks.command
def main(argv=None) -> None:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.fast:  # one seed; nothing written beside the real results
        args.seeds = args.seeds[:1]
        if args.out == ap.get_default("out"):
            args.out = cli_checks.project_path("runs", "paper_tables_fast")
        if args.runs == ap.get_default("runs"):
            args.runs = os.path.join(args.out, "runs")
    if args.scheduler and (args.engine != "dask" or not args.threads):
        ap.error(f"--scheduler={args.scheduler} with --engine={args.engine}, --threads={args.threads}; accepted: "
                 "--engine dask and --threads >= 1 (the workers' thread count is part of each training's key)")
    command = "python -m benchmarks.paper_tables " + " ".join(argv if argv is not None else sys.argv[1:])
    tables = {n: TABLES[n] for n in args.tables if n in TABLES}
    if any(name in args.tables for name in READS_MAIN) and "main" not in tables:
        tables["main"] = TABLES["main"]  # they read its jobs
    if args.fast:  # one short task for every table (so most tables share jobs), one lag, two intervals
        tables = {n: dataclasses.replace(t, groups=(FAST_GROUP,), cue_lags=t.cue_lags[:1], replans=t.replans[-2:])
                  for n, t in tables.items()}
    threads = args.threads or max(1, (os.cpu_count() or 1) // args.workers)
    suite = jobs_mod.Suite(args.out, args.runs, args.steps, args.episodes, threads, args.fast)
    os.makedirs(args.out, exist_ok=True)
    every = jobs_to_run(tables, args.seeds)
    if args.prove:
        differ = prove(args.prove, args.out, every, args.steps, args.episodes)
        for what, stages in differ.items():
            print(f"differs: {what}: {', '.join(stages)}")
        print(f"{args.prove}: {'computes what this code computes for all' if not differ else 'differs on some of'} "
              f"the {len(every)} jobs' units and settings")
        return
    keys = Keys(args.out)
    keys.ensure(every)
    records = RecordStore(args.out).read()  # a bad records file is refused before any work
    to_run = [] if args.render else jobs_to_run(tables, args.seeds, args.groups, args.rows)
    to_run = [job for job in to_run if not jobs_mod.counted(job, suite, keys, records)]
    jobs_mod.check_training_folders(to_run, suite, keys)  # a damaged run folder is refused before any work
    t0 = time.time()
    print(f"{len(every)} jobs in the tables; {len(to_run)} to run (the others count already), "
          f"{args.workers} worker(s) of {threads} torch thread(s)", flush=True)
    efficiency_path = os.path.join(args.out, "efficiency.json")

    def efficiency() -> dict | None:
        """The efficiency table's stored measurement: {"key": ..., "rows": [...]} (a bare list:
        measured before keys were kept)."""
        stored = read_json(efficiency_path) if os.path.exists(efficiency_path) else None
        return {"key": None, "rows": stored} if isinstance(stored, list) else stored

    def publish(_result=None, figures: bool = False) -> list[str]:
        rows = (efficiency() or {}).get("rows")
        return render_all(tables, args.tables, every, suite, command, rows if "efficiency" in args.tables else None,
                          figures)

    # after each unit the tables; the figures once, at the end
    results = jobs_mod.run_units(to_run, suite, args.workers, publish, args.scheduler, args.engine) if to_run else []
    left = [r["left"] for r in results if r["left"]]
    # A process running part of the jobs measures no latency: another may still be training beside it.
    # Measured once per code and sizes (its key), like every other stage.
    wanted = jobs_mod.efficiency_key(args.fast, keys)
    if ("efficiency" in args.tables and not args.render and not args.groups and not args.rows
            and (efficiency() or {}).get("key") != wanted):
        write_json(efficiency_path, {"key": wanted, "rows": jobs_mod.run_efficiency(args.fast)})
    files = publish(figures=True)
    for why in left:
        print(f"left to another process: {why}")
    print(f"\n{len(to_run)} jobs in {(time.time() - t0) / 60:.1f} min; written: {', '.join(files)}")


def render_all(tables: dict, names, every, suite, command: str, efficiency, figures: bool) -> list[str]:
    """The tables (and the figures) from the records that count for the tables' jobs, holding
    ``<out>/.render.lock`` so that processes sharing one --out write one at a time."""
    with FileLock(os.path.join(suite.out, ".render.lock")):
        keys, records = Keys(suite.out), RecordStore(suite.out).read()
        shown = [r for job in every for r in jobs_mod.counted(job, suite, keys, records)]
        path = os.path.join(suite.out, jobs_mod.JOB_SECONDS_FILE)
        kept = read_json(path) if os.path.exists(path) else {}
        names_shown = {(r["row"], r["group"], r["cue_lag"], r["replan"], r["seed"]) for r in shown}
        seconds = {job.name(): kept.get(job.name()) for job in every
                   if (job.row, job.group, job.cue_lag, job.replan, job.seed) in names_shown}
        return write_outputs(shown, efficiency, tables, names, command, seconds, suite.out, figures)

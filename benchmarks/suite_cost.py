"""What the paper-tables suite costs, in minutes of jobs, before and after sharing its stages.

    python -m benchmarks.suite_cost                      # the committed records, every table, seeds 10-12
    python -m benchmarks.suite_cost --seeds 10 --tables main window --workers 2

Reads the committed job times (``results/paper_tables/job_seconds.json``: each job's wall
time when it ran alone, before stages were shared) and records (each job's training-loop and
evaluation seconds), splits every job's time into training, evaluation and the rest (demos,
the two geometry pretrainings, set-up), and prices the same jobs as the suite now runs them:

- the replan table trains each policy once (its r = 1, 2, 6 jobs keep their evaluation only);
- the q_psi pretraining runs once per stage key, i.e. per (seed, tasks, cue lag), whatever the
  row; the g_phi pretraining once per (seed, tasks, cue lag, history settings);
- the rest of each job stays.

A pretraining's own time is not in the records: it is estimated from the rest of the jobs
whose rows read no g_phi (q_psi and set-up) and of those that do (one more pretraining), as
the medians of each. The wall clock of ``--workers`` workers is the longest-first schedule of
the units (a training and its evaluations) over them. Prints the arithmetic; an estimate from
committed times, not a measurement of a new run.
"""
from __future__ import annotations

import json
import os
import statistics
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import cli_checks  # noqa: E402
from benchmarks.paper_tables import spec  # noqa: E402
from benchmarks.paper_tables.jobs import training_job, units_of  # noqa: E402

RESULTS = os.path.join(ROOT, "results", "paper_tables")
READERS = {"intent", "oracle"}  # variants whose policy builds g_phi (and the g_phi bank below)


def reads_g_phi(row: str) -> bool:
    r = spec.ROWS[row]
    return r.variant in READERS or dict(r.model).get("memory_entries") == "history"


def history_settings(row: str) -> tuple:
    """What of a row's settings its g_phi pretraining reads (its window and encoder)."""
    model = dict(spec.ROWS[row].model)
    return tuple(sorted((k, v) for k, v in model.items() if k.startswith("history_")))


def job_parts(seconds: dict, records: list[dict]) -> dict:
    """{job: (wall, training loop, evaluation)} seconds of every committed job with a time."""
    parts = {}
    for job_name, wall in seconds.items():
        seed, cell, row = job_name.split("/")
        mine = [r for r in records if f"seed{r['seed']}" == seed and r["row"] == row and
                f"{r['group']}-lag{'bench' if r['cue_lag'] == 0 else r['cue_lag']}-r{r['replan']}" == cell]
        if mine and wall:
            parts[spec.Job(row, mine[0]["group"], mine[0]["cue_lag"], mine[0]["replan"], mine[0]["seed"])] = (
                wall, mine[0]["train_seconds"], sum(r["eval_seconds"] for r in mine))
    return parts


@cli_checks.command
def main(argv=None) -> None:
    ap = cli_checks.ArgumentParser(description="The suite's cost in minutes of jobs, before and after sharing "
                                               "its stages, from the committed job times.")
    ap.add_argument("--seeds", type=cli_checks.int_range(0), nargs="+", default=list(spec.FIRST_RECIPE_SEEDS))
    ap.add_argument("--tables", nargs="+", default=list(spec.TABLES), choices=tuple(spec.TABLES))
    ap.add_argument("--workers", type=cli_checks.int_range(1), default=2, help="workers of the wall-clock schedule")
    args = ap.parse_args(argv)
    seconds = json.load(open(os.path.join(RESULTS, "job_seconds.json")))
    records = json.load(open(os.path.join(RESULTS, "records.json")))
    parts = job_parts(seconds, records)
    jobs = [j for j in spec.jobs_to_run({t: spec.TABLES[t] for t in args.tables}, args.seeds) if j in parts]
    if not jobs:
        ap.error(f"--tables {' '.join(args.tables)} --seeds {' '.join(map(str, args.seeds))}: no job has a committed "
                 f"time in {RESULTS}; accepted: tables and seeds the committed records ran")
    rest = {j: parts[j][0] - parts[j][1] - parts[j][2] for j in parts}
    # the split into stages from the suite's own seeds' jobs (extra seeds run for other checks
    # may have run beside other work, and a median should not move with them)
    pool = [j for j in parts if j.seed in spec.FIRST_RECIPE_SEEDS]  # the jobs that ran alone
    q_only = statistics.median(rest[j] for j in pool if not reads_g_phi(j.row))
    both = statistics.median(rest[j] for j in pool if reads_g_phi(j.row))
    g_phi, q_psi = max(0.0, both - q_only), 0.8 * q_only  # q_psi: most of the rest of a row without g_phi
    before = sum(parts[j][0] for j in jobs)
    after, cost = 0.0, {}
    q_keys, g_keys = set(), set()
    for j in jobs:
        wall, train, evaluation = parts[j]
        if j != training_job(j):  # the replan table's other r: evaluation only
            cost[j] = evaluation
            after += evaluation
            continue
        c = wall
        q_key = (j.seed, j.group, j.cue_lag)
        if q_key in q_keys:
            c -= q_psi
        q_keys.add(q_key)
        if reads_g_phi(j.row):
            g_key = (*q_key, history_settings(j.row))
            if g_key in g_keys:
                c -= g_phi
            g_keys.add(g_key)
        cost[j] = c
        after += c
    units = sorted((sum(cost[j] for j in u) for u in units_of(jobs)), reverse=True)
    loads = [0.0] * args.workers
    for u in units:  # longest first, each to the least loaded worker
        loads[loads.index(min(loads))] += u
    timed = [t for t in args.tables if all(j in parts for j in spec.jobs_of(spec.TABLES[t], args.seeds))]
    partly = [t for t in args.tables if t not in timed and any(j in parts for j in spec.jobs_of(spec.TABLES[t], args.seeds))]
    print(f"{len(jobs)} jobs with committed times ({', '.join(timed)}{'; partly: ' + ', '.join(partly) if partly else ''}"
          f"; seeds {args.seeds})")
    print(f"per job: rest without g_phi {q_only:.0f} s (q_psi ~{q_psi:.0f} s of it), with g_phi {both:.0f} s "
          f"(g_phi ~{g_phi:.0f} s)")
    print(f"distinct q_psi pretrainings {len(q_keys)}, g_phi pretrainings {len(g_keys)}, trainings "
          f"{sum(1 for j in jobs if j == training_job(j))}")
    print(f"minutes of jobs: before {before / 60:.0f}, after {after / 60:.0f} "
          f"({100 * (after - before) / before:+.0f}%)")
    print(f"wall clock on {args.workers} workers (longest first): {max(loads) / 60:.0f} min "
          f"(the job times were measured at 1 or 2 torch threads per job)")


if __name__ == "__main__":
    main()

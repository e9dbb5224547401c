"""Collect the main job's run folders into the records its tables are rendered from.

    python train_toy.py --out runs/default
    python train_toy.py --out runs/default --eval-only --history-ablation shuffle
    python train_toy.py --out runs/default --eval-only --history-ablation blank
    python results/collect.py default-job runs/default --why "..."

    for s in 5 6 7 8 9; do python train_toy.py --policies frame,intent,oracle --seed $s --out runs/seed$s --no-figures; done
    python results/collect.py seed-table runs/seed5 runs/seed6 runs/seed7 runs/seed8 runs/seed9 --why "..."

``default-job`` writes ``results/default_job/records.json``: every record of the run's
``results.json``, ``results_shuffle.json`` and ``results_blank.json``, whole (the ablation runs
re-measure frame-only too; those rows come out identical and are kept as they are).
``seed-table`` writes ``results/seed_table/records.json``: every record of each seed's
``results.json``, whole, and each policy's final held-out flow loss from its ``train_log.json``.
``benchmarks/render_results.py`` renders the tables from these files.

A collection never deletes a record: what the file held before moves, whole, into its
``earlier`` list, marked with why it no longer counts (``--why``, needed whenever the file
already holds records). Readers read the top level only.
"""
from __future__ import annotations

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
import cli_checks  # noqa: E402
import run_utils  # noqa: E402

DEFAULT_JOB = os.path.join(HERE, "default_job", "records.json")
SEED_TABLE = os.path.join(HERE, "seed_table", "records.json")
DEFAULT_COMMAND = "python train_toy.py --out runs/default"
ABLATIONS = {"shuffle": f"{DEFAULT_COMMAND} --eval-only --history-ablation shuffle",
             "blank": f"{DEFAULT_COMMAND} --eval-only --history-ablation blank"}
SEED_COMMAND = "python train_toy.py --policies frame,intent,oracle --seed {seed} --out runs/seed{seed} --no-figures"
SEED_POLICIES = ("frame", "intent", "oracle")
MACHINE = ("this project's 2-core machine: train_seconds and eval_seconds depend on what else ran beside it, "
           "the other fields do not")


def results_of(run: str, suffix: str = "") -> list[dict]:
    path = os.path.join(run, f"results{suffix}.json")
    if not os.path.exists(path):
        raise SystemExit(f"{path}: no such file; accepted: a train_toy.py run folder that finished its evaluation")
    return run_utils.read_json(path)


def collect_default_job(run: str) -> dict:
    """The default job's records from its run folder and its two ablation evaluations."""
    records = results_of(run) + [r for name in ABLATIONS for r in results_of(run, f"_{name}")]
    seeds = {r["seed"] for r in records}
    if seeds != {0}:
        raise SystemExit(f"{run}: records of seeds {sorted(seeds)}; accepted: the default job's run (seed 0)")
    return dict(
        what="The default job (python train_toy.py: frame-only and IntentVLA-mini on MoveBlockOutAndBack and "
             "MoveBlockToOtherGrid, seed 0, the default recipe) and its two history ablations, evaluated on 50 "
             "held-out episodes per task; every field train_toy.py writes to results*.json.",
        command=DEFAULT_COMMAND, seed=0, ablation_commands=list(ABLATIONS.values()),
        collected_by=f"python results/collect.py default-job {run}", machine=MACHINE, records=records)


def collect_seed_table(runs: list[str]) -> dict:
    """The seed table's records from one run folder per seed (frame-only, IntentVLA-mini and the oracle)."""
    records, losses = [], []
    for run in runs:
        mine = results_of(run)
        seeds = {r["seed"] for r in mine}
        policies = {r["policy"] for r in mine}
        if len(seeds) != 1 or policies != set(SEED_POLICIES):
            raise SystemExit(f"{run}: seeds {sorted(seeds)}, policies {sorted(policies)}; accepted: one seed's run "
                             f"of --policies {','.join(SEED_POLICIES)}")
        seed = seeds.pop()
        records += [dict(r, command=SEED_COMMAND.format(seed=seed)) for r in mine]
        for policy in SEED_POLICIES:
            log = run_utils.read_json(os.path.join(run, policy, "train_log.json"))
            losses.append(dict(seed=seed, policy=policy, held_out_loss=log["held_out_loss"][-1]))
    seeds = sorted({r["seed"] for r in records})
    if len(seeds) != len(runs):
        raise SystemExit(f"{' '.join(runs)}: two runs of one seed; accepted: one run folder per seed")
    return dict(
        what=f"The seed table: frame-only, IntentVLA-mini and the oracle on the two default tasks, seeds "
             f"{seeds[0]}-{seeds[-1]} (none used to develop the recipe), default recipe otherwise; every field "
             f"train_toy.py writes to results.json, and each policy's final held-out flow loss (train_log.json).",
        command=f"for s in {' '.join(map(str, seeds))}; do {SEED_COMMAND.format(seed='$s')}; done",
        seeds=seeds, collected_by=f"python results/collect.py seed-table {' '.join(runs)}", machine=MACHINE,
        records=records, held_out_loss=losses)


def with_earlier(path: str, new: dict, why: str | None) -> dict:
    """``new`` with the file's current content (if any) kept, whole, in its ``earlier`` list."""
    if not os.path.exists(path):
        return new
    old = run_utils.read_json(path)
    if not why:
        raise SystemExit(f"{path} already holds records: say with --why why they no longer count "
                         f"(they are kept in its 'earlier' list, never deleted)")
    earlier = old.pop("earlier", [])
    return dict(new, earlier=earlier + [dict(old, no_longer_counts=why)])


@cli_checks.command
def main(argv=None) -> None:
    ap = cli_checks.ArgumentParser(description="Collect the default job's or the seed table's run folders into "
                                             "their records (results/default_job, results/seed_table).")
    ap.add_argument("table", choices=("default-job", "seed-table"), help="which records to write")
    ap.add_argument("runs", nargs="+", help="run folders of train_toy.py: the default job's one, or one per seed")
    ap.add_argument("--why", help="why the records the file holds now no longer count (they move to its "
                                  "'earlier' list)")
    args = ap.parse_args(argv)
    if args.table == "default-job":
        if len(args.runs) != 1:
            ap.error(f"default-job takes one run folder, got {len(args.runs)}: {' '.join(args.runs)}")
        path, new = DEFAULT_JOB, collect_default_job(args.runs[0])
    else:
        path, new = SEED_TABLE, collect_seed_table(args.runs)
    run_utils.write_json(path, with_earlier(path, new, args.why))
    print(f"wrote {len(new['records'])} records to {os.path.relpath(path, os.path.dirname(HERE))}")


if __name__ == "__main__":
    main()

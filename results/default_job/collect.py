"""Collect the default job's evaluation records from its run folder into records.json.

    python train_toy.py --out runs/default
    python train_toy.py --out runs/default --eval-only --history-ablation shuffle
    python train_toy.py --out runs/default --eval-only --history-ablation blank
    python results/default_job/collect.py runs/default

Every record of results.json, results_shuffle.json and results_blank.json is kept whole (the
ablation runs re-measure frame-only too; those rows come out identical and are kept as they
are). benchmarks/render_results.py renders the tables from this file."""
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
COMMAND = "python train_toy.py --out runs/default"
ABLATIONS = {"shuffle": f"{COMMAND} --eval-only --history-ablation shuffle",
             "blank": f"{COMMAND} --eval-only --history-ablation blank"}


def main(run: str) -> None:
    records = []
    for suffix in ("", "_shuffle", "_blank"):
        with open(os.path.join(run, f"results{suffix}.json")) as f:
            records += json.load(f)
    seeds = {r["seed"] for r in records}
    assert seeds == {0}, seeds
    out = dict(
        what="The default job (python train_toy.py: frame-only and IntentVLA-mini on MoveBlockOutAndBack and "
             "MoveBlockToOtherGrid, seed 0, the default recipe) and its two history ablations, evaluated on 50 "
             "held-out episodes per task; every field train_toy.py writes to results*.json.",
        command=COMMAND, seed=0, ablation_commands=list(ABLATIONS.values()),
        collected_by="python results/default_job/collect.py runs/default",
        machine="2 CPU cores shared with other processes while it ran: train_seconds and eval_seconds are slower "
                "than on a quiet machine; the other fields do not depend on the load",
        records=records)
    with open(os.path.join(HERE, "records.json"), "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    print(f"wrote {len(records)} records")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "runs/default")

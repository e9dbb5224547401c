"""Collect the development runs behind the history reader's settings into records.json.

Each run is one ``train_toy.py`` training and evaluation, on the development seeds 15 and 16
only, with the suite's sizes (200 demos, batch 64, 50 evaluation episodes, 1 torch thread):
on MoveBlockToOtherGrid (the lag sweep's task) at a cue lag L inside the K = 16 window,

    python train_toy.py --tasks MoveBlockToOtherGrid --cue-lag L --seed S --threads 1 \\
        --eval-episodes 50 --no-figures --stage-cache CACHE --out RUNS/sS_LL_ROW  ROW'S FLAGS

or on the multi-goal family (``--tasks multi_goal``) at its benchmark lags (``--cue-lag 0``,
run folder ``sS_Lbench_mg_ROW``) or at lag 1 (``sS_L1_mg_ROW``), with ROW'S FLAGS from
``ROWS`` below (a run folder ending in _2k or _4k also passes --steps 2000 or 4000). Then

    python results/history_reader/collect.py RUNS

keeps every record of each run's results.json whole, adds the row and the command, and
writes records.json beside this file; benchmarks/render_results.py renders the table in
docs/history_reader.md from it."""
import json
import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from run_utils import atomic_write  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
DEV_SEEDS = (15, 16)
# The runs were made before the cue target became the default: every row without it passes
# --no-history-cue-target (the records' commands say so; collected before, they said nothing,
# which then meant off).
ROWS = {
    "intent": ("IntentVLA-mini (K = 16, no cue target)", "--policies intent --no-history-cue-target"),
    "intent_age": ("+ frame age on U~_t", "--policies intent --no-history-cue-target --history-frame-age"),
    "intent_attn": ("+ attention pool for e_t", "--policies intent --no-history-cue-target --intent-pool attention"),
    "intent_cue": ("+ cue target in g_phi's pretraining", "--policies intent --history-cue-target"),
    "memory_gphi": ("bank of frozen g_phi tokens", "--policies memory --memory-entries history --no-history-cue-target"),
    "oracle": ("oracle intent (a ceiling)", "--policies oracle --no-history-cue-target"),
}
COMMAND = ("python train_toy.py --tasks {tasks}{lag} --seed {seed} --threads 1 "
           "--eval-episodes 50 --no-figures --stage-cache CACHE --out RUNS/{name} {flags}")
NAME = re.compile(r"^s(\d+)_L(\d+|bench)_(mg_)?(\w+?)(?:_(\d)k)?$")


def main(runs: str) -> None:
    records = []
    for name in sorted(os.listdir(runs)):
        match = NAME.match(name)
        if not match or not os.path.exists(os.path.join(runs, name, "results.json")):
            continue
        seed, lag, group, row = int(match[1]), match[2], "multi_goal" if match[3] else "MoveBlockToOtherGrid", match[4]
        steps = 1000 * int(match[5] or 1)
        assert seed in DEV_SEEDS and row in ROWS, name
        flags = ROWS[row][1] + (f" --steps {steps}" if steps != 1000 else "")
        command = COMMAND.format(tasks=group, lag=f" --cue-lag {0 if lag == 'bench' else lag}", seed=seed,
                                 name=name, flags=flags)
        with open(os.path.join(runs, name, "results.json")) as f:
            for r in json.load(f):
                assert r["seed"] == seed and (lag == "bench" or r["cue_lag"] == int(lag)), name
                records.append({**r, "row": row, "group": group, "steps": steps, "command": command})
    versions = sorted({r["code_version"] for r in records})  # each record keeps its own
    out = dict(what="Development runs that chose the history reader's settings: MoveBlockToOtherGrid at cue lags "
                    "8 and 12 (inside K = 16) and the multi-goal family at its benchmark lags, seeds 15 and 16, 50 "
                    "evaluation episodes per task; every field train_toy.py writes to results.json.",
               seeds=list(DEV_SEEDS), rows={k: v[0] for k, v in ROWS.items()},
               collected_by="python results/history_reader/collect.py RUNS", code_versions=versions,
               machine="2 CPU cores, two runs at a time: train_seconds are loaded times",
               records=records)
    atomic_write(os.path.join(HERE, "records.json"), lambda f: f.write((json.dumps(out, indent=1) + "\n").encode()))
    print(f"wrote {len(records)} records")


if __name__ == "__main__":
    main(sys.argv[1])

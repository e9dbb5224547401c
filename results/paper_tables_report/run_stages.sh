#!/usr/bin/env bash
# The report seeds' re-run, stage by stage in the order the claims need them; every stage
# resumes from what is stored (finished jobs in records.json; checkpoints every 250 steps under
# runs/). Run from the project root: PY=.venv/bin/python results/paper_tables_report/run_stages.sh
set -u
PY=${PY:-.venv/bin/python}
LOG=${LOG:-runs/paper_tables_report.log}
RUNS=${RUNS:-runs/paper_tables_report}
mkdir -p runs
COMMON="--seeds 20 21 22 --steps 2000 --workers 2 --threads 1 --out results/paper_tables_report --runs $RUNS"
# The first stage front-loads the rows the targets read (IntentVLA-mini and the oracle), the
# second the baselines the targets compare with (4-of-16 and both memory banks); the last runs
# the tables that read the default tasks (lag 1, the replan interval) and the encoder.
for stage in "--tables main targets --rows intent oracle" "--tables main --rows raw_uniform memory memory_gphi" \
    "--tables main" "--tables window window_reach components" "--tables lag_sweep" \
    "--tables lag1 encoder replan icc p_switch"; do
  echo "=== $(date -u +%FT%TZ) stage: $stage" >> "$LOG"
  $PY -m benchmarks.paper_tables $COMMON $stage >> "$LOG" 2>&1 || echo "stage failed: $stage (rc $?)" >> "$LOG"
done
echo "=== $(date -u +%FT%TZ) stages done" >> "$LOG"

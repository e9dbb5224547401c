"""The paper's tables at toy scale: one command trains, evaluates and renders them all.

    python -m benchmarks.paper_tables --seeds 10 11 12                 # every table
    python -m benchmarks.paper_tables --seeds 10 --tables main window  # some tables
    python -m benchmarks.paper_tables --fast --workers 2               # every code path, tiny

Every table is a grid of *jobs*; a job is one row (a variant and its model settings) on one
group of tasks (a family, or one task), at one cue lag and replan interval r, for one seed.
Jobs shared by tables run once, and so does every stage of work that jobs share: each
training and each evaluation is stored under a key of what it depends on (its resolved
settings, the library versions, the thread count, and a behaviour fingerprint of the code it
runs; ``keys.py`` says how and why), the geometry pretrainings are shared by content, and the
replan table trains each policy once and runs it at every r. A change of code re-runs the
jobs whose fingerprints it changes and no other. The results folder is committed, run folders
are not: on a fresh clone, every committed record whose keys match what this code computes
for its job counts, and nothing is trained again.

    <out>/records.json       one record per seed, row, task; append-only (``records.py``)
    <out>/fingerprints.json  the stage fingerprints of each code version (``keys.py``)
    <out>/job_seconds.json   each finished job's wall time
    <out>/tables.md          the tables: mean +- sd over seeds per task, per family and overall,
                             a line per claim saying whether the paper's ordering reproduces,
                             and the project's targets for IntentVLA-mini inside its window
    <out>/*.png              the main table's success per family, the lag sweep, P_switch against r

The package, one concern a module: ``spec`` (rows, tables, jobs and their settings),
``fingerprint`` and ``keys`` (what a stored output depends on), ``records`` (the records
file), ``jobs`` (running units of work on a worker pool), ``distributed`` (the same job
function on a Dask cluster), ``stats`` (cells, noise bands, claim lines), ``render``
(markdown and figures), ``cli`` (the command line). Numbers of ``--fast`` mean nothing: it
exists so that CI runs every table's code path.

What does not live here: training (train_toy.py), the metrics and closed-loop evaluation
(evaluation.py), the variants (intentvla_mini.py).
"""
from .spec import (FAMILY_GROUPS, FAST_GROUP, FAST_SIZES, ROWS, FIRST_RECIPE_SEEDS, SUITE_SEEDS, SUITE_STEPS, TABLE_ORDER, TABLES, Job, Row,  # noqa: F401
                   Table, group_tasks, job_config, jobs_of, jobs_to_run, reach, short)
from .stats import (NOISE, TIE_BAND, cell, check_relations, claim_side, complete_seeds, family_claim,  # noqa: F401
                    lag_sweep_claims, main_claims, mean_of, mean_sd, noise, per_seed, pooled_side, select,
                    seeds_note, table_records, verdict, Side, band_parts, training_spread, training_spreads, spread_terms,
                    Claim, main_claim_list, family_claim_of, resized, seeds_for_band, target_claim_list,
                    TARGET_GAP, LAG_TARGET_GAP)
from .render import (render, render_efficiency, render_grid, render_icc, render_lag_sweep, render_p_switch,  # noqa: F401
                     render_replan, render_targets, settings_note, table_section)
from .records import RecordStore  # noqa: F401
from .keys import Keys  # noqa: F401
from .jobs import Suite, counted, run_unit, run_units, trained_policy_dir  # noqa: F401
from .cli import build_parser, main  # noqa: F401

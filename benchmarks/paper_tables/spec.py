"""What the suite runs: its rows, its tables and their jobs, and the settings of each job.

A *row* is a variant and the model settings that make it; a *table* is rows x groups of tasks
at some cue lags and replan intervals; a *job* is one row on one group, at one cue lag and r,
for one seed, and ``job_config`` resolves it to the ``train_toy.TrainConfig`` it runs. Nothing
here runs or renders anything (``jobs.py``, ``render.py``).
"""
from __future__ import annotations

import dataclasses

import toy_env
import train_toy

from .fingerprint import SIZES

# Seeds 0-4 served to develop the default job and its recipe, 5-9 to report its seed table (docs/results.md):
# the suite runs on seeds nobody tuned anything on. The roster since: 10-12 the suite's first recipe
# (its committed tables, now history), 13-14 the noise checks (docs/noise.md), 15-16 the history
# reader's development (docs/history_reader.md), 20-22 the report seeds of today's recipe
# (results/paper_tables_report), 29 the probes' demos (benchmarks/probe_history.py); 17 and 30 and
# above are kept for independent checks: nothing trains or tunes on them.
SUITE_SEEDS = (10, 11, 12)
# The suite seeds of the first recipe (results/paper_tables): what its records, its job times
# (benchmarks/suite_cost.py) and the noise measurements (benchmarks/noise.py) were made on,
# whatever seeds the suite's default moves to.
FIRST_RECIPE_SEEDS = (10, 11, 12)
# Every policy's optimiser steps by default (the same for all rows): the first recipe's; the report
# seeds' re-run passes --steps 2000 (results/paper_tables_report/run_stages.sh).
SUITE_STEPS = 1000


@dataclasses.dataclass(frozen=True)
class Row:
    """One row of a table: a variant and the model settings that make it."""

    label: str
    variant: str
    model: tuple = ()  # (field, value) pairs of IntentVLAConfig


ROWS = {
    "frame": Row("frame-only", "frame"),
    "raw_last4": Row("+ last 4 raw frames", "raw_last", (("raw_k", 4),)),
    "raw_last8": Row("+ last 8 raw frames", "raw_last", (("raw_k", 8),)),
    "raw_last16": Row("+ last 16 raw frames", "raw_last", (("raw_k", 16),)),
    "raw_uniform": Row("+ 4 raw frames of the last 16", "raw_uniform", (("raw_k", 4), ("raw_span", 16))),
    "memory": Row("MemoryVLA-style bank (q_psi entries)", "memory", (("memory_entries", "context"),)),
    "memory_gphi": Row("bank of frozen g_phi tokens", "memory", (("memory_entries", "history"),)),
    "intent": Row("IntentVLA-mini (K = 16)", "intent", (("history_k", 16),)),
    "intent_k8": Row("IntentVLA-mini, K = 8", "intent", (("history_k", 8),)),
    "intent_k24": Row("IntentVLA-mini, K = 24", "intent", (("history_k", 24),)),
    "intent_cnn": Row("IntentVLA-mini, cnn history encoder", "intent", (("history_encoder", "cnn"),)),
    "intent_current": Row("history encoder on the current frame only", "intent", (("history_window", "current"),)),
    "intent_no_token": Row("history fusion only, no intent token", "intent", (("use_intent_token", False),)),
    "oracle": Row("oracle intent (a ceiling)", "oracle"),
}

# A group of tasks is a family name, a task name or 'default'; the families in the paper's order.
FAMILY_GROUPS = ("back_and_forth", "crossing_path", "bimanual", "multi_goal")


@dataclasses.dataclass(frozen=True)
class Table:
    """A table: rows x groups of tasks, at a cue lag (0: each task's benchmark lag) and r."""

    title: str
    rows: tuple
    groups: tuple = FAMILY_GROUPS
    cue_lags: tuple = (0,)
    replans: tuple = (4,)
    paper: str = ""  # the paper's numbers this table mirrors


TABLES = {
    "main": Table("AliasBench-mini (paper: AliasBench results)",
                  ("frame", "raw_last4", "raw_uniform", "memory", "memory_gphi", "intent", "oracle"),
                  paper="frame-only 9.0, last 4 10.4, 4 of 16 28.1, last 8 / 16 out of memory, "
                        "MemoryVLA 14.9, IntentVLA 45.8 (average success, %)"),
    "lag1": Table("The tasks without a hold (cue lag 1: one past frame resolves every decision)",
                  ("frame", "raw_last4", "raw_uniform", "memory", "intent", "oracle"),
                  groups=("default",), cue_lags=(1,)),
    "window": Table("History window K (paper: K = 8 / 16 / 24)", ("intent_k8", "intent", "intent_k24"),
                    paper="average 39.9 / 45.8 / 43.7; multi-goal 27.8 / 31.3 / 35.9"),
    # Past the paper's scope, kept where it teaches the limit: at L = 20 only a window of 24
    # frames reaches the cue (results/window_coverage_opposite_grid.md).
    "window_reach": Table("History window K past K = 16 (MoveBlockToOppositeGrid at cue lag 20)",
                          ("intent_k8", "intent", "intent_k24"), groups=("MoveBlockToOppositeGrid",), cue_lags=(20,)),
    "encoder": Table("History encoder (paper: VGGT 45.8 vs V-JEPA 2 38.6)", ("intent_cnn", "intent"),
                     paper="V-JEPA 2 38.6, VGGT 45.8; VGGT ahead in every family"),
    "components": Table("Components (paper: SimplerEnv 65.3 / 64.8 / 69.5 / 72.9)",
                        ("frame", "intent_current", "intent_no_token", "intent"),
                        paper="frame-only 65.3, VGGT on the current frame 64.8, fusion without the "
                              "intent token 69.5, full 72.9"),
    "lag_sweep": Table("Success against cue lag (one task)",
                       ("frame", "raw_last4", "raw_uniform", "intent_k8", "intent", "intent_k24"),
                       groups=("MoveBlockToOtherGrid",), cue_lags=(1, 4, 8, 12, 16, 20, 28)),
    # The project's targets for IntentVLA-mini inside its window's reach (not the paper's claims):
    # its ceiling, the oracle, at two lags of the lag sweep (the intent jobs are the sweep's), and
    # the main table's rows (``stats.target_claim_list``).
    "targets": Table("Targets inside the window's reach: IntentVLA-mini against its ceiling and the baselines",
                     ("intent", "oracle"), groups=("MoveBlockToOtherGrid",), cue_lags=(8, 12)),
    "replan": Table("P_switch against the replan interval r (each policy trained once, run at every r)",
                    ("frame", "intent"), groups=("default",), cue_lags=(1,), replans=(1, 2, 4, 6)),
}
TABLE_ORDER = tuple(TABLES) + ("icc", "p_switch", "efficiency")  # the last three read other tables' jobs
READS_MAIN = ("targets", "icc", "p_switch")  # tables that read the main table's jobs too


@dataclasses.dataclass(frozen=True)
class Job:
    """One training and evaluation: a row on a group of tasks at a cue lag and r, one seed.
    Jobs that differ only in r share their training (``keys.train_key``)."""

    row: str
    group: str
    cue_lag: int
    replan: int
    seed: int

    def name(self) -> str:
        lag = "bench" if self.cue_lag == 0 else str(self.cue_lag)
        return f"seed{self.seed}/{self.group}-lag{lag}-r{self.replan}/{self.row}"


def jobs_of(table: Table, seeds) -> list[Job]:
    return [Job(row, group, lag, r, seed) for seed in seeds for group in table.groups
            for lag in table.cue_lags for r in table.replans for row in table.rows]


def jobs_to_run(tables: dict, seeds, groups=None, rows=None) -> list[Job]:
    """The tables' jobs, each once (tables share jobs), optionally only those on ``groups`` or of ``rows``."""
    jobs = list(dict.fromkeys(j for t in tables.values() for j in jobs_of(t, seeds)))
    return [j for j in jobs if (not groups or j.group in groups) and (not rows or j.row in rows)]


FAST_GROUP = "MoveBlockToOtherGrid"  # --fast: every table on this one task
# --fast: every size tiny (its numbers mean nothing), those of the stage fingerprints
FAST_SIZES = SIZES
# Training never reads r (measured: the weights after training at r = 1 and r = 4 are
# bit-identical): every policy is trained at this r and run at the job's.
TRAIN_REPLAN = train_toy.toy_model_config().n_action_steps


def job_config(job: Job, steps: int, episodes: int, threads: int, fast: bool = False,
               out: str = "") -> train_toy.TrainConfig:
    """The TrainConfig of one job: the defaults of train_toy, the row's model settings, the
    job's r, and the suite's sizes (``--steps`` etc.; ``fast`` makes everything tiny)."""
    row = ROWS[job.row]
    model = dataclasses.replace(train_toy.toy_model_config(), n_action_steps=job.replan, **dict(row.model))
    cfg = train_toy.TrainConfig(tasks=job.group, policies=row.variant, seed=job.seed, cue_lag=job.cue_lag,
                                out=out, model=model, figures=False, steps=steps, eval_episodes=episodes,
                                threads=threads)
    return dataclasses.replace(cfg, **FAST_SIZES) if fast else cfg


def group_tasks(group: str) -> list[str]:
    return train_toy.TrainConfig(tasks=group).task_ids()


def group_families(group: str) -> list[str]:
    """The families a group's tasks belong to (a stage fingerprint is made per row and family)."""
    return sorted({toy_env.TASKS[t].family for t in group_tasks(group)})


def short(task_id: str) -> str:
    return toy_env.TASKS[task_id].name


def reach(row: str) -> int | None:
    """How many frames back a row's history reaches (its window's ``max_back``): it can see
    the cue of a cue lag L while L <= reach. None for a row that reads no window."""
    window = train_toy.ivm.IntentVLAConfig(variant=ROWS[row].variant, **dict(ROWS[row].model)).variant_window()
    return None if window is None else window.max_back

"""The paper's tables at toy scale: one command trains, evaluates and renders them all.

    python -m benchmarks.paper_tables --seeds 10 11 12                 # every table
    python -m benchmarks.paper_tables --seeds 10 --tables main window  # some tables
    python -m benchmarks.paper_tables --fast                           # every code path, tiny

Every table is a grid of *jobs*; a job is one ``train_toy.run`` of one row (a variant and its
model settings) on one group of tasks (a family, or one task), at one cue lag and replan
interval r, for one seed. Jobs shared by tables run once (IntentVLA-mini K = 16 on the
families at their benchmark lags is a row of the main, window, encoder and component tables).
Each job has its own run folder under ``--runs`` (runs/paper_tables); a finished one is read
back, an unfinished one is resumed, so the command continues where it stopped. The results
folder is committed and run folders are not: a job whose records ``<out>/records.json`` holds,
evaluated by this code with these steps and episodes, is finished too (a fresh clone goes on
where the last machine stopped), and a command for some tables adds to that file and takes
nothing out of it. A job that
other code evaluated (its records' ``code_version``) is left out of the tables and refused;
after a change of evaluation code only, ``--reevaluate`` scores its stored policies again
(each record then names the code that trained it, ``trained_by``). ``--groups``
and ``--rows`` split the jobs over processes, which may share one ``--out`` if they name the
same ``--tables``, ``--seeds``, ``--runs``, ``--steps`` and ``--episodes`` (such a process
measures no efficiency: another may be training beside it). After each job every table is
rendered again from every finished job of those tables, whichever process ran it (its wall
time is kept in its run folder): a table averages the seeds on which all its jobs finished,
and each claim line weighs the gaps it rests on against two standard errors (binomial, or
the spread between seeds where that is larger):

    <out>/records.json   one record per seed, row, task (train_toy's record, config left out)
                         of every finished job, those of other commands' tables and seeds too
    <out>/tables.md      the tables: mean +- sd over seeds per task, per family and overall,
                         and a line per table saying whether the paper's ordering reproduces
    <out>/*.png          the main table's success per family, the lag sweep, P_switch against r

The efficiency table is ``benchmarks/bench_model.py`` (its own process per row), run at the end
and rendered beside the others. Numbers of ``--fast`` mean nothing: it exists so that CI runs
every table's code path in about a minute.

What does not live here: training (train_toy.py), the metrics and closed-loop evaluation
(evaluation.py), the variants (intentvla_mini.py).
"""
from __future__ import annotations

import argparse
import dataclasses
import fcntl
import functools
import json
import math
import os
import subprocess
import sys
import threading
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import toy_env  # noqa: E402
import train_toy  # noqa: E402
from run_utils import RunLock, atomic_write, read_json, write_json  # noqa: E402

# Seeds 0-4 served to develop the default job and its recipe, 5-9 to report its README table:
# the suite runs on seeds nobody tuned anything on.
SUITE_SEEDS = (10, 11, 12)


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
    "encoder": Table("History encoder (paper: VGGT 45.8 vs V-JEPA 2 38.6)", ("intent_cnn", "intent"),
                     paper="V-JEPA 2 38.6, VGGT 45.8; VGGT ahead in every family"),
    "components": Table("Components (paper: SimplerEnv 65.3 / 64.8 / 69.5 / 72.9)",
                        ("frame", "intent_current", "intent_no_token", "intent"),
                        paper="frame-only 65.3, VGGT on the current frame 64.8, fusion without the "
                              "intent token 69.5, full 72.9"),
    "lag_sweep": Table("Success against cue lag (one task)",
                       ("frame", "raw_last4", "raw_uniform", "intent_k8", "intent", "intent_k24"),
                       groups=("MoveBlockToOtherGrid",), cue_lags=(1, 4, 8, 12, 16, 20, 28)),
    "replan": Table("P_switch against the replan interval r (trained and run at r)", ("frame", "intent"),
                    groups=("default",), cue_lags=(1,), replans=(1, 2, 4, 6)),
}
TABLE_ORDER = tuple(TABLES) + ("icc", "p_switch", "efficiency")  # the last three read other tables' jobs


@dataclasses.dataclass(frozen=True)
class Job:
    """One training and evaluation: a row on a group of tasks at a cue lag and r, one seed."""

    row: str
    group: str
    cue_lag: int
    replan: int
    seed: int

    def folder(self, runs: str) -> str:
        lag = "bench" if self.cue_lag == 0 else str(self.cue_lag)
        return os.path.join(runs, f"seed{self.seed}", f"{self.group}-lag{lag}-r{self.replan}", self.row)


def jobs_of(table: Table, seeds) -> list[Job]:
    return [Job(row, group, lag, r, seed) for seed in seeds for group in table.groups
            for lag in table.cue_lags for r in table.replans for row in table.rows]


FAST_GROUP = "MoveBlockToOtherGrid"  # --fast: every table on this one task


# ----------------------------------------------------------------------------- running
def jobs_to_run(tables: dict, seeds, groups=None, rows=None) -> list[Job]:
    """The tables' jobs, each once (tables share jobs), optionally only those on ``groups`` or of ``rows``."""
    jobs = list(dict.fromkeys(j for t in tables.values() for j in jobs_of(t, seeds)))
    return [j for j in jobs if (not groups or j.group in groups) and (not rows or j.row in rows)]


def job_config(job: Job, args) -> train_toy.TrainConfig:
    """The TrainConfig of one job: the defaults of train_toy, the row's model settings, and the
    suite's sizes (``--steps`` etc.; --fast makes everything tiny)."""
    row = ROWS[job.row]
    model = dataclasses.replace(train_toy.toy_model_config(), n_action_steps=job.replan, **dict(row.model))
    cfg = train_toy.TrainConfig(tasks=job.group, policies=row.variant, seed=job.seed, cue_lag=job.cue_lag,
                                out=job.folder(args.runs), model=model, figures=False,
                                steps=args.steps, eval_episodes=args.episodes, threads=args.threads)
    if args.fast:
        cfg = dataclasses.replace(cfg, steps=2, n_demos=10, eval_every=2, eval_episodes=2, model_samples=2,
                                  context_pretrain_steps=2, history_pretrain_frame_steps=2,
                                  history_pretrain_window_steps=2)
    return cfg


JOB_SECONDS_FILE = "job_seconds.json"  # in a job's run folder: the wall time it took when it ran


def stored_code(cfg: train_toy.TrainConfig) -> str | None:
    """The code version (``train_toy.code_version``) that evaluated the finished run of exactly
    these settings in ``cfg.out``; None if there is none."""
    path = os.path.join(cfg.out, train_toy.RESULTS_FILE)
    if not os.path.exists(path) or train_toy.run_folder_mismatch(cfg):
        return None
    versions = {r.get("code_version") for r in read_json(path)}
    return versions.pop() if len(versions) == 1 else "mixed"


@functools.cache
def this_code() -> str:
    """``train_toy.code_version()`` of the code this process runs, hashed once (it reads every
    source file, about 0.2 s, and a render asks for every job)."""
    return train_toy.code_version()


def finished(cfg: train_toy.TrainConfig) -> bool:
    """Whether ``cfg.out`` holds a finished run of exactly these settings, evaluated by this code."""
    return stored_code(cfg) == this_code()


def outdated(jobs: list[Job], args) -> list[str]:
    """The run folders of ``jobs`` that hold a finished run of their settings evaluated by
    other code: the tables leave them out until they are evaluated again (--reevaluate)."""
    return [job.folder(args.runs) for job in jobs if stored_code(job_config(job, args)) not in (None, this_code())]


def results_records(out: str) -> dict[Job, list[dict]]:
    """The records ``<out>/records.json`` holds (those of the finished jobs of every command
    that wrote there, on whichever machine), by job."""
    path = os.path.join(out, "records.json")
    kept: dict[Job, list[dict]] = {}
    for r in read_json(path) if os.path.exists(path) else []:
        kept.setdefault(Job(r["row"], r["group"], r["cue_lag"], r["replan"], r["seed"]), []).append(r)
    return kept


def kept_records(job: Job, cfg: train_toy.TrainConfig, args) -> list[dict]:
    """The job's records in the results folder (``args.kept``, read when the command started)
    if this code evaluated them with the job's steps and episodes (``cfg``, the job's
    ``job_config``); else []."""
    recs = getattr(args, "kept", {}).get(job, [])
    same = all(r.get("code_version") == this_code() and r.get("train_steps") == cfg.steps
               and r.get("n_episodes") == cfg.eval_episodes for r in recs)
    return recs if same else []


def run_job(job: Job, args) -> bool:
    """Train and evaluate one job unless its folder already holds this job's finished run, the
    results folder holds its records (``kept_records``), or another process is running it now
    (two processes whose tables share the job); resumed from its checkpoints if it stopped
    part-way. Returns whether it ran now. Its wall time goes into its run folder, so whichever
    process renders the tables finds it."""
    cfg = job_config(job, args)
    code = stored_code(cfg)
    if code == this_code():
        return False
    if code is None and kept_records(job, cfg, args):
        print(f"finished: its records are in {os.path.join(args.out, 'records.json')}", flush=True)
        return False
    owner = RunLock(cfg.out).busy()
    if owner is not None:  # tables share jobs: another suite process is running this one
        print(f"skipped: {cfg.out} is in use by process {owner}; it is left to that run", flush=True)
        return False
    if code is not None:  # trained, evaluated by other code: --reevaluate said so
        reevaluate(cfg)
        return True
    partial = os.path.exists(os.path.join(cfg.out, "run.json")) and not train_toy.run_folder_mismatch(cfg, False)
    path = os.path.join(cfg.out, JOB_SECONDS_FILE)
    before = read_json(path)["seconds"] if partial and os.path.exists(path) else 0.0
    policy_dir = os.path.join(cfg.out, ROWS[job.row].variant)
    kept = [os.path.join(policy_dir, name) for name in ("checkpoint.pt", "model.pt")]
    t0 = time.time()
    stop = threading.Event()
    clock = threading.Thread(target=keep_time_at_checkpoints, args=(path, before, t0, kept, stop), daemon=True)
    clock.start()
    try:  # a resumed job's time adds up over its parts
        train_toy.run(dataclasses.replace(cfg, resume=partial))
    finally:
        stop.set()
        clock.join()
        write_json(path, {"seconds": before + time.time() - t0})
    return True


CLOCK_POLL_S = 5.0  # how often a running job's clock looks for a new checkpoint


def keep_time_at_checkpoints(path: str, before: float, t0: float, kept: list[str], stop: threading.Event) -> None:
    """Until ``stop``: each time one of ``kept`` (the files a resume starts from) is written
    anew, write the job's time up to that write into ``path``. A job killed outright (SIGKILL,
    the end of a session) then keeps the time of the work its resume will not do again; the
    steps after its last checkpoint are done again, and counted, by the resumed part. (A kill
    within CLOCK_POLL_S of a checkpoint loses that checkpoint's time; the file's time stamp is
    read against this process's clock, one machine's.)"""
    last = None
    while not stop.wait(CLOCK_POLL_S):
        written = [os.path.getmtime(f) for f in kept if os.path.exists(f)]
        newest = max(written, default=None)
        if newest is not None and newest > t0 and newest != last:
            last = newest
            write_json(path, {"seconds": before + newest - t0})


def reevaluate(cfg: train_toy.TrainConfig) -> None:
    """Evaluate a finished job's stored policies again with this code (``train_toy`` with
    --eval-only), for a change of the evaluation side only; each record keeps the code version
    that trained its policy as ``trained_by``. The job's kept wall time stays the training's."""
    path = os.path.join(cfg.out, train_toy.RESULTS_FILE)
    trained_by = {r["policy"]: r.get("trained_by", r.get("code_version")) for r in read_json(path)}
    records = train_toy.run(dataclasses.replace(cfg, eval_only=True))
    write_json(path, [{**r, "trained_by": trained_by.get(r["policy"])} for r in records])


def job_records(job: Job, args) -> list[dict]:
    """The records of one finished job (train_toy's, without the config, plus the job's row,
    group, cue lag, r, training steps and steps/s): from its run folder, else from the results
    folder (``kept_records``); [] while it has not finished with this code."""
    cfg = job_config(job, args)
    code = stored_code(cfg)
    if code != this_code():  # no finished run folder: the results folder's, if any
        return kept_records(job, cfg, args) if code is None else []
    out = []
    for r in read_json(os.path.join(cfg.out, train_toy.RESULTS_FILE)):
        rec = {k: v for k, v in r.items() if k != "config"}
        rec.update(row=job.row, group=job.group, cue_lag=job.cue_lag, task_cue_lag=r.get("cue_lag"), replan=job.replan,
                   train_steps=cfg.steps, train_steps_per_s=_steps_per_s(r))
        out.append(rec)
    return out


def job_seconds(job: Job, args, stored: dict):
    """A finished job's wall time: from its run folder, else from ``stored`` (the results
    folder's job_seconds.json, where jobs that ran before their folders kept it have theirs)."""
    path = os.path.join(job.folder(args.runs), JOB_SECONDS_FILE)
    return read_json(path)["seconds"] if os.path.exists(path) else stored.get(job.folder(""))


def _steps_per_s(record: dict) -> float:
    steps = record.get("config", {}).get("train", {}).get("steps")
    seconds = record.get("train_seconds")
    return steps / seconds if steps and seconds and math.isfinite(seconds) and seconds > 0 else float("nan")


def run_efficiency(args) -> list[dict]:
    """The efficiency table's rows from bench_model.py (a fresh process per row)."""
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "bench_model.py"), "--json",
           "--calls", str(3 if args.fast else 60)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT).stdout
    return json.loads(out.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- rendering
def mean_sd(values) -> tuple[float, float, int]:
    """Mean and sample standard deviation (ddof 1; NaN for one value) of the finite values."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], np.float64)
    if v.size == 0:
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else float("nan"), int(v.size)


def cell(values, digits: int = 2) -> str:
    """'mean +- sd' of the values over seeds (just the mean for one seed, '-' for none)."""
    m, sd, n = mean_sd(values)
    if n == 0:
        return "-"
    return f"{m:.{digits}f}" + (f" ± {sd:.{digits}f}" if n > 1 else "")


def select(records, **match) -> list[dict]:
    return [r for r in records if all(r.get(k) == v for k, v in match.items())]


def group_tasks(group: str) -> list[str]:
    return train_toy.TrainConfig(tasks=group).task_ids()


def per_seed(records, metric: str, tasks: list[str], **match) -> list[float]:
    """The metric averaged over ``tasks`` for each seed that has all of them (tasks where the
    metric is undefined, NaN or JSON's null, e.g. P_switch without decision pairs, are left
    out of that seed's average)."""
    out = []
    for seed in sorted({r["seed"] for r in select(records, **match)}):
        vals = [select(records, seed=seed, task=t, **match) for t in tasks]
        if all(vals):
            finite = [v[0][metric] for v in vals if v[0].get(metric) is not None and math.isfinite(v[0][metric])]
            if finite:
                out.append(float(np.mean(finite)))
    return out


def short(task_id: str) -> str:
    return toy_env.TASKS[task_id].name


def complete_seeds(records, table: Table) -> list[int]:
    """The seeds on which every job of ``table`` has finished (a record for each of its tasks):
    a table averages these only, so that no row's mean is over other seeds than another's."""
    have = {(r["row"], r["group"], r["task"], r["cue_lag"], r["replan"], r["seed"]) for r in records}
    need = [(row, g, task, lag, r) for row in table.rows for g in table.groups for task in group_tasks(g)
            for lag in table.cue_lags for r in table.replans]
    return [s for s in sorted({r["seed"] for r in records}) if all((*k, s) in have for k in need)]


def table_records(records, table: Table) -> tuple[list[dict], list[str]]:
    """The records a table shows: its jobs' (rows, groups, cue lags, replan intervals) on its
    complete seeds. Where some rows have no finished job at all (e.g. left out with --rows),
    the others on the seeds complete over them, with a line naming the missing rows; where no
    seed is complete even so, every finished job of the table, with a line saying so."""
    recs = [r for r in records if r["row"] in table.rows and r["group"] in table.groups
            and r["cue_lag"] in table.cue_lags and r["replan"] in table.replans]
    seeds = complete_seeds(recs, table)
    if seeds:
        return [r for r in recs if r["seed"] in seeds], []
    ran = tuple(row for row in table.rows if any(r["row"] == row for r in recs))
    seeds = complete_seeds(recs, dataclasses.replace(table, rows=ran)) if ran else []
    if seeds:
        missing = ", ".join(ROWS[row].label for row in table.rows if row not in ran)
        return [r for r in recs if r["seed"] in seeds], [f"Partly run: no job of {missing} has finished yet.", ""]
    return recs, ["Partly run: no seed has every job of this table yet; cells are over the jobs finished so far.", ""]


def seeds_note(records) -> str:
    seeds = sorted({r["seed"] for r in records})
    return f"seeds {', '.join(map(str, seeds))}" if seeds else "no seed yet"


def render_grid(records, table: Table, metric: str = "success_rate", by_task: bool = False) -> list[str]:
    """A markdown table: one line per row; a column per group (the average of its tasks) or,
    with ``by_task`` or a single group, per task; then the mean over all tasks and the
    training speed. Each cell is mean +- sd over seeds of the per-seed values."""
    lag, groups = table.cue_lags[0], list(table.groups)
    tasks = [t for g in groups for t in group_tasks(g)]
    by_task = by_task or len(groups) == 1
    columns = [(short(t), [t]) for t in tasks] if by_task else [(g, group_tasks(g)) for g in groups]
    head = [name for name, _ in columns] + ["mean"]
    lines = ["| row | " + " | ".join(head) + " | training steps/s |", "|" + " --- |" * (len(head) + 2)]
    for name in table.rows:
        recs = [r for r in records if r["row"] == name and r["cue_lag"] == lag and r["replan"] == table.replans[0]
                and r["group"] in groups]
        cells = [cell(per_seed(recs, metric, col_tasks)) for _, col_tasks in columns]
        cells.append(cell(per_seed(recs, metric, tasks)))
        speed = cell([r["train_steps_per_s"] for r in recs], digits=1)
        lines.append(f"| {ROWS[name].label} | " + " | ".join(cells) + f" | {speed} |")
    return lines


def mean_of(records, row: str, metric: str = "success_rate", tasks=None, **match) -> float:
    recs = [r for r in select(records, row=row, **match) if tasks is None or r["task"] in tasks]
    vals = [r[metric] for r in recs if r.get(metric) is not None and math.isfinite(r[metric])]
    return float(np.mean(vals)) if vals else float("nan")


NOISE = "noise"  # a verdict: the claim's gaps lie inside the noise band, neither way
TIE_BAND = 0.10  # the widest band inside which two rows count as equal ('~')


def verdict(ok, claim: str, numbers: str) -> str:
    """One line: reproduces (True), does NOT reproduce (False), within noise (NOISE), or not
    measured yet (None)."""
    word = {None: "not measured yet", True: "reproduces", False: "does NOT reproduce",
            NOISE: "within noise, not resolved"}[ok]
    return f"- {claim}: **{word}** ({numbers})"


def noise(*sides) -> float:
    """Two standard errors of a difference of success rates (the 'within noise' band). A side
    is (rate, episodes) or (rate, episodes, per-seed rates): its variance is the binomial
    p (1 - p) / n, or, where two or more seeds ran, the larger of that and the seed-to-seed
    variance of the mean, sd^2 / seeds (separately trained policies differ more than 50
    episodes of one policy do)."""
    var = 0.0
    for p, n, *seeds in sides:
        if not math.isfinite(p):
            continue
        v = p * (1 - p) / max(n, 1)
        per_seed_rates = seeds[0] if seeds else []
        if len(per_seed_rates) > 1:
            v = max(v, float(np.var(per_seed_rates, ddof=1)) / len(per_seed_rates))
        var += v
    return 2 * math.sqrt(var)


def claim_side(recs, row: str, tasks, **match) -> tuple:
    """A side of a claim (``noise``): the row's mean success over ``tasks``, the episodes behind
    it, and its per-seed means over the tasks it ran."""
    sel = [r for r in select(recs, row=row, **match) if r["task"] in tasks]
    present = [t for t in tasks if any(r["task"] == t for r in sel)]
    return mean_of(sel, row), sum(r["n_episodes"] for r in sel), per_seed(sel, "success_rate", present)


def check_relations(relations) -> tuple:
    """The verdict of a claim made of relations (a, op, b), each side a ``noise`` side (success
    rate, episodes[, per-seed rates]): '>' holds when a exceeds b by more than the noise band,
    fails when b exceeds a by more, and is within noise otherwise; '>=' fails only when b
    exceeds a by more than the band; '~' fails when the gap is outside the band and holds
    inside it only if the band is narrow (at most TIE_BAND: a wide band would let any two
    rows "tie"), else is within noise. Returns (verdict, a note of each relation's band)."""
    states, bands = [], []
    for side_a, op, side_b in relations:
        a, b = side_a[0], side_b[0]
        if not (math.isfinite(a) and math.isfinite(b)):
            return None, ""
        band = noise(side_a, side_b)
        bands.append(band)
        gap = a - b
        if op == "~":
            states.append(False if abs(gap) > band else (True if band <= TIE_BAND else NOISE))
        elif op == ">=":
            states.append(False if gap < -band else True)
        else:
            states.append(True if gap > band else (False if gap < -band else NOISE))
    note = "noise band" + ("s" if len(bands) > 1 else "") + " " + ", ".join(f"±{b:.2f}" for b in bands)
    if False in states:
        return False, note
    return (NOISE if NOISE in states else True), note


def main_claims(records, table: Table) -> list[str]:
    """The paper's claims on the main table, each checked on the records there are, against
    the noise behind each mean (``check_relations``)."""
    recs = [r for r in select(records, cue_lag=table.cue_lags[0], replan=table.replans[0]) if r["group"] in table.groups]
    lagged = [t for t, s in toy_env.TASKS.items() if s.benchmark_cue_lag > 4]
    transient = [t for t, s in toy_env.TASKS.items() if s.family == "multi_goal"]

    def m(row, tasks=None):
        return claim_side(recs, row, list(toy_env.TASKS) if tasks is None else tasks)

    def line(claim, relations, numbers):
        ok, bands = check_relations(relations)
        return verdict(ok, claim, numbers + (f", {bands}" if ok is not None else ""))

    f, l4, u = m("frame", lagged), m("raw_last4", lagged), m("raw_uniform", lagged)
    i, ut = m("intent", transient), m("raw_uniform", transient)
    means = {row: m(row) for row in table.rows}
    o = means.pop("oracle")
    best = max(means, key=lambda k: means[k][0] if math.isfinite(means[k][0]) else -1)
    nan = (float("nan"), 0, [])
    mem, i_all, fr = means.get("memory", nan), means.get("intent", nan), means.get("frame", nan)
    return [
        line("frame-only and last-4 within noise where the cue lag exceeds 4", [(f, "~", l4)],
             f"{f[0]:.2f} vs {l4[0]:.2f}"),
        line("4-of-16 above last-4 on the lagged tasks", [(u, ">", l4)], f"{u[0]:.2f} vs {l4[0]:.2f}"),
        line("IntentVLA-mini above 4-of-16 on the transient-cue tasks", [(i, ">", ut)], f"{i[0]:.2f} vs {ut[0]:.2f}"),
        line("oracle at or above every other row", [(o, ">=", means[best])],
             f"oracle {o[0]:.2f}, best other {ROWS[best].label} {means[best][0]:.2f}"),
        line("frame-only < MemoryVLA-style bank < IntentVLA-mini", [(mem, ">", fr), (i_all, ">", mem)],
             f"{fr[0]:.2f} < {mem[0]:.2f} < {i_all[0]:.2f}"),
    ]


def render(records: list[dict], efficiency: list[dict] | None, args) -> str:
    """All tables as one markdown text."""
    timed = [v for v in args.job_seconds.values() if v is not None and math.isfinite(v)]
    wall, untimed = sum(timed) / 60, len(args.job_seconds) - len(timed)
    out = ["# The paper's tables at toy scale", "",
           f"Rendered by `{args.command}` from the finished jobs (their run folders under {args.runs} or their "
           f"records kept in {args.out}); {seeds_note(records)}; "
           f"{args.steps} steps per policy, "
           f"{args.episodes} evaluation episodes per task, {args.threads or 'all'} torch thread(s) per job; "
           "cells are mean ± sd over seeds of the per-seed values (just the mean where one seed ran). "
           f"Wall time of the {len(timed)} jobs, one after another: {wall:.0f} min (demos, pretraining, "
           f"training, evaluation){f'; {untimed} more finished jobs have no time kept' if untimed else ''}.", ""]
    for name in args.tables:
        if name in ("icc", "p_switch", "efficiency"):
            continue
        table = args.table_specs[name]
        recs, partly = table_records(records, table)
        out += [f"## {table.title}", ""]
        if table.paper:
            out += [f"Paper: {table.paper}.", ""]
        out += partly
        if name == "lag_sweep":
            out += render_lag_sweep(recs, table)
        elif name == "replan":
            out += render_replan(recs, table)
        else:
            out += [f"Success ({seeds_note(recs)}):", ""] + render_grid(recs, table)
            if name == "main":
                out += ["", "Per task:", ""] + render_grid(recs, table, by_task=True)
                out += [""] + main_claims(recs, table) + [""] + render_cost_rows()
            else:
                out += [""] + [family_claim(recs, table, name)]
        out.append("")
    main_recs = table_records(records, args.table_specs["main"])[0] if "main" in args.table_specs else records
    if "icc" in args.tables:  # both read the main table's jobs, on its complete seeds
        out += render_icc(main_recs) + [""]
    if "p_switch" in args.tables:
        out += render_p_switch(main_recs) + [""]
    if "efficiency" in args.tables:
        out += render_efficiency(efficiency) + [""]
    return "\n".join(out)


def family_claim(recs, table: Table, name: str) -> str:
    """The paper's claim on an ablation table, against the binomial noise (``check_relations``)."""
    rows, lag = list(table.rows), table.cue_lags[0]
    # compared on the tasks every row has run, so that a partly run row is not set against another mean
    common = set.intersection(*[{r["task"] for r in select(recs, row=row, cue_lag=lag)} for row in rows])
    m = {row: claim_side(recs, row, sorted(common), cue_lag=lag) for row in rows}
    claims = {"window": ("K = 16 best on average", lambda: [(m["intent"], ">", m["intent_k8"]),
                                                            (m["intent"], ">", m["intent_k24"])]),
              "encoder": ("vggt_mini above the cnn encoder", lambda: [(m["intent"], ">", m["intent_cnn"])]),
              "components": ("frame-only ~ current-frame-only < fusion only < full",
                             lambda: [(m["frame"], "~", m["intent_current"]), (m["intent_no_token"], ">", m["intent_current"]),
                                      (m["intent"], ">", m["intent_no_token"])]),
              "lag1": ("every history row and the oracle above frame-only (one past frame suffices)",
                       lambda: [(m[r], ">", m["frame"]) for r in rows if r != "frame"])}
    claim, relations = claims[name]
    ok, bands = check_relations(relations())
    text = ", ".join(f"{ROWS[r].label} {m[r][0]:.2f}" for r in rows) + f"; mean over the {len(common)} tasks all rows ran"
    return verdict(ok, claim, text + (f"; {bands}" if ok is not None else ""))


def render_cost_rows() -> list[str]:
    """The rows not trained because of their cost (the paper's out-of-memory rows)."""
    return ["Not trained here: last 8 and last 16 raw frames (the paper's out-of-memory rows: on this machine "
            "they train 2 and 5 times slower per step than last 4); their inference cost is in the efficiency "
            "table."]


def reach(row: str) -> int | None:
    """How many frames back a row's history reaches (its window's ``max_back``): it can see
    the cue of a cue lag L while L <= reach. None for a row that reads no window."""
    window = train_toy.ivm.IntentVLAConfig(variant=ROWS[row].variant, **dict(ROWS[row].model)).variant_window()
    return None if window is None else window.max_back


def pooled_side(recs, row: str, lags) -> tuple:
    """A ``noise`` side of a row over several cue lags: its mean success over them, the
    episodes behind it, and its per-seed means over them."""
    sel = [r for r in recs if r["row"] == row and r["cue_lag"] in lags]
    by_seed: dict[int, list[float]] = {}
    for r in sel:
        by_seed.setdefault(r["seed"], []).append(r["success_rate"])
    return mean_of(sel, row), sum(r["n_episodes"] for r in sel), [float(np.mean(v)) for v in by_seed.values()]


def lag_sweep_claims(recs, table: Table) -> list[str]:
    """The window-coverage law on the lag sweep, a line per history row and one over them all:
    the row is above frame-only at the lags its window covers (L <= reach) and level with it
    at the lags past its reach, each side pooled over those lags (``check_relations``)."""
    lags = list(table.cue_lags)
    lines, every, verdicts = [], [], {}
    for row in table.rows:
        frames_back = reach(row)
        if frames_back is None:
            continue
        covered, past = [lag for lag in lags if lag <= frames_back], [lag for lag in lags if lag > frames_back]
        relations, numbers = [], []
        for part, op, words in ((covered, ">", "L <= "), (past, "~", "L > ")):
            if part:
                a, b = pooled_side(recs, row, part), pooled_side(recs, "frame", part)
                relations.append((a, op, b))
                numbers.append(f"{a[0]:.2f} vs {b[0]:.2f} at {words}{frames_back}")
        every += relations
        ok, bands = check_relations(relations)
        verdicts[row] = ok
        claim = f"{ROWS[row].label} (reach {frames_back}) above frame-only while it covers the lag, level past it"
        lines.append("  " + verdict(ok, claim, ", ".join(numbers) + (f"; {bands}" if ok is not None else "")))
    ok, _ = check_relations(every)
    counts = [f"{sum(v == want for v in verdicts.values())} of {len(verdicts)} rows {word}"
              for want, word in ((True, "reproduce"), (NOISE, "within noise"), (False, "do not"))]
    failing = [ROWS[row].label for row, v in verdicts.items() if v is False]
    head = verdict(ok, "each window above frame-only while it covers the cue lag and level with it past its reach",
                   ", ".join(counts) + (f": {', '.join(failing)}" if failing else "")
                   + "; each against frame-only pooled over the same lags")
    return [head] + lines


def render_lag_sweep(recs, table: Table) -> list[str]:
    group = table.groups[0]
    tasks = group_tasks(group)
    lags = [lag for lag in table.cue_lags]
    recs = select(recs, group=group, replan=table.replans[0])
    lines = [f"Success on {', '.join(short(t) for t in tasks)} ({seeds_note(recs)}):", "",
             "| row | " + " | ".join(f"lag {lag}" for lag in lags) + " |", "|" + " --- |" * (len(lags) + 1)]
    for row in table.rows:
        cells = [cell(per_seed(select(recs, row=row, cue_lag=lag), "success_rate", tasks)) for lag in lags]
        lines.append(f"| {ROWS[row].label} | " + " | ".join(cells) + " |")
    return lines + [""] + lag_sweep_claims(recs, table) + ["", "Figure: `lag_sweep.png`."]


def render_replan(recs, table: Table) -> list[str]:
    lines = [f"Closed-loop P_switch (rollout / model) and success on the default tasks ({seeds_note(recs)}):", "",
             "| row | " + " | ".join(f"r = {r}" for r in table.replans) + " |", "|" + " --- |" * (len(table.replans) + 1)]
    for row in table.rows:
        cells = []
        tasks = group_tasks(table.groups[0])
        for r in table.replans:
            sel = select(recs, row=row, replan=r, group=table.groups[0], cue_lag=table.cue_lags[0])
            roll, model, success = (cell(per_seed(sel, k, tasks)) for k in ("p_switch_rollout", "p_switch_model",
                                                                              "success_rate"))
            cells.append(f"{roll} / {model} (success {success})" if sel else "-")
        lines.append(f"| {ROWS[row].label} | " + " | ".join(cells) + " |")
    return lines + ["", "Figure: `p_switch_vs_r.png`."]



def render_icc(records) -> list[str]:
    """ICC-L2 of IntentVLA-mini against 4-of-16 on the main table's jobs, whole action and xy."""
    recs = select(records, cue_lag=0, replan=4)
    lines = ["## ICC-L2 in ambiguity windows (paper: ICC figure)", "",
             f"IntentVLA-mini against 4-of-16 raw frames, main table's policies ({seeds_note(select(recs, row='intent'))}); "
             "each cell 4-of-16 → IntentVLA-mini (relative change); the paper's task averages: mean 0.219 → 0.181 "
             "(-17.6%), p90 0.298 → 0.233 (-21.7%), std 0.093 → 0.046.", "",
             "A family or 'all tasks' averages the (seed, task) cells where both rows have decision pairs; "
             "the last column counts the pairs behind each row's cells.", "",
             "| task | mean | p90 | std | xy mean | xy p90 | decision pairs |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    keys = ("icc_l2_mean", "icc_l2_p90", "icc_l2_std", "icc_l2_xy_mean", "icc_l2_xy_p90")
    groups = [(short(t), [t]) for t in toy_env.TASKS] + [(f, group_tasks(f)) for f in FAMILY_GROUPS] + [("all tasks", list(toy_env.TASKS))]
    by_cell = {(r["row"], r["seed"], r["task"]): r for r in recs if r["row"] in ("raw_uniform", "intent")}

    def measured(r):
        return r is not None and r.get("n_icc_pairs") and all(r.get(k) is not None and math.isfinite(r[k]) for k in keys)

    for name, tasks in groups:
        both = [(seed, task) for (row, seed, task) in by_cell if row == "intent" and task in tasks
                and measured(by_cell[row, seed, task]) and measured(by_cell.get(("raw_uniform", seed, task)))]
        if not both:
            lines.append(f"| {name} | " + " | ".join("-" for _ in keys) + " | 0 / 0 |")
            continue
        cells = []
        for k in keys:
            a, b = (float(np.mean([by_cell[row, seed, task][k] for seed, task in both])) for row in ("raw_uniform", "intent"))
            cells.append(f"{a:.3f} → {b:.3f} ({100 * (b - a) / a:+.0f}%)" if a else f"{a:.3f} → {b:.3f}")
        n = [sum(by_cell[row, seed, task]["n_icc_pairs"] for seed, task in both) for row in ("raw_uniform", "intent")]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {n[0]} / {n[1]} |")
    return lines


def render_p_switch(records) -> list[str]:
    """Closed-loop P_switch grouped by M against 1 - 1/M, for every row of the main table, and
    the mean ICC-L2 of decision pairs that switched intent against those that did not."""
    recs = select(records, cue_lag=0, replan=4)
    ms = sorted({int(m) for r in recs for m in r.get("p_switch_by_m", {})})
    if not ms:
        return ["## P_switch by M (appendix: mode switching)", "", "No decision pairs in ambiguity windows yet."]
    lines = ["## P_switch by M (appendix: mode switching)", "",
             f"Rollout / model P_switch per number M of intents one frame aliases, pooled over the main table's "
             f"tasks ({seeds_note(recs)}); 1 - 1/M is what a policy that re-draws its intent uniformly would show.", "",
             "| row | " + " | ".join(f"M = {m} (1 - 1/M = {1 - 1 / m:.2f})" for m in ms) + " | ICC-L2 switching / not |",
             "|" + " --- |" * (len(ms) + 2)]
    for row in TABLES["main"].rows:
        sel = select(recs, row=row)
        if not sel:
            continue
        cells = []
        for m in ms:
            parts = [r["p_switch_by_m"][str(m)] for r in sel if str(m) in r.get("p_switch_by_m", {})]
            roll = _pooled(parts, "p_switch_rollout", "n_pairs")
            model = _pooled(parts, "p_switch_model", "n_model")
            n = sum(p["n_pairs"] for p in parts)
            cells.append(f"{roll:.2f} / {model:.2f} (n = {n})" if n else "-")
        sw = _pooled([r["icc_l2_by_switch"]["switch"] for r in sel if "icc_l2_by_switch" in r], "icc_l2_mean", "n")
        no = _pooled([r["icc_l2_by_switch"]["no_switch"] for r in sel if "icc_l2_by_switch" in r], "icc_l2_mean", "n")
        lines.append(f"| {ROWS[row].label} | " + " | ".join(cells) + f" | {sw:.3f} / {no:.3f} |")
    return lines


def _pooled(parts: list[dict], key: str, weight: str) -> float:
    """The mean of ``key`` over parts, weighted by their counts ``weight`` (NaN if none)."""
    kept = [p for p in parts if p[weight] and p[key] is not None and math.isfinite(p[key])]  # JSON: NaN -> null
    num, den = sum(p[key] * p[weight] for p in kept), sum(p[weight] for p in kept)
    return num / den if den else float("nan")


def render_efficiency(rows: list[dict] | None) -> list[str]:
    lines = ["## Inference efficiency (paper: 11.77 / 7.53 / 6.45 Hz for frame-only / IntentVLA / 16 raw frames)", ""]
    if not rows:
        return lines + ["Not measured yet (`--tables efficiency`)."]
    lines += ["`python benchmarks/bench_model.py` (2 torch threads, batch 1, one process per row, median of 60 calls); "
              "'cached' reuses each past frame's per-frame history tokens, 'uncached' runs the history encoder "
              "on the whole window for every chunk (as the paper's VGGT does: the row to compare with 7.53 Hz).", "",
              "| model | latency / chunk (ms) | chunks/s | peak memory (MiB) |", "| --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['name']} | {r['median_ms']:.1f} | {1000 / r['median_ms']:.1f} | {r['peak_mib']:.1f} |")
    return lines


def plot_figures(records, out: str, tables: dict) -> list[str]:
    """The main table's success per family, the lag sweep and P_switch against r, each from its
    table's records (``table_records``)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    table = tables.get("main")
    recs = [] if table is None else [r for r in table_records(records, table)[0] if r["group"] in table.groups
                                     and r["cue_lag"] == table.cue_lags[0] and r["replan"] == table.replans[0]]
    if recs:  # success per group and row, as the main table's first grid
        groups = [g for g in table.groups if any(r["group"] == g for r in recs)]
        fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(groups), 3.2))
        width = 0.8 / len(table.rows)
        for j, row in enumerate(table.rows):
            ys = [np.mean(per_seed(recs, "success_rate", group_tasks(g), row=row) or [np.nan]) for g in groups]
            ax.bar(np.arange(len(groups)) + (j - (len(table.rows) - 1) / 2) * width, ys, width, label=ROWS[row].label)
        ax.set_xticks(np.arange(len(groups)), groups, fontsize=8)
        ax.set_ylim(0, 1.45)  # room for the legend above the bars
        ax.set_yticks(np.linspace(0, 1, 6))
        ax.set_ylabel("closed-loop success")
        ax.legend(fontsize=6, ncol=3, loc="upper center")
        fig.tight_layout()
        written.append(os.path.join(out, "main.png"))
        atomic_write(written[-1], lambda f: fig.savefig(f, format="png", dpi=120))
        plt.close(fig)
    table = tables.get("lag_sweep")
    recs = [] if table is None else [r for r in table_records(records, table)[0]
                                     if r["group"] == table.groups[0] and r["replan"] == 4]
    if recs:
        tasks = group_tasks(table.groups[0])
        fig, ax = plt.subplots(figsize=(5, 3.2))
        for row in table.rows:
            pts = [(lag, np.mean(v)) for lag in table.cue_lags
                   if (v := per_seed(select(recs, row=row, cue_lag=lag), "success_rate", tasks))]
            if pts:
                ax.plot(*zip(*pts), marker="o", label=ROWS[row].label)
        ax.set_xlabel("cue lag L (steps)")
        ax.set_ylabel("closed-loop success")
        ax.set_title(", ".join(short(t) for t in tasks), fontsize=9)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
        fig.tight_layout()
        written.append(os.path.join(out, "lag_sweep.png"))
        atomic_write(written[-1], lambda f: fig.savefig(f, format="png", dpi=120))
        plt.close(fig)
    table = tables.get("replan")
    recs = [] if table is None else [r for r in table_records(records, table)[0] if r["group"] == table.groups[0]
                                     and r["cue_lag"] == table.cue_lags[0]]
    if recs:
        fig, ax = plt.subplots(figsize=(4.5, 3.2))
        tasks = group_tasks(table.groups[0])
        for row in table.rows:  # as the table's cells: tasks averaged per seed, undefined ones left out
            pts = [(r, np.mean(v)) for r in table.replans
                   if (v := per_seed(select(recs, row=row, replan=r), "p_switch_model", tasks))]
            if pts:
                ax.plot(*zip(*pts), marker="o", label=ROWS[row].label)
        ax.axhline(0.5, color="grey", ls=":", label="1 - 1/M, M = 2")
        ax.set_xlabel("replan interval r")
        ax.set_ylabel("P_switch (model)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        written.append(os.path.join(out, "p_switch_vs_r.png"))
        atomic_write(written[-1], lambda f: fig.savefig(f, format="png", dpi=120))
        plt.close(fig)
    return written


# ----------------------------------------------------------------------------- command line
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        description="Train and evaluate every row of the paper's tables at toy scale (resumable), and "
                    "render them as markdown and figures.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=list(SUITE_SEEDS),
                    help="seeds of every job (0-9 were used to develop and report the default job)")
    ap.add_argument("--tables", nargs="+", default=list(TABLE_ORDER), choices=TABLE_ORDER,
                    help="tables to run and render (icc and p_switch read the main table's jobs)")
    ap.add_argument("--groups", nargs="+", choices=FAMILY_GROUPS,
                    help="run only the jobs on these families (e.g. one process per family group on a "
                         "machine with spare cores; processes may share one --out if they name the same --tables, "
                         "--seeds, --runs, --steps and --episodes; a job that another process is running, e.g. one "
                         "two tables share, is left to it)")
    ap.add_argument("--rows", nargs="+", choices=tuple(ROWS),
                    help="run only the jobs of these rows (e.g. leave out the slow raw-frame rows, or split a "
                         "one-task table such as lag_sweep over processes)")
    ap.add_argument("--steps", type=int, default=1000, help="optimiser steps of every policy (the same for all rows)")
    ap.add_argument("--episodes", type=int, default=50, help="closed-loop evaluation episodes per task")
    ap.add_argument("--threads", type=int, default=0,
                    help="torch threads per job (0: all cores); with 1 a second process can share a 2-core "
                         "machine without slowing both down (its tables say so)")
    ap.add_argument("--out", default="results/paper_tables", help="results folder: records, tables, figures")
    ap.add_argument("--runs", default="runs/paper_tables", help="where the jobs' run folders (checkpoints) go")
    ap.add_argument("--reevaluate", action="store_true",
                    help="evaluate again, on their stored policies, the finished jobs that other code evaluated "
                         "(after a change of evaluation code only: the policies are not trained again); without "
                         "it such jobs are refused")
    ap.add_argument("--render", action="store_true",
                    help="run nothing: render the tables from the jobs that have finished (e.g. every table, "
                         "after processes ran some of them)")
    ap.add_argument("--fast", action="store_true",
                    help="tiny everything, one group per table: runs every code path in about a minute "
                         "(its numbers mean nothing; written under runs/paper_tables_fast by default)")
    return ap


def main(argv=None) -> None:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.fast:  # one seed; nothing written beside the real results
        args.seeds = args.seeds[:1]
        if args.out == ap.get_default("out"):
            args.out = os.path.join("runs", "paper_tables_fast")
        if args.runs == ap.get_default("runs"):
            args.runs = os.path.join(args.out, "runs")
    args.command = "python -m benchmarks.paper_tables " + " ".join(argv if argv is not None else sys.argv[1:])
    for name in ("steps", "episodes"):
        if getattr(args, name) < 1:
            ap.error(f"--{name}={getattr(args, name)}; accepted: an integer >= 1")
    tables = {n: TABLES[n] for n in args.tables if n in TABLES}
    if ("icc" in args.tables or "p_switch" in args.tables) and "main" not in tables:
        tables["main"] = TABLES["main"]  # they read its jobs
    if args.fast:  # one short task for every table (so tables share jobs), one lag, two intervals
        tables = {n: dataclasses.replace(t, groups=(FAST_GROUP,), cue_lags=t.cue_lags[:1], replans=t.replans[-2:])
                  for n, t in tables.items()}
    args.table_specs = tables  # the renderer reads the same grids
    jobs = [] if args.render else jobs_to_run(tables, args.seeds, args.groups, args.rows)
    old = [] if args.reevaluate else outdated(jobs, args)
    if old:
        ap.error(f"{len(old)} finished jobs were evaluated by other code than this ({this_code()}), "
                 f"e.g. {old[0]}; accepted: --reevaluate (if only evaluation code changed: their policies are "
                 "evaluated again) or another --runs (everything trained again)")
    os.makedirs(args.out, exist_ok=True)
    args.kept = results_records(args.out)
    seconds_path = os.path.join(args.out, "job_seconds.json")  # every finished job's wall time, kept
    stored = read_json(seconds_path) if os.path.exists(seconds_path) else {}
    efficiency_path = os.path.join(args.out, "efficiency.json")
    t0 = time.time()
    for i, job in enumerate(jobs):
        print(f"\n=== job {i + 1}/{len(jobs)}: {job.row} on {job.group}, cue lag "
              f"{job.cue_lag or 'benchmark'}, r = {job.replan}, seed {job.seed} "
              f"({(time.time() - t0) / 60:.1f} min so far)", flush=True)
        if run_job(job, args):
            publish(tables, stored, args, read_json(efficiency_path) if os.path.exists(efficiency_path) else None)
    efficiency = read_json(efficiency_path) if os.path.exists(efficiency_path) else None
    # A process running part of the jobs measures no latency: another may still be training beside it.
    if "efficiency" in args.tables and not args.render and not args.groups and not args.rows:
        efficiency = run_efficiency(args)
        write_json(efficiency_path, efficiency)
    files = publish(tables, stored, args, efficiency if "efficiency" in args.tables else None)
    print(f"\n{len(jobs)} jobs in {(time.time() - t0) / 60:.1f} min; written: {', '.join(files)}")


def publish(tables: dict, stored: dict, args, efficiency) -> list[str]:
    """Gather every finished job and write records, job times, tables and figures, holding
    ``<out>/.render.lock`` so that processes sharing one --out write one at a time."""
    with open(os.path.join(args.out, ".render.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes (or the process dies)
        return write_outputs(gather(tables, stored, args), efficiency, args)


def gather(tables: dict, stored: dict, args) -> list[dict]:
    """The records of every finished job of ``tables`` on the seeds, whichever process ran it
    (so processes that split the jobs with --groups or --rows may share one --out) or whichever
    machine (``kept_records``), and their wall times (into ``args.job_seconds`` and, merged with
    ``stored``, job_seconds.json). records.json gets them and, as they were, the kept records
    of every other job."""
    records, args.job_seconds = [], {}
    jobs = jobs_to_run(tables, args.seeds)
    for job in jobs:
        new = job_records(job, args)
        if new:
            records += new
            args.job_seconds[job.folder("")] = stored[job.folder("")] = job_seconds(job, args, stored)
    named = set(jobs)  # the jobs of other tables or seeds keep their records as they were
    write_json(os.path.join(args.out, "records.json"),
               records + [r for job, recs in args.kept.items() if job not in named for r in recs])
    write_json(os.path.join(args.out, "job_seconds.json"), stored)
    return records


def write_outputs(records, efficiency, args) -> list[str]:
    path, text = os.path.join(args.out, "tables.md"), render(records, efficiency, args) + "\n"
    atomic_write(path, lambda f: f.write(text.encode()))
    return [os.path.join(args.out, "records.json"), path] + plot_figures(records, args.out, args.table_specs)


if __name__ == "__main__":
    main()

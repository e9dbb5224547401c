"""How far apart can two runs of one table cell land? The suite's noise in its three parts, side
by side, and the evaluation episodes and seeds they imply.

A cell of the paper tables is one row's success on one task, averaged over seeds. It moves
for three reasons, measured here on the same cells:

    binomial  a finite number of closed-loop episodes: the same trained policy, evaluated on
              disjoint sets of episodes (``EPISODE_SETS`` of ``SET_EPISODES``), lands apart
              by about sqrt(p (1 - p) / E);
    seeds     another seed is another trained policy (other demos, initial weights, batches):
              the same job on the suite's seeds, from the committed records;
    numerics  the same seed on other kernels: the same job trained with another torch thread
              count (``THREADS``) sums in another order, and training is chaotic enough that
              the bits it changes change the policy.

The cells (``CELLS``) are one row on one family each, a low, a middle and a high success, on
three of the four families; each is trained on seed 10 at every thread count, into the
suite's own training folders (``runs/paper_tables/train``, under the suite's train keys: a
suite run reuses them, and they reuse its), and evaluated on the disjoint episode sets. The
first set is the suite's own evaluation of that seed, so at one thread it also says whether
this machine reproduces the committed record.

What the numbers imply (the arithmetic, ``stats.band_parts`` and ``sizing``) is rendered
into ``docs/noise.md`` from the measurements (``results/noise/measurements.json``) and the
suite's records; ``--render`` rebuilds it from them without running anything:

    python -m benchmarks.noise            # measure what is missing (about 40 min on 2 cores), render
    python -m benchmarks.noise --render   # render docs/noise.md from the stored measurements
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import cli_checks  # noqa: E402
import toy_env  # noqa: E402
from run_utils import FileLock, read_json, write_json  # noqa: E402

from benchmarks.paper_tables import jobs, spec  # noqa: E402
from benchmarks.paper_tables.keys import Keys, key_of  # noqa: E402

# One row on one family each: a low (CookAndReturn ~0.1), middle and high (bimanual ~0.9) success.
CELLS = (spec.Job("intent", "back_and_forth", 0, spec.TRAIN_REPLAN, 10),
         spec.Job("intent", "crossing_path", 0, spec.TRAIN_REPLAN, 10),
         spec.Job("memory_gphi", "bimanual", 0, spec.TRAIN_REPLAN, 10))
THREADS = (1, 2)  # torch threads of the trainings (1: the suite's own, the committed records')
EPISODE_SETS = 4  # disjoint sets of evaluation episodes per task
SET_EPISODES = 50  # episodes per set: the suite's default, so that set 0 is its evaluation
# The measurements were made beside the suite's first recipe (spec.FIRST_RECIPE_SEEDS, 1,000
# steps) and stay on its seeds and folder.
STEPS = 1000  # the suite's training steps under that recipe
MEASUREMENTS = os.path.join(ROOT, "results", "noise", "measurements.json")
SUITE_OUT = os.path.join(ROOT, "results", "paper_tables")
RUNS = os.path.join(ROOT, "runs", "paper_tables")
DOC = os.path.join(ROOT, "docs", "noise.md")


def suite_at(threads: int) -> jobs.Suite:
    return jobs.Suite(out=SUITE_OUT, runs=RUNS, steps=STEPS, episodes=SET_EPISODES, threads=threads)


def read_measurements(path: str = MEASUREMENTS) -> list[dict]:
    return read_json(path) if os.path.exists(path) else []


def append_measurements(new: list[dict], path: str = MEASUREMENTS) -> None:
    """Append under a lock (two measuring processes may share the file); nothing is removed."""
    with FileLock(path + ".lock"):
        kept = read_measurements(path)
        have = {m["key"] for m in kept}
        write_json(path, kept + [m for m in new if m["key"] not in have])


def measure_cell(job: spec.Job, threads: int, keys: Keys, path: str = MEASUREMENTS) -> list[dict]:
    """Train ``job`` at ``threads`` (unless its training is there) and evaluate it on every
    task of its group on each disjoint episode set not measured yet; returns the new rows.
    Each row is keyed by the suite's eval key of that job (its code and settings) and the set."""
    import torch

    import evaluation
    import intentvla_policy
    import toy_env
    import train_toy

    torch.set_num_threads(threads)
    suite = suite_at(threads)
    tjob, train_key, folder = jobs.training_of(job, suite, keys)
    cfg = jobs.job_cfg(job, suite, folder)
    eval_key = keys.eval_key(job, cfg, train_key)
    have = {m["key"] for m in read_measurements(path)}
    wanted = [(task, k) for task in cfg.task_ids() for k in range(EPISODE_SETS)
              if key_of("noise", eval_key, task, k, SET_EPISODES) not in have]
    if not wanted:
        return []
    t0 = time.time()
    if train_toy.run_folder_mismatch(dataclasses.replace(cfg, eval_episodes=0)):
        print(f"training {job.name()} at {threads} thread(s) into {folder}", flush=True)
        jobs.train(dataclasses.replace(cfg, eval_episodes=0))
    train_seconds = time.time() - t0
    policy = intentvla_policy.IntentVLAPolicy.from_pretrained(os.path.join(folder, spec.ROWS[job.row].variant))
    policy.eval()
    every = toy_env.episode_seeds(job.seed, EPISODE_SETS * SET_EPISODES, split="eval")
    rows = []
    for task, k in wanted:
        t1 = time.time()
        seeds = every[k * SET_EPISODES:(k + 1) * SET_EPISODES]
        episodes = evaluation.run_episodes(policy, task, seeds, model_samples=0, cue_lag=cfg.task_cue_lag(task))
        wins = sum(e["success"] for e in episodes)
        rows.append({"key": key_of("noise", eval_key, task, k, SET_EPISODES), "cell": job.name(), "row": job.row,
                     "group": job.group, "seed": job.seed, "threads": threads, "task": task, "set": k,
                     "episodes": len(episodes), "successes": int(wins), "train_key": train_key,
                     "eval_key": eval_key, "train_seconds": train_seconds, "eval_seconds": time.time() - t1})
        print(f"  {spec.short(task)} set {k}: {wins}/{len(episodes)}", flush=True)
    append_measurements(rows, path)
    return rows


# ----------------------------------------------------------------------------- the report
TARGET_BAND = 0.05  # the band a resolved claim should have
EPISODE_CHOICES = (50, 100, 200)  # evaluation episodes per task the sizing compares
SUCCESS_LEVELS = ((0.0, 0.1), (0.1, 0.3), (0.3, 0.7), (0.7, 0.9), (0.9, 1.01))


# The table re-run at the size the report chooses for it: the components table needs 5 seeds
# for +-0.05 (the sizes table), the cheapest of the claims left within noise to bring there.
RESIZED_TABLE = "components"
RESIZED_SEEDS = (10, 11, 12, 13, 14)


def all_suite_records() -> list[dict]:
    from benchmarks.paper_tables.records import RecordStore
    return [r for r in RecordStore(SUITE_OUT).read() if "replaced_by" not in r]


def suite_records() -> list[dict]:
    """The records of the suite's seeds: what the spread, the bands and the sizes are measured on
    (the tables render the same seeds)."""
    return [r for r in all_suite_records() if r["seed"] in spec.FIRST_RECIPE_SEEDS]


def cell_rows(measurements: list[dict], records: list[dict], spreads: dict) -> list[dict]:
    """Per measured (row, task): success at each thread count over every set, the spread of the
    disjoint sets against the binomial one, the seed spread of the records, and the record of
    the same seed (which set 0 at one thread should reproduce)."""
    import numpy as np
    out = []
    for job in CELLS:
        for task in spec.group_tasks(job.group):
            mine = [m for m in measurements if m["cell"] == job.name() and m["task"] == task]
            if not mine:
                continue
            by_threads = {t: sorted((m for m in mine if m["threads"] == t), key=lambda m: m["set"]) for t in THREADS}
            one = by_threads[1]
            rates = [m["successes"] / m["episodes"] for m in one]
            p = sum(m["successes"] for m in one) / max(1, sum(m["episodes"] for m in one))
            two = by_threads[2]
            p2 = sum(m["successes"] for m in two) / sum(m["episodes"] for m in two) if two else float("nan")
            set0_two = two[0]["successes"] / two[0]["episodes"] if two and two[0]["set"] == 0 else float("nan")
            recs = [r for r in records if r["row"] == job.row and r["task"] == task and r["cue_lag"] == job.cue_lag
                    and r["replan"] == job.replan]
            seed_rates = [r["success_rate"] for r in sorted(recs, key=lambda r: r["seed"])]
            same_seed = [r["success_rate"] for r in recs if r["seed"] == job.seed]
            out.append({"row": job.row, "task": task, "sets": len(rates), "p": p, "p_two_threads": p2,
                        "episodes_each": sum(m["episodes"] for m in one),
                        "set_sd": float(np.std(rates, ddof=1)) if len(rates) > 1 else float("nan"),
                        "binomial_sd": (p * (1 - p) / SET_EPISODES) ** 0.5,
                        "seed_sd": float(np.std(seed_rates, ddof=1)) if len(seed_rates) > 1 else float("nan"),
                        "seeds": [r["seed"] for r in sorted(recs, key=lambda r: r["seed"])],
                        "seed_part_sd": ((spreads.get(job.row) or 0.0) * p * (1 - p)) ** 0.5,
                        "record": same_seed[0] if same_seed else float("nan"),
                        "set0": rates[0] if rates else float("nan"), "set0_two_threads": set0_two})
    return out


def numerics_spread(cells: list[dict]) -> float | None:
    """The numerics part as a spread c (``stats.training_spread``'s units): for each cell, the
    1- and 2-thread trainings differ by d, E[d^2] = 2 (c_num p (1 - p) + p (1 - p) / n), so
    c_num = sum(d^2 / 2 - q / n) / sum(q), q = p (1 - p) of the cell's mean over both."""
    num = den = 0.0
    for c in cells:
        if c["p_two_threads"] != c["p_two_threads"]:  # NaN: not measured
            continue
        m = (c["p"] + c["p_two_threads"]) / 2
        q = m * (1 - m)
        num += (c["p"] - c["p_two_threads"]) ** 2 / 2 - q / c["episodes_each"]
        den += q
    return num / den if den else None


def job_costs(records: list[dict]) -> dict:
    """Per (row, group): the median minutes of a job's fixed part (demos, pretrainings,
    training) and of its evaluation per episode per task, from the committed job times and
    the records' evaluation times (``suite_cost.job_parts``; the suite's jobs ran
    SET_EPISODES episodes per task)."""
    import statistics

    from benchmarks import suite_cost
    kept = read_json(os.path.join(SUITE_OUT, jobs.JOB_SECONDS_FILE))
    parts: dict = {}
    for job, (wall, _, evals) in suite_cost.job_parts(kept, records).items():
        parts.setdefault((job.row, job.group), []).append(((wall - evals) / 60, evals / 60 / SET_EPISODES))
    return {k: (statistics.median(f for f, _ in v), statistics.median(e for _, e in v)) for k, v in parts.items()}


def table_minutes(table, costs: dict, episodes: int) -> float:
    """Minutes of jobs one seed of ``table`` costs at ``episodes`` per task (trainings shared by
    the replan intervals counted once)."""
    return jobs_minutes(spec.jobs_of(table, [0]), costs, episodes)


def jobs_minutes(jobs_: list, costs: dict, episodes: int) -> float:
    """Minutes of ``jobs_`` (a training shared by replan intervals counted once); a job whose
    row and group have no committed time yet (a table that joined the suite since) is left out."""
    total, trained = 0.0, set()
    for job in jobs_:
        if (job.row, job.group) not in costs:
            continue
        fixed, per_episode = costs[(job.row, job.group)]
        key = (job.row, job.group, job.cue_lag)
        total += (0.0 if key in trained else fixed) + per_episode * episodes
        trained.add(key)
    return total


def untimed_jobs(costs: dict) -> list:
    """The jobs of one seed of every table whose row and group have no committed time yet."""
    return [j for j in spec.jobs_to_run(spec.TABLES, [0]) if (j.row, j.group) not in costs]


def suite_minutes(costs: dict, episodes: int) -> float:
    """Minutes of jobs one seed of every table costs (a job two tables share counted once; the
    jobs without a committed time left out: ``jobs_minutes``)."""
    return jobs_minutes(spec.jobs_to_run(spec.TABLES, [0]), costs, episodes)


def claim_list(records: list[dict], spreads: dict) -> list[tuple[str, object]]:
    from benchmarks.paper_tables import stats
    out = []
    for name in ("main", "window", "encoder", "components", "lag1"):
        table = spec.TABLES[name]
        recs, _ = stats.table_records(records, table)
        if not recs:
            continue
        if name == "main":
            out += [(name, c) for c in stats.main_claim_list(recs, table, spreads)]
        else:
            out.append((name, stats.family_claim_of(recs, table, name, spreads)))
    return out


def verdict_word(line: str) -> str:
    """The verdict of a claim line (the words in bold: reproduces, within noise, ...)."""
    return line.split("**")[1]


def fmt(x, d: int = 2) -> str:
    return "-" if x is None or x != x else f"{x:.{d}f}"


def render_doc(measurements: list[dict], records: list[dict], resized_records: list[dict] = ()) -> str:
    """docs/noise.md: the three parts side by side, the seed spread, the sizes they imply, and
    one table re-run at its size (``resized_records``: every seed's records)."""
    from benchmarks.paper_tables import stats
    spreads = stats.training_spreads(records)
    out = (render_parts(measurements, records, spreads) + render_spread(records, spreads)
           + render_sizes(records, spreads) + render_resized(list(resized_records), spreads))
    return "\n".join(out) + "\n"


def render_parts(measurements: list[dict], records: list[dict], spreads: dict) -> list[str]:
    """The page's head and the three parts of the measured cells side by side."""
    import math
    cells = cell_rows(measurements, records, spreads)
    c_num = numerics_spread(cells)
    pooled = spreads.get(None)
    f = fmt
    out = ["# The suite's noise, and the episodes and seeds a claim needs", "",
           "*How far apart two runs of one cell of the paper tables can land, from which of three causes, "
           "and how many evaluation episodes and seeds a claim needs for a noise band of about "
           f"±{TARGET_BAND:.2f}.*", "",
           "Rendered by `python -m benchmarks.noise --render` from "
           "[results/noise/measurements.json](../results/noise/measurements.json) (made by "
           "`python -m benchmarks.noise`, which trains what is missing) and the suite's records "
           "([results/paper_tables/records.json](../results/paper_tables/records.json)); nothing here is typed "
           "by hand. The claim lines of [tables.md](../results/paper_tables/tables.md) print each band in the "
           "two parts below; how to read them: [paper_tables.md](paper_tables.md).", "",
           "## Three parts, side by side", "",
           f"Each cell below is one trained policy (seed {CELLS[0].seed}, {STEPS} steps) evaluated on {EPISODE_SETS} "
           f"disjoint sets of {SET_EPISODES} episodes per task (set 0: the suite's own episodes), the same job "
           "trained with 2 torch threads instead of 1 (the numerics part), and the same job on the suite's seeds "
           "(the committed records).", "",
           "| row | task | success, 1 thread | sd over the sets | binomial sd | success, 2 threads | "
           "sd over seeds (records) | seed part sd | record, same seed | set 0, 1 thread |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for c in cells:
        out.append(f"| {spec.ROWS[c['row']].label} | {spec.short(c['task'])} | {f(c['p'])} | {f(c['set_sd'], 3)} | "
                   f"{f(c['binomial_sd'], 3)} | {f(c['p_two_threads'])} | {f(c['seed_sd'], 3)} "
                   f"({', '.join(map(str, c['seeds']))}) | {f(c['seed_part_sd'], 3)} | {f(c['record'])} | {f(c['set0'])} |")
    if not cells:
        out.append("| (not measured yet) | | | | | | | | | |")
    same = [c for c in cells if c["record"] == c["record"]]
    reproduced = sum(abs(c["record"] - c["set0"]) < 1e-9 for c in same)
    out += ["", "Columns: *success* over all sets; *sd over the sets*, the spread of one policy's success between "
            f"disjoint sets of {SET_EPISODES} episodes, beside the *binomial sd* sqrt(p (1 - p) / {SET_EPISODES}) it "
            "should match; *sd over seeds*, the committed records' spread over their seeds (binomial part "
            "included); *seed part sd*, sqrt(c p (1 - p)) with the row's seed spread c (below), the seed-to-seed "
            "part alone; *record, same seed* against *set 0*: the committed evaluation of this seed and this "
            "machine's re-run of it.", ""]
    measured = [c for c in cells if c["set_sd"] == c["set_sd"]]
    if measured:
        ratio_sets = sum(c["set_sd"] ** 2 for c in measured) / sum(c["binomial_sd"] ** 2 for c in measured)
        out.append(f"Binomial: over the {len(measured)} cells the disjoint sets vary {ratio_sets:.2f} times as much as "
                   "the binomial variance says (1 when an evaluation's noise is all binomial).")
    if same:
        kept = {r.get("threads") for r in records if r["seed"] == CELLS[0].seed}
        threads_said = ("those records did not keep their thread count (1 or 2)" if None in kept
                        else f"those records ran at {' or '.join(map(str, sorted(kept)))} thread(s)")
        out.append(f"This machine's 1-thread re-run gives the committed record's success on {reproduced} of "
                   f"{len(same)} cells ({threads_said}); where it differs, the re-run is another draw of the "
                   "numerics part below.")
    if c_num is not None:
        both = [c for c in cells if c["p_two_threads"] == c["p_two_threads"]]
        on_set0 = sum(abs(c["set0"] - c["set0_two_threads"]) for c in both) / len(both)
        on_all = sum(abs(c["p"] - c["p_two_threads"]) for c in both) / len(both)
        ratio = c_num / pooled if pooled else float("nan")
        out.append(f"Numerics: on the same {SET_EPISODES} episodes (set 0) the 1- and 2-thread trainings land "
                   f"{on_set0:.2f} apart on average, over all {EPISODE_SETS * SET_EPISODES} episodes {on_all:.2f} "
                   f"({len(both)} cells): a changed bit in training changes which episodes succeed. Beyond the "
                   f"binomial it adds a spread c = {f(c_num, 3)} ({f(ratio)} times the records' seed spread "
                   f"c = {f(pooled, 3)}; a rough estimate from {len(both)} cells, each difference carrying a "
                   f"binomial sd of about {math.sqrt(2 * 0.25 / (EPISODE_SETS * SET_EPISODES)):.2f}). " + (
                       "It moves a policy about as far as a new seed does: a re-run on another CPU or thread "
                       "count is one more draw of the seed part, and only more seeds average it out."
                       if 0.5 <= ratio <= 2 else
                       "It moves a policy's success much less than a new seed does: a re-run on another thread "
                       "count is mostly a new binomial draw (more episodes average it out), and the seed part is "
                       "the training itself." if ratio < 0.5 else
                       "It moves a policy further than a new seed of the records does: the thread count belongs "
                       "in every comparison's settings (it is in the train key)."))
    return out


def render_spread(records: list[dict], spreads: dict) -> list[str]:
    """The seed spread c: its p (1 - p) shape per success level, and each row's."""
    import math

    import numpy as np

    from benchmarks.paper_tables import stats
    pooled, f = spreads.get(None), fmt
    out: list[str] = []
    out += ["", "## The seed spread", "",
            "A new seed moves a cell of success p by sd sqrt(c p (1 - p)) beyond its binomial part "
            "(`stats.training_spread`): the trained policy behaves as if drawn with 1 / c episodes' worth of "
            "binomial noise, so a cell's variance over seeds is p (1 - p) (c + 1 / E) for E episodes. The "
            "p (1 - p) shape, checked per success level over every cell the records ran on two or more seeds:", "",
            "| success level | cells | sd over seeds | binomial part | seed part | sqrt(c p (1 - p)), pooled c |",
            "|---|---|---|---|---|---|"]
    cells_all: dict = {}
    for r in records:
        cells_all.setdefault((r["row"], r["task"], r["cue_lag"], r["replan"]), []).append(r)
    for lo, hi in SUCCESS_LEVELS:
        group = [v for v in cells_all.values() if len(v) > 1 and lo <= np.mean([r["success_rate"] for r in v]) < hi]
        if not group:
            continue
        s2 = np.mean([np.var([r["success_rate"] for r in v], ddof=1) for v in group])
        b = np.mean([np.mean([r["success_rate"] * (1 - r["success_rate"]) / (r["n_episodes"] - 1) for r in v]) for v in group])
        m = np.mean([np.mean([r["success_rate"] for r in v]) for v in group])
        out.append(f"| {lo:.1f}-{min(hi, 1.0):.1f} (mean {m:.2f}) | {len(group)} | {math.sqrt(s2):.3f} | {math.sqrt(b):.3f} | "
                   f"{math.sqrt(max(s2 - b, 0)):.3f} | {math.sqrt((pooled or 0) * m * (1 - m)):.3f} |")
    out += ["", f"Pooled c = {f(pooled, 3)}; each row's own (from its cells, used by the claim lines where a row has "
            f"{stats.SPREAD_MIN_CELLS} or more): " + ", ".join(f"{spec.ROWS[r].label} {c:.3f}" for r, c in
                                                               sorted(spreads.items(), key=lambda kv: str(kv[0])) if r), ""]
    return out


def render_sizes(records: list[dict], spreads: dict) -> list[str]:
    """The cost of a job, each claim's band now and the seeds it needs, the chosen sizes and the
    verdicts projected at them."""
    import math

    import numpy as np

    from benchmarks.paper_tables import stats
    pooled = spreads.get(None)
    out: list[str] = []
    costs = job_costs(records)
    untimed = untimed_jobs(costs)
    fixed = float(np.median([v[0] for v in costs.values()])) if costs else float("nan")
    per_ep = float(np.median([v[1] for v in costs.values()])) if costs else float("nan")
    best_e = math.sqrt(fixed / ((pooled or float("nan")) * per_ep)) if pooled and per_ep else float("nan")

    def cost_ratio(e):
        return (fixed + per_ep * e) * (1 / e + (pooled or 0))
    out += ["## Episodes and seeds", "",
            f"Cost of a job (medians of the committed jobs): {fixed:.1f} min fixed (demos, pretrainings, training) "
            f"and {per_ep * 50:.2f} min of evaluation at 50 episodes per task (all its tasks). A seed's variance is "
            "(c + 1 / E) q and its cost (fixed + E x eval), so the episodes that buy a band cheapest are "
            f"E* = sqrt(fixed / (c x eval per episode)) = {best_e:.0f} with the pooled c; the cost of a band "
            "against E is flat near it (cost x variance, relative to E = 50: " +
            ", ".join(f"E = {e}: {cost_ratio(e) / cost_ratio(50):.2f}" for e in EPISODE_CHOICES) + "). "
            "Episodes beyond the suite's 50 buy almost nothing: the seed part is most of every band, and only "
            "seeds shrink it.", "",
            f"Each claim's band now (its parts) and the seeds it needs for ±{TARGET_BAND:.2f} (every relation of "
            "the claim), with the minutes of jobs one seed of its table costs (`job_seconds.json`):", "",
            "| table | claim | band now | seeds for ±0.05 at 50 / 100 / 200 episodes | minutes of jobs per seed (50 ep.) |",
            "|---|---|---|---|---|"]
    claims = claim_list(records, spreads)
    seeds_now = len({r["seed"] for r in records})
    for name, claim in claims:
        bands = "; ".join(stats.band_note(stats.band_parts(a, b)) for a, _, b in claim.relations)
        need = [stats.seeds_for_band(claim, e, TARGET_BAND) for e in EPISODE_CHOICES]
        out.append(f"| {name} | {claim.words} | {bands} | {' / '.join('-' if n is None else str(n) for n in need)} | "
                   f"{table_minutes(spec.TABLES[name], costs, 50):.0f} |")
    need50 = {claim.words: stats.seeds_for_band(claim, SET_EPISODES, TARGET_BAND) for _, claim in claims}
    # The claims over the task average (every side over all the tasks) size the report seeds: they are
    # the paper's headline numbers; a claim over a subset of tasks rests on fewer cells per seed.
    n_tasks = len(toy_env.TASKS)
    average = [c.words for _, c in claims if all(len(x.cell_means) >= n_tasks for a, _, b in c.relations for x in (a, b))]
    sized = [need50[w] for w in average if need50[w] is not None]
    chosen = max(sized) if sized else None
    out += [""]
    if chosen:
        beyond = [f"{w} ({n})" for w, n in need50.items() if n is not None and n > chosen]
        main_minutes = table_minutes(spec.TABLES["main"], costs, SET_EPISODES)
        out += [f"Chosen sizes: {SET_EPISODES} episodes per task, and {chosen} report seeds, the most any claim over "
                f"the task average needs ({len(sized)} such claims; the paper's headline numbers are task averages). "
                f"The suite keeps {SET_EPISODES} episodes: E* is not much cheaper (the table above), and it moves with "
                f"c, which differs between rows ({min(v for k, v in spreads.items() if k):.3f} to "
                f"{max(v for k, v in spreads.items() if k):.3f}). One seed of the main table costs {main_minutes:.0f} "
                f"minutes of jobs, so {chosen} seeds of it {chosen * main_minutes / 60:.0f} hours on one core. Out of "
                "reach at that size (seeds each needs), because each rests on a subset of the tasks, 2 to 6 cells a "
                "seed where the task average has 8: " + ("; ".join(beyond) if beyond else "none") + ". They stay "
                "within noise at this scale unless their gap is large.",
                "", f"The suite's default `--seeds` stays the three committed ones: {chosen} seeds of every table "
                f"would be {chosen * suite_minutes(costs, SET_EPISODES) / 60:.0f} hours of jobs on one core"
                + (f", leaving out the {len(untimed)} jobs a seed that have no committed time yet" if untimed else "")
                + f" (a report run passes its seeds: `--seeds` with {chosen} of them).", ""]
        out += [f"Projected at {chosen} seeds ({SET_EPISODES} episodes), the means held where they are (a "
                "projection, not a measurement: a re-run moves the means too):", ""]
        moved = 0
        for name, claim in claims:
            before, after = claim.line(), stats.resized(claim, chosen, SET_EPISODES).line()
            moved += verdict_word(before) != verdict_word(after)
            out.append(f"- {name}: {claim.words}: **{verdict_word(before)}** at {seeds_now} seeds -> **{verdict_word(after)}**")
        out += ["", f"{moved} of {len(claims)} claims would change verdict."]
    return out



def relation_states(claim) -> list[str]:
    """Each relation of a claim on its own: 'holds', 'fails' or 'within noise' (``check_relations``)."""
    from benchmarks.paper_tables import stats
    words = {True: "holds", False: "fails", stats.NOISE: "within noise", None: "-"}
    return [words[stats.check_relations([rel])[0]] for rel in claim.relations]


def render_resized(records: list[dict], spreads: dict) -> list[str]:
    """``RESIZED_TABLE``'s claim measured at ``RESIZED_SEEDS`` beside the same claim on the
    suite's seeds: which of its relations, and whether the claim, move from within noise to
    resolved once the table is re-run at the size the sizing chose (the rows' spreads c held
    at their values on the suite's seeds, so only the seeds and the means change)."""
    from benchmarks.paper_tables import stats
    table = spec.TABLES[RESIZED_TABLE]
    command = (f"python -m benchmarks.paper_tables --tables {RESIZED_TABLE} --seeds "
               + " ".join(map(str, RESIZED_SEEDS)))
    out = ["", f"## The {RESIZED_TABLE} table re-run at {len(RESIZED_SEEDS)} seeds", "",
           f"`{command}`, 50 episodes per task; then `python -m benchmarks.paper_tables --render` (the tables on the "
           "suite's seeds again: the seeds beyond its three serve this check only) and "
           "`python -m benchmarks.noise --render`.", ""]

    def claim_at(seeds):
        recs, _ = stats.table_records([r for r in records if r["seed"] in seeds], table)
        return (stats.family_claim_of(recs, table, RESIZED_TABLE, spreads) if recs else None,
                sorted({r["seed"] for r in recs}))
    before, seeds_before = claim_at(spec.FIRST_RECIPE_SEEDS)
    after, seeds_after = claim_at(RESIZED_SEEDS)
    if before is None or seeds_after != sorted(RESIZED_SEEDS):
        return out + [f"Not measured yet: the records hold {RESIZED_TABLE} on seeds "
                      f"{', '.join(map(str, seeds_after)) or 'none'}.", ""]
    def bare(claim):  # the claim line without its list dash
        return claim.line().removeprefix("- ")
    out += [f"- seeds {', '.join(map(str, seeds_before))}: {bare(before)}",
            f"- seeds {', '.join(map(str, seeds_after))}: {bare(after)}", "",
            "| relation | seeds " + ", ".join(map(str, seeds_before)) + " | seeds " + ", ".join(map(str, seeds_after)) + " |",
            "|---|---|---|"]
    names = [f"{spec.ROWS[a.row].label} {op} {spec.ROWS[b.row].label}" for a, op, b in after.relations]
    resolved = ("holds", "fails")
    moved_rel = 0
    for name, s0, s1 in zip(names, relation_states(before), relation_states(after)):
        moved_rel += s0 == "within noise" and s1 in resolved
        out.append(f"| {name} | {s0} | {s1} |")
    open_before = verdict_word(before.line()).startswith("within noise")
    moved = open_before and verdict_word(after.line()) in ("reproduces", "does NOT reproduce")
    out += ["", f"Moved from within noise to resolved: {int(moved)} of {int(open_before)} claim within noise, "
            f"{moved_rel} of {sum(s == 'within noise' for s in relation_states(before))} relations within noise, "
            f"at {len(seeds_before)} seeds.", ""]
    return out


def write_doc(path: str = DOC) -> str:
    text = render_doc(read_measurements(), suite_records(), all_suite_records())
    from run_utils import atomic_write
    atomic_write(path, lambda f: f.write(text.encode()))
    return path


def build_parser() -> argparse.ArgumentParser:
    ap = cli_checks.ArgumentParser(
        description="Measure the paper tables' noise in its three parts (binomial: disjoint episode sets; "
                    "seeds: the committed records; numerics: the same seed at other thread counts) on a few "
                    "representative cells, and render docs/noise.md: the noise table and the episodes and "
                    "seeds each claim needs for a band of about +-0.05.")
    ap.add_argument("--render", action="store_true", help="run nothing: render docs/noise.md from the stored measurements")
    ap.add_argument("--threads", type=int, nargs="+", choices=THREADS, default=list(THREADS),
                    help="measure only the trainings at these thread counts (e.g. one per process)")
    return ap


@cli_checks.command
def main(argv=None) -> None:
    args = build_parser().parse_args(argv)
    if not args.render:
        keys = Keys(SUITE_OUT)
        keys.ensure([jobs.training_job(j) for j in CELLS] + list(CELLS))
        for threads in args.threads:
            for job in CELLS:
                measure_cell(job, threads, keys)
    print(write_doc(DOC))


if __name__ == "__main__":
    main()

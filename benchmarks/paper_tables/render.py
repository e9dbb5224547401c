"""Rendering the records: the markdown tables (``tables.md``) and the figures, each from the
records that count for its table's jobs. Nothing here runs a job or changes a record.
"""
from __future__ import annotations

import math
import os

import numpy as np

import toy_env
from run_utils import atomic_write

from .spec import FAMILY_GROUPS, ROWS, TABLES, Table, group_tasks, short
from .stats import (cell, family_claim, lag_sweep_claims, main_claims, per_seed, select, seeds_note, target_claim_list,
                    training_spreads, jobs_records, table_records, pooled, SPREAD_MIN_CELLS)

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


def settings_note(records) -> str:
    """The sizes behind ``records``, read from the records themselves (steps, episodes, threads)."""
    def values(key, unrecorded):
        found = sorted({r.get(key) for r in records}, key=lambda v: (v is None, v))
        return " or ".join(unrecorded if v is None else str(v) for v in found) or "-"

    return (f"{values('train_steps', '?')} steps per policy, {values('n_episodes', '?')} evaluation episodes per "
            f"task, {values('threads', '1 or 2 (not recorded)')} torch thread(s) per job")


def render(records: list[dict], efficiency: list[dict] | None, tables: dict, names, command: str,
           job_seconds: dict) -> str:
    """All tables as one markdown text: ``tables`` (name: Table) in the order of ``names``,
    from ``records`` (those that count for the tables' jobs); ``job_seconds`` are the jobs'
    wall times (job name: seconds)."""
    timed = [v for v in job_seconds.values() if v is not None and math.isfinite(v)]
    spreads = training_spreads(records)
    wall, untimed = sum(timed) / 60, len(job_seconds) - len(timed)
    out = ["# The paper's tables at toy scale", "",
           f"Rendered by `{command}` from the records that count for this code ({seeds_note(records)}; "
           f"{settings_note(records)}); "
           "cells are mean ± sd over seeds of the per-seed values (just the mean where one seed ran). "
           f"Wall time of the {len(timed)} jobs, one after another: {wall:.0f} min (demos, pretraining, "
           f"training, evaluation){f'; {untimed} more finished jobs have no time kept' if untimed else ''}.", "",
           spread_note(spreads), ""]
    for name in names:
        if name not in ("icc", "p_switch", "efficiency"):
            out += table_section(name, tables[name], records, spreads, tables.get("main")) + [""]
    main_recs = table_records(records, tables["main"])[0] if "main" in tables else records
    if "icc" in names:  # both read the main table's jobs, on its complete seeds
        out += render_icc(main_recs) + [""]
    if "p_switch" in names:
        out += render_p_switch(main_recs) + [""]
    if "efficiency" in names:
        out += render_efficiency(efficiency) + [""]
    return "\n".join(out)


def table_section(name: str, table: Table, records, spreads: dict, main: Table | None = None) -> list[str]:
    """One table's section of ``tables.md``: its title, the paper's numbers, a note where it is
    partly run, its cells and its claim lines, from ``records`` (those that count; the targets
    also read the main table's, ``main``: the suite's unless given, e.g. --fast's)."""
    recs, partly = table_records(records, table)
    out = [f"## {table.title}", ""] + ([f"Paper: {table.paper}.", ""] if table.paper else []) + partly
    if name == "lag_sweep":
        return out + render_lag_sweep(recs, table, spreads)
    if name == "replan":
        return out + render_replan(recs, table)
    if name == "targets":
        main = main or TABLES["main"]
        # every finished main-table job, not only its complete seeds: the target lines pair
        # their rows' cells themselves (stats.paired_sides)
        return out + render_targets(recs, table, jobs_records(records, main), main, spreads)
    out += [f"Success ({seeds_note(recs)}):", ""] + render_grid(recs, table)
    if name == "main":
        return out + ["", "Per task:", ""] + render_grid(recs, table, by_task=True) + [""] + \
            main_claims(recs, table, spreads) + [""] + render_cost_rows()
    return out + [""] + [family_claim(recs, table, name, spreads)]


def render_cost_rows() -> list[str]:
    """The rows not trained because of their cost (the paper's out-of-memory rows)."""
    return ["Not trained here: last 8 and last 16 raw frames (the paper's out-of-memory rows: on this machine "
            "they train 2 and 5 times slower per step than last 4); their inference cost is in the efficiency "
            "table."]


def spread_note(spreads: dict) -> str:
    """How the claims weigh a gap: the two parts of its noise band, and each row's seed spread."""
    if spreads.get(None) is None:
        seeds = "no seed spread yet (one seed): bands are binomial only"
    else:
        rows = ", ".join(f"{ROWS[row].label} {c:.3f}" for row, c in sorted(spreads.items(), key=lambda kv: str(kv[0]))
                         if row is not None)
        seeds = (f"seeds: a new seed moves a cell of success p by sd sqrt(c p (1 - p)), c of each row from its own "
                 f"cells run on two or more seeds ({rows}; pooled {spreads[None]:.3f}, for a row with fewer than "
                 f"{SPREAD_MIN_CELLS} such cells)")
    return ("Each claim weighs a gap against its noise band, two standard errors in two parts: binomial (the "
            f"episodes; more of them shrink it) and {seeds} (only more seeds shrink it). What each part is, "
            "measured, and the sizes it implies: [docs/noise.md](../../docs/noise.md).")


def render_lag_grid(recs, table: Table) -> list[str]:
    """Success per row (lines) and cue lag (columns) on a table of one group, from ``recs``
    already selected to its group and r (the callers' claims read the same selection)."""
    tasks = group_tasks(table.groups[0])
    lines = [f"Success on {', '.join(short(t) for t in tasks)} ({seeds_note(recs)}):", "",
             "| row | " + " | ".join(f"lag {lag}" for lag in table.cue_lags) + " |",
             "|" + " --- |" * (len(table.cue_lags) + 1)]
    for row in table.rows:
        cells = [cell(per_seed(select(recs, row=row, cue_lag=lag), "success_rate", tasks)) for lag in table.cue_lags]
        lines.append(f"| {ROWS[row].label} | " + " | ".join(cells) + " |")
    return lines


def render_lag_sweep(recs, table: Table, spreads: dict | None = None) -> list[str]:
    recs = select(recs, group=table.groups[0], replan=table.replans[0])
    return render_lag_grid(recs, table) + [""] + lag_sweep_claims(recs, table, spreads) + ["", "Figure: `lag_sweep.png`."]


def render_targets(recs, table: Table, main_recs, main: Table, spreads: dict | None = None) -> list[str]:
    """The targets: IntentVLA-mini and the oracle at each lag of ``table`` (the lag sweep's
    task), then the target lines (``stats.target_claim_list``), which read the records
    ``main_recs`` of the main table ``main`` too."""
    recs = select(recs, group=table.groups[0], replan=table.replans[0])
    claims = target_claim_list(main_recs, main, recs, table, spreads)
    return render_lag_grid(recs, table) + ["", f"The first three lines read the main table's {seeds_note(main_recs)}, "
                                              f"the last this table's {seeds_note(recs)}:"] + [c.line() for c in claims]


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
            roll = pooled(parts, "p_switch_rollout", "n_pairs")
            model = pooled(parts, "p_switch_model", "n_model")
            n = sum(p["n_pairs"] for p in parts)
            cells.append(f"{roll:.2f} / {model:.2f} (n = {n})" if n else "-")
        sw = pooled([r["icc_l2_by_switch"]["switch"] for r in sel if "icc_l2_by_switch" in r], "icc_l2_mean", "n")
        no = pooled([r["icc_l2_by_switch"]["no_switch"] for r in sel if "icc_l2_by_switch" in r], "icc_l2_mean", "n")
        lines.append(f"| {ROWS[row].label} | " + " | ".join(cells) + f" | {sw:.3f} / {no:.3f} |")
    return lines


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


def write_outputs(records, efficiency, tables: dict, names, command: str, job_seconds: dict, out: str,
                  figures: bool = True) -> list[str]:
    """``<out>/tables.md`` and (with ``figures``) the figures, from ``records``; returns the files written."""
    path = os.path.join(out, "tables.md")
    text = render(records, efficiency, tables, names, command, job_seconds) + "\n"
    atomic_write(path, lambda f: f.write(text.encode()))
    return [path] + (plot_figures(records, out, tables) if figures else [])

"""Render the default job's and the seed table's markdown from their records.

    .venv/bin/python benchmarks/render_results.py           # rewrite docs/results_tables.md and README blocks
    .venv/bin/python benchmarks/render_results.py --check   # exit 1 if either differs from the records

The numbers live in ``results/default_job/records.json`` (the evaluation records of
``python train_toy.py``, seed 0, and of its two history ablations) and
``results/seed_table/records.json`` (seeds 5-9), with the development runs behind the recipe
in ``results/development/records.json`` (transcribed), and the development runs of the
history reader in ``results/history_reader/records.json``. This script is their only writer
into markdown: ``docs/results_tables.md`` entirely, and the blocks between
``<!-- rendered: NAME -->`` and ``<!-- end rendered: NAME -->`` of the README (the default
table and the headline) and of docs/history_reader.md. ``tests/test_results_tables.py``
checks that each is what this script makes."""
import argparse
import json
import os
import statistics
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_JOB = os.path.join(ROOT, "results", "default_job", "records.json")
SEED_TABLE = os.path.join(ROOT, "results", "seed_table", "records.json")
DEVELOPMENT = os.path.join(ROOT, "results", "development", "records.json")
HISTORY_READER = os.path.join(ROOT, "results", "history_reader", "records.json")
HISTORY_READER_MD = os.path.join(ROOT, "docs", "history_reader.md")
TABLES_MD = os.path.join(ROOT, "docs", "results_tables.md")
README = os.path.join(ROOT, "README.md")

TASKS = ("MoveBlockOutAndBack", "MoveBlockToOtherGrid")
LABELS = {("frame", "none"): "frame", ("intent", "none"): "intent",
          ("intent", "shuffle"): "intent, history shuffled", ("intent", "blank"): "intent, history blanked"}
NAMES = {"frame": "frame-only", "intent": "IntentVLA-mini", "oracle": "the oracle"}


def load(path: str) -> dict:
    with open(path) as f:
        return json.load(f)


def short(task: str) -> str:
    """'IntentVLAMini/MoveBlockOutAndBack-v0' -> 'MoveBlockOutAndBack'."""
    return task.split("/")[-1].removesuffix("-v0")


def default_rows(job: dict) -> dict:
    """(label, task) -> record of the default job: the two policies without ablation and the
    intent policy with its history shuffled or blanked (an ablation run's frame rows, identical
    re-measurements, are left out)."""
    rows = {}
    for r in job["records"]:
        label = LABELS.get((r["policy"], r.get("history_ablation") or "none"))
        if label is not None:
            rows[(label, short(r["task"]))] = r
    return rows


def _f(x, fmt=".2f") -> str:
    return "-" if x is None else format(x, fmt)


def default_table(job: dict) -> list[str]:
    rows = default_rows(job)
    lines = ["| task | policy | success (95% CI) | ICC-L2 mean / p90 | P_switch rollout | P_switch model | 1 - 1/M | pairs |",
             "|---|---|---|---|---|---|---|---|"]
    for task in TASKS:
        for label in LABELS.values():
            r = rows[(label, task)]
            lo, hi = r["success_ci"]
            lines.append(f"| {task} | {label} | {r['success_rate']:.2f} ({lo:.2f}-{hi:.2f}) | "
                         f"{_f(r['icc_l2_mean'])} / {_f(r['icc_l2_p90'])} | {_f(r['p_switch_rollout'])} | "
                         f"{_f(r['p_switch_model'])} | {_f(r['p_switch_theory'])} | {r['n_icc_pairs']} |")
    return lines


def seed_values(table: dict, policy: str, task: str, metric: str) -> list[float]:
    """One value per seed, in the order of ``table['seeds']``."""
    by_seed = {r["seed"]: r[metric] for r in table["records"] if r["policy"] == policy and short(r["task"]) == task}
    return [by_seed[s] for s in table["seeds"]]


def seed_table(table: dict) -> list[str]:
    seeds = " / ".join(str(s) for s in table["seeds"])
    lines = [f"| task | policy | success, seeds {seeds} (median, range) | P_switch model, seeds {seeds} | 1 - 1/M |",
             "|---|---|---|---|---|"]
    for task in TASKS:
        for policy in ("frame", "intent", "oracle"):
            s = seed_values(table, policy, task, "success_rate")
            p = seed_values(table, policy, task, "p_switch_model")
            theory = seed_values(table, policy, task, "p_switch_theory")[0]
            lines.append(f"| {task} | {policy} | {' / '.join(f'{v:.2f}' for v in s)} "
                         f"({statistics.median(s):.2f}, {min(s):.2f}-{max(s):.2f}) | "
                         f"{' / '.join(f'{v:.2f}' for v in p)} | {theory:.2f} |")
    return lines


def held_out_table(table: dict) -> list[str]:
    seeds = table["seeds"]
    lines = [f"| policy | held-out flow loss at the end, seeds {' / '.join(map(str, seeds))} |", "|---|---|"]
    for policy in ("intent", "oracle", "frame"):
        by_seed = {r["seed"]: r["held_out_loss"] for r in table["held_out_loss"] if r["policy"] == policy}
        if by_seed:
            lines.append(f"| {policy} | {' / '.join(f'{by_seed[s]:.3f}' for s in seeds)} |")
    if "held_out_loss_frame_range" in table:  # a transcribed table kept frame-only's as a range only
        frame = table["held_out_loss_frame_range"]
        lines.append(f"| frame | {frame['low']:.2f}-{frame['high']:.2f} (range over the seeds) |")
    return lines


def headline(table: dict) -> list[str]:
    """Three sentences over the report seeds, every number computed from the seed table."""
    seeds = table["seeds"]

    def pooled(policy, metric):
        return [v for task in TASKS for v in seed_values(table, policy, task, metric)]

    def medians(policy):
        return " and ".join(f"{statistics.median(seed_values(table, policy, t, 'success_rate')):.2f}" for t in TASKS)

    fs, fp = pooled("frame", "success_rate"), pooled("frame", "p_switch_model")
    i_s, ip = pooled("intent", "success_rate"), pooled("intent", "p_switch_model")
    os_ = pooled("oracle", "success_rate")
    theory = seed_values(table, "frame", TASKS[0], "p_switch_theory")[0]
    return [
        f"Over the {len(seeds)} report seeds ({seeds[0]}-{seeds[-1]}, none used to develop the recipe), frame-only "
        f"switches intent between consecutive chunks at model P_switch {min(fp):.2f}-{max(fp):.2f}, near the "
        f"1 - 1/M = {theory:.2f} that aliasing predicts, and succeeds on {min(fs):.2f}-{max(fs):.2f} of the episodes.",
        f"IntentVLA-mini stays committed on every seed (P_switch at most {max(ip):.2f}) and succeeds on "
        f"{min(i_s):.2f}-{max(i_s):.2f} (median {medians('intent')} on {TASKS[0]} and {TASKS[1]}).",
        f"The oracle, given the true intent, succeeds on {min(os_):.2f}-{max(os_):.2f} (median {medians('oracle')}): "
        f"what IntentVLA-mini still misses is mostly the set-down, perception and control, not the intent.",
    ]


def cell(value) -> str:
    """A transcribed value as it was printed: floats with at least two decimals."""
    if isinstance(value, float):
        return f"{value:.2f}" if len(repr(value).split(".")[-1]) < 2 else repr(value)
    return str(value)


def development_tables(dev: dict) -> list[str]:
    lines = []
    for t in dev["tables"]:
        lines += [f"### {t['title']}", "", f"`{t['command']}`. {t['note']} Source: {t['source'].split(', made by')[0]}.", "",
                  "| " + " | ".join(t["columns"]) + " |", "|" + "---|" * len(t["columns"])]
        lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in t["rows"]]
        lines.append("")
    return lines


def provenance(records: dict) -> str:
    """' Source: ...' of transcribed records, ' Collected by `...`.' of collected ones."""
    if "source" in records:
        return f" Source: {records['source'].split(', made by')[0]}."
    return f" Collected by `{records['collected_by']}`." if "collected_by" in records else ""


def tables_md(job: dict, table: dict, dev: dict) -> str:
    cmd = job["command"]
    parts = [
        "# Results tables (generated)",
        "",
        "Written by `python benchmarks/render_results.py` from `results/default_job/records.json` and "
        "`results/seed_table/records.json` (and the development runs from "
        "`results/development/records.json`); do not edit by hand. [docs/results.md](results.md) explains them.",
        "",
        "## The default run",
        "",
        f"`{cmd}` (seed {job['seed']}); the ablation rows: "
        + ", ".join(f"`{c}`" for c in job["ablation_commands"])
        + ". ICC-L2 and P_switch inside the ambiguity windows; pairs = consecutive in-window decisions "
          f"in the {default_rows(job)[('frame', TASKS[0])]['n_episodes']} episodes per task."
        + provenance(job),
        "",
        *default_table(job),
        "",
        "## Over the report seeds",
        "",
        f"`{table['command']}`." + provenance(table),
        "",
        *seed_table(table),
        "",
        *held_out_table(table),
        "",
        "## Development runs",
        "",
        "Seeds 0, 1 and 3 (never the report seeds); [docs/results.md](results.md) says what each table decided.",
        "",
        *development_tables(dev),
    ]
    return "\n".join(parts)


def history_reader_table(dev: dict) -> list[str]:
    """The development runs of the history reader, a table per group of tasks: success per row
    and step budget in each column (a task at a cue lag), each seed's value and their mean."""
    seeds, lines = dev["seeds"], []
    for group in dict.fromkeys(r["group"] for r in dev["records"]):
        recs = [r for r in dev["records"] if r["group"] == group]
        cells_of = sorted({(r["cue_lag"], r["task"]) for r in recs})
        columns = [(f"{short(task)}, L = {lag}", (lag, task)) for lag, task in cells_of]
        lines += ["| row | steps | " + " | ".join(f"{name}: seeds {', '.join(map(str, seeds))} (mean)"
                                               for name, _ in columns) + " |", "|---|---|" + "---|" * len(columns)]
        for row, label in dev["rows"].items():
            for steps in sorted({r["steps"] for r in recs if r["row"] == row}):
                cells = []
                for _, (lag, task) in columns:
                    by_seed = {r["seed"]: r["success_rate"] for r in recs
                               if (r["row"], r["steps"], r["cue_lag"], r["task"]) == (row, steps, lag, task)}
                    shown = ", ".join(f"{by_seed[s]:.2f}" if s in by_seed else "-" for s in seeds)
                    cells.append(shown + (f" ({statistics.mean(by_seed.values()):.2f})" if len(by_seed) > 1 else ""))
                lines.append(f"| {label} | {steps:,} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines[:-1]


BLOCKS = {"default_table": lambda job, table: default_table(job),
          "headline": lambda job, table: headline(table)}


def render_readme(text: str, job: dict, table: dict, blocks: dict | None = None) -> str:
    """The README (or another page, with its ``blocks``) with every rendered block replaced by
    what the records give."""
    for name, make in (BLOCKS if blocks is None else blocks).items():
        begin, end = f"<!-- rendered: {name} -->", f"<!-- end rendered: {name} -->"
        if begin not in text:
            continue
        head, rest = text.split(begin, 1)
        _, tail = rest.split(end, 1)
        text = head + begin + "\n" + "\n".join(make(job, table)) + "\n" + end + tail
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only compare; exit 1 if a file differs")
    args = ap.parse_args(argv)
    job, table = load(DEFAULT_JOB), load(SEED_TABLE)
    reader = {"history_reader": lambda job, table: history_reader_table(load(HISTORY_READER))}
    want = {TABLES_MD: tables_md(job, table, load(DEVELOPMENT)), README: render_readme(open(README).read(), job, table),
            HISTORY_READER_MD: render_readme(open(HISTORY_READER_MD).read(), job, table, reader)}
    stale = [p for p, text in want.items() if not os.path.exists(p) or open(p).read() != text]
    if args.check:
        for p in stale:
            print(f"out of date: {os.path.relpath(p, ROOT)}")
        return 1 if stale else 0
    for p in stale:
        with open(p, "w") as f:
            f.write(want[p])
        print(f"wrote {os.path.relpath(p, ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

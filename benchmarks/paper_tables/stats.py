"""Statistics of the suite's records and the claim lines: cells (mean +- sd over seeds), the
records a table shows, the noise band of a gap, and the verdict of each claim of the paper.

Pure functions of the records: nothing here runs a job or writes a file (``jobs.py``,
``render.py``).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

import toy_env

from .spec import ROWS, Table, group_tasks, reach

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


def pooled(parts: list[dict], key: str, weight: str) -> float:
    """The mean of ``key`` over parts, weighted by their counts ``weight`` (NaN if none)."""
    kept = [p for p in parts if p[weight] and p[key] is not None and math.isfinite(p[key])]  # JSON: NaN -> null
    num, den = sum(p[key] * p[weight] for p in kept), sum(p[weight] for p in kept)
    return num / den if den else float("nan")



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

from .spec import ROWS, Table, group_tasks, reach, short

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


def jobs_records(records, table: Table) -> list[dict]:
    """The records of a table's jobs (its rows, groups, cue lags and replan intervals), on
    every seed that ran any of them."""
    return [r for r in records if r["row"] in table.rows and r["group"] in table.groups
            and r["cue_lag"] in table.cue_lags and r["replan"] in table.replans]


def table_records(records, table: Table) -> tuple[list[dict], list[str]]:
    """The records a table shows: its jobs' (``jobs_records``) on its complete seeds. Where
    some rows have no finished job at all (e.g. left out with --rows), the others on the seeds
    complete over them, with a line naming the missing rows; where no seed is complete even
    so, every finished job of the table, with a line saying so."""
    recs = jobs_records(records, table)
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


@dataclasses.dataclass(frozen=True)
class Side:
    """One side of a claim: a row's mean success over some cells (tasks, or tasks at cue lags),
    each cell run on ``seeds`` seeds with ``episodes`` evaluation episodes per seed, and the
    row's seed spread c (``training_spreads``; None: not known)."""

    cell_means: tuple  # per cell, its success averaged over the seeds
    seeds: int
    episodes: float
    spread: float | None = None
    row: str = ""  # the row it stands for (ROWS), where one

    @property
    def mean(self) -> float:
        return float(np.mean(self.cell_means)) if self.cell_means else float("nan")


SPREAD_MIN_CELLS = 8  # a row's own seed spread needs this many cells run on two or more seeds


def spread_terms(records) -> tuple[float, float, int]:
    """The sums behind ``training_spread``: (sum(s^2 - b), sum(m (1 - m) + s^2 / S), cells)."""
    cells: dict = {}
    for r in records:
        cells.setdefault((r["row"], r["task"], r["cue_lag"], r["replan"]), []).append((r["success_rate"], r["n_episodes"]))
    num = den = 0.0
    used = 0
    for runs in cells.values():
        if len(runs) < 2:
            continue
        p = np.array([x for x, _ in runs])
        n = np.array([max(k, 2) for _, k in runs])
        s2, m = float(p.var(ddof=1)), float(p.mean())
        num += s2 - float(np.mean(p * (1 - p) / (n - 1)))
        den += m * (1 - m) + s2 / len(p)
        used += 1
    return num, den, used


def training_spread(records) -> float | None:
    """c, the seed-to-seed variance of one cell's success beyond its binomial part, in units of
    p (1 - p): a new seed moves a cell of success p by sd sqrt(c p (1 - p)), as if the trained
    policy were drawn with 1 / c episodes' worth of binomial noise. Pooled over every cell of
    ``records`` run on two or more seeds (a cell: row, task, cue lag, r):

        c = sum(s^2 - b) / sum(m (1 - m) + s^2 / S)

    with s^2 the cell's variance over its S seeds, b = mean p_i (1 - p_i) / (n_i - 1) the
    unbiased binomial part of it, and m (1 - m) + s^2 / S the unbiased p (1 - p) of the cell's
    mean m. None where no cell has two seeds."""
    num, den, _ = spread_terms(records)
    return max(0.0, num / den) if den > 0 else None


def training_spreads(records) -> dict:
    """Each row's seed spread c (``training_spread`` of its own records) where it has at least
    SPREAD_MIN_CELLS cells on two or more seeds, else the spread pooled over every row (rows
    differ: measured, from near 0 for the oracle to about 0.12 for the raw-frame rows); the
    pooled value also under the key None."""
    pooled = training_spread(records)
    out = {None: pooled}
    for row in {r["row"] for r in records}:
        mine = [r for r in records if r["row"] == row]
        num, den, cells = spread_terms(mine)
        out[row] = max(0.0, num / den) if cells >= SPREAD_MIN_CELLS and den > 0 else pooled
    return out


def band_parts(*sides: Side) -> tuple[float, float, float]:
    """The noise band of a difference of success rates, in its two parts, each as two standard
    errors: (binomial, seeds, total), total^2 = binomial^2 + seeds^2. For a side of mean success
    over T cells, S seeds and E episodes per cell and seed, with q = p (1 - p) of each cell,

        binomial variance = sum(q) / (T^2 S E)         (more episodes shrink it)
        seed variance     = c sum(q) / (T^2 S)         (only more seeds do; c: the side's spread)

    and the sides' variances add (their trainings are separate). A side whose spread is None
    (one seed everywhere) adds its binomial part only."""
    binomial = seeds = 0.0
    for side in sides:
        q = [p * (1 - p) for p in side.cell_means if math.isfinite(p)]
        if not q:
            continue
        scale = sum(q) / (len(q) ** 2 * max(side.seeds, 1))
        binomial += scale / max(side.episodes, 1)
        seeds += (side.spread or 0.0) * scale
    return 2 * math.sqrt(binomial), 2 * math.sqrt(seeds), 2 * math.sqrt(binomial + seeds)


def noise(*sides: Side) -> float:
    """The 'within noise' band of a difference of success rates (``band_parts``' total)."""
    return band_parts(*sides)[2]


def claim_side(recs, row: str, tasks, spreads: dict | None = None, **match) -> Side:
    """A side of a claim (``noise``): the row's success on each of ``tasks`` it ran, averaged
    over its seeds, the number of seeds, the mean episodes per task and seed, and the row's
    spread from ``spreads`` (``training_spreads``; None: none known)."""
    sel = [r for r in select(recs, row=row, **match) if r["task"] in tasks]
    return _side(sel, lambda r: r["task"], row, spreads)


def _side(sel, key, row: str, spreads: dict | None) -> Side:
    """The Side of records ``sel``, one cell per ``key(record)``, with ``row``'s spread in
    ``spreads`` (the pooled one where the row has none of its own)."""
    spread = (spreads or {}).get(row, (spreads or {}).get(None))
    cells: dict = {}
    for r in sel:
        cells.setdefault(key(r), []).append(r["success_rate"])
    seeds = len({r["seed"] for r in sel})
    episodes = float(np.mean([r["n_episodes"] for r in sel])) if sel else 0.0
    return Side(tuple(float(np.mean(v)) for v in cells.values()), seeds, episodes, spread, row)


def band_note(parts: tuple[float, float, float]) -> str:
    binomial, seeds, total = parts
    return f"±{total:.2f} (binomial ±{binomial:.2f}, seeds ±{seeds:.2f})" if seeds else f"±{total:.2f} (binomial)"


def check_relations(relations) -> tuple:
    """The verdict of a claim made of relations (a, op, b), each side a ``Side``: '>' holds
    when a exceeds b by more than the noise band (``band_parts``), fails when b exceeds a by more, and is within noise otherwise; '>=' fails
    only when b exceeds a by more than the band; '~' fails when the gap is outside the band
    and holds inside it only if the band is narrow (at most TIE_BAND: a wide band would let any
    two rows "tie"), else is within noise; ('within', d), a target "a at most d below b", holds
    when b - a <= d, fails when b - a exceeds d by more than the band, and is within noise
    between (so it holds on the point estimate even where the band is wider than d: its
    line prints the band). Returns (verdict, a note of each relation's band and its parts)."""
    states, notes = [], []
    for side_a, op, side_b in relations:
        a, b = side_a.mean, side_b.mean
        if not (math.isfinite(a) and math.isfinite(b)):
            return None, ""
        parts = band_parts(side_a, side_b)
        band = parts[2]
        notes.append(band_note(parts))
        gap = a - b
        if isinstance(op, tuple) and op[0] == "within":
            short_of = -gap - op[1]  # how far a falls below b - d (1e-9: b - a == d in floats holds)
            states.append(True if short_of <= 1e-9 else (False if short_of > band else NOISE))
        elif op == "~":
            states.append(False if abs(gap) > band else (True if band <= TIE_BAND else NOISE))
        elif op == ">=":
            states.append(False if gap < -band else True)
        else:
            states.append(True if gap > band else (False if gap < -band else NOISE))
    note = "noise band" + ("s" if len(notes) > 1 else "") + " " + ", ".join(notes)
    if False in states:
        return False, note
    return (NOISE if NOISE in states else True), note


@dataclasses.dataclass(frozen=True)
class Claim:
    """A claim of the paper on a table: its words, its relations (a, op, b) between ``Side`` s
    (``check_relations``), and the numbers its line shows."""

    words: str
    relations: tuple
    numbers: str
    sep: str = ", "  # between the numbers and the bands in the line

    def line(self) -> str:
        ok, bands = check_relations(self.relations)
        return verdict(ok, self.words, self.numbers + (f"{self.sep}{bands}" if ok is not None else ""))


def main_claim_list(records, table: Table, spreads: dict | None = None) -> list[Claim]:
    """The paper's claims on the main table (``main_claims``). Each relation compares its rows on
    the (seed, task) cells that all of them ran (``paired_sides``), as the targets do."""
    spreads = training_spreads(records) if spreads is None else spreads
    recs = [r for r in select(records, cue_lag=table.cue_lags[0], replan=table.replans[0]) if r["group"] in table.groups]
    lagged = [t for t, s in toy_env.TASKS.items() if s.benchmark_cue_lag > 4]
    transient = [t for t, s in toy_env.TASKS.items() if s.family == "multi_goal"]
    every = list(toy_env.TASKS)

    f, l4 = paired_sides(recs, ("frame", "raw_last4"), lagged, spreads)
    u, l4u = paired_sides(recs, ("raw_uniform", "raw_last4"), lagged, spreads)
    i, ut = paired_sides(recs, ("intent", "raw_uniform"), transient, spreads)
    means = {row: claim_side(recs, row, every, spreads) for row in table.rows if row != "oracle"}
    best = max(means, key=lambda k: means[k].mean if math.isfinite(means[k].mean) else -1)
    o, b = paired_sides(recs, ("oracle", best), every, spreads)
    fr, mem, i_all = paired_sides(recs, ("frame", "memory", "intent"), every, spreads)
    return [
        Claim("frame-only and last-4 within noise where the cue lag exceeds 4", ((f, "~", l4),),
              f"{f.mean:.2f} vs {l4.mean:.2f}"),
        Claim("4-of-16 above last-4 on the lagged tasks", ((u, ">", l4u),), f"{u.mean:.2f} vs {l4u.mean:.2f}"),
        Claim("IntentVLA-mini above 4-of-16 on the transient-cue tasks", ((i, ">", ut),), f"{i.mean:.2f} vs {ut.mean:.2f}"),
        Claim("oracle at or above every other row", ((o, ">=", b),),
              f"oracle {o.mean:.2f}, best other {ROWS[best].label} {b.mean:.2f}"),
        Claim("frame-only < MemoryVLA-style bank < IntentVLA-mini", ((mem, ">", fr), (i_all, ">", mem)),
              f"{fr.mean:.2f} < {mem.mean:.2f} < {i_all.mean:.2f}"),
    ]


def main_claims(records, table: Table, spreads: dict | None = None) -> list[str]:
    """The paper's claims on the main table, each checked on the records there are, against
    the noise behind each mean (``check_relations``; ``spreads``: each row's seed spread, by
    default ``training_spreads`` of these records)."""
    return [c.line() for c in main_claim_list(records, table, spreads)]


def paired_sides(recs, rows, tasks, spreads: dict | None = None) -> list[Side]:
    """One ``claim_side`` per row of ``rows``, each over only the (seed, task) cells of ``tasks``
    that every one of the rows ran."""
    cells = set.intersection(*[{(r["seed"], r["task"]) for r in select(recs, row=row) if r["task"] in tasks}
                               for row in rows])
    kept = [r for r in recs if (r["seed"], r["task"]) in cells]
    return [claim_side(kept, row, tasks, spreads) for row in rows]


TARGET_GAP = 0.08  # the main table: IntentVLA-mini at most this far below the oracle on a family's mean
LAG_TARGET_GAP = 0.10  # the lag sweep's task: at most this far below the oracle at a lag inside K = 16


def target_claim_list(main_recs, main_table: Table, recs, table: Table, spreads: dict | None = None) -> list[Claim]:
    """The project's targets for IntentVLA-mini where its window covers the cue (every main-table
    lag lies inside K = 16), weighed like the paper's claims: on the main table within TARGET_GAP
    of the oracle on each family's mean ('within'), above 4-of-16 on every family, and above
    both memory banks on the mean (a gap inside the band reads "within noise"); on ``table``'s
    task, within LAG_TARGET_GAP of the oracle at each of its lags. Each relation compares its
    rows on the (seed, task) cells that all of them ran (``paired_sides``), so that a partly run
    table never sets one row's mean against another's over other tasks or seeds."""
    spreads = training_spreads(main_recs + recs) if spreads is None else spreads
    main_recs = [r for r in select(main_recs, cue_lag=main_table.cue_lags[0], replan=main_table.replans[0])
                 if r["group"] in main_table.groups]
    families = {g: group_tasks(g) for g in main_table.groups}
    against_oracle = {g: paired_sides(main_recs, ("intent", "oracle"), tasks, spreads) for g, tasks in families.items()}
    against_uniform = {g: paired_sides(main_recs, ("intent", "raw_uniform"), tasks, spreads) for g, tasks in families.items()}
    i_q, q_bank = paired_sides(main_recs, ("intent", "memory"), list(toy_env.TASKS), spreads)
    i_g, g_bank = paired_sides(main_recs, ("intent", "memory_gphi"), list(toy_env.TASKS), spreads)
    tasks = group_tasks(table.groups[0])
    at = {lag: paired_sides(select(recs, cue_lag=lag), ("intent", "oracle"), tasks, spreads) for lag in table.cue_lags}

    def per_family(sides):
        return ", ".join(f"{g} {a.mean:.2f} vs {b.mean:.2f}" for g, (a, b) in sides.items())

    lags = " and ".join(f"L = {lag}" for lag in table.cue_lags)
    return [
        Claim(f"IntentVLA-mini within {TARGET_GAP:.2f} of the oracle on each family's mean",
              tuple((a, ("within", TARGET_GAP), b) for a, b in against_oracle.values()), per_family(against_oracle), "; "),
        Claim("IntentVLA-mini above 4-of-16 on every family", tuple((a, ">", b) for a, b in against_uniform.values()),
              per_family(against_uniform), "; "),
        Claim("IntentVLA-mini above both memory banks on the mean", ((i_q, ">", q_bank), (i_g, ">", g_bank)),
              f"{i_q.mean:.2f} vs {q_bank.mean:.2f} (q_psi bank), {i_g.mean:.2f} vs {g_bank.mean:.2f} (g_phi bank)", "; "),
        Claim(f"K = 16 within {LAG_TARGET_GAP:.2f} of the oracle on {', '.join(map(short, tasks))} at {lags}",
              tuple((a, ("within", LAG_TARGET_GAP), b) for a, b in at.values()),
              ", ".join(f"L = {lag}: {a.mean:.2f} vs {b.mean:.2f}" for lag, (a, b) in at.items()), "; "),
    ]


def family_claim_of(recs, table: Table, name: str, spreads: dict | None = None) -> Claim:
    """The paper's claim on an ablation table (``family_claim``)."""
    spreads = training_spreads(recs) if spreads is None else spreads
    rows, lag = list(table.rows), table.cue_lags[0]
    # compared on the tasks every row has run, so that a partly run row is not set against another mean
    common = set.intersection(*[{r["task"] for r in select(recs, row=row, cue_lag=lag)} for row in rows])
    m = {row: claim_side(recs, row, sorted(common), spreads, cue_lag=lag) for row in rows}
    claims = {"window": ("K = 16 best on average", lambda: [(m["intent"], ">", m["intent_k8"]),
                                                            (m["intent"], ">", m["intent_k24"])]),
              "window_reach": ("K = 24 above K = 16 and K = 8 where only 24 frames reach the cue",
                               lambda: [(m["intent_k24"], ">", m["intent"]), (m["intent_k24"], ">", m["intent_k8"])]),
              "encoder": ("vggt_mini above the cnn encoder", lambda: [(m["intent"], ">", m["intent_cnn"])]),
              "components": ("frame-only ~ current-frame-only < fusion only < full",
                             lambda: [(m["frame"], "~", m["intent_current"]), (m["intent_no_token"], ">", m["intent_current"]),
                                      (m["intent"], ">", m["intent_no_token"])]),
              "lag1": ("every history row and the oracle above frame-only (one past frame suffices)",
                       lambda: [(m[r], ">", m["frame"]) for r in rows if r != "frame"])}
    words, relations = claims[name]
    text = ", ".join(f"{ROWS[r].label} {m[r].mean:.2f}" for r in rows) + f"; mean over the {len(common)} tasks all rows ran"
    return Claim(words, tuple(relations()), text, sep="; ")


def family_claim(recs, table: Table, name: str, spreads: dict | None = None) -> str:
    """The paper's claim on an ablation table, against the noise (``check_relations``;
    ``spreads`` as in ``main_claims``)."""
    return family_claim_of(recs, table, name, spreads).line()


def resized(claim: Claim, seeds: int, episodes: float) -> Claim:
    """``claim`` with every side's band as at ``seeds`` seeds and ``episodes`` episodes per
    cell and seed, the means unchanged: what the same gaps would be weighed against at those
    sizes (a projection; a re-run also moves the means)."""
    def side(x: Side) -> Side:
        return dataclasses.replace(x, seeds=seeds, episodes=episodes)
    return dataclasses.replace(claim, relations=tuple((side(a), op, side(b)) for a, op, b in claim.relations))


def seeds_for_band(claim: Claim, episodes: float, band: float) -> int | None:
    """The fewest seeds at which every relation of ``claim`` has a noise band of at most
    ``band`` with ``episodes`` episodes per cell and seed (a band shrinks as 1 / sqrt(seeds));
    None where a side has no cells."""
    need = 1
    for a, _, b in resized(claim, 1, episodes).relations:
        if not (a.cell_means and b.cell_means):
            return None
        need = max(need, math.ceil((noise(a, b) / band) ** 2))
    return need


def pooled_side(recs, row: str, lags, spreads: dict | None = None) -> Side:
    """A ``noise`` side of a row over several cue lags: one cell per (task, lag)."""
    return _side([r for r in recs if r["row"] == row and r["cue_lag"] in lags], lambda r: (r["task"], r["cue_lag"]),
                 row, spreads)


def lag_sweep_claims(recs, table: Table, spreads: dict | None = None) -> list[str]:
    """The window-coverage law on the lag sweep, a line per history row and one over them all:
    the row is above frame-only at the lags its window covers (L <= reach) and level with it
    at the lags past its reach, each side pooled over those lags (``check_relations``;
    ``spreads`` as in ``main_claims``)."""
    spreads = training_spreads(recs) if spreads is None else spreads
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
                a, b = pooled_side(recs, row, part, spreads), pooled_side(recs, "frame", part, spreads)
                relations.append((a, op, b))
                numbers.append(f"{a.mean:.2f} vs {b.mean:.2f} at {words}{frames_back}")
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



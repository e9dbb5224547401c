"""The noise benchmark: its arithmetic on fixed measurements, and docs/noise.md is what it renders
from the committed measurements and records (no number in it is typed by hand)."""
import math
import os

import pytest

from benchmarks import noise
from benchmarks.paper_tables import spec

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
JOB = noise.CELLS[0]
TASK = spec.group_tasks(JOB.group)[0]


def measurement(threads, k, successes, episodes=50):
    return {"key": f"{threads}-{k}", "cell": JOB.name(), "row": JOB.row, "group": JOB.group, "seed": JOB.seed,
            "threads": threads, "task": TASK, "set": k, "episodes": episodes, "successes": successes}


def suite_record(seed, success):
    return {"row": JOB.row, "task": TASK, "seed": seed, "success_rate": success, "group": JOB.group,
            "cue_lag": JOB.cue_lag, "replan": JOB.replan, "n_episodes": 50}


def test_cell_rows_put_the_three_parts_side_by_side():
    ms = [measurement(1, k, s) for k, s in enumerate((20, 30, 25, 25))] + [measurement(2, k, 40) for k in range(4)]
    recs = [suite_record(10, 0.4), suite_record(11, 0.6), suite_record(12, 0.5)]
    (row,) = noise.cell_rows(ms, recs, {JOB.row: 0.06, None: 0.05})
    assert row["p"] == pytest.approx(0.5) and row["p_two_threads"] == pytest.approx(0.8)
    assert row["set_sd"] == pytest.approx(math.sqrt(2 * 0.1 ** 2 / 3))  # rates 0.4 0.6 0.5 0.5
    assert row["binomial_sd"] == pytest.approx(math.sqrt(0.25 / 50))
    assert row["seed_sd"] == pytest.approx(0.1) and row["seeds"] == [10, 11, 12]
    assert row["seed_part_sd"] == pytest.approx(math.sqrt(0.06 * 0.25))
    assert row["record"] == 0.4 and row["set0"] == pytest.approx(0.4)  # set 0 is the suite's own evaluation


def test_numerics_spread_is_what_a_thread_change_adds_beyond_the_binomial():
    # p = 0.5 at both thread counts: d = 0, the spread is minus the binomial part (nothing beyond it)
    same = [{"p": 0.5, "p_two_threads": 0.5, "episodes_each": 200}]
    assert noise.numerics_spread(same) == pytest.approx(-1 / 200)
    apart = [{"p": 0.3, "p_two_threads": 0.7, "episodes_each": 200}]  # d = 0.4, q = 0.25
    assert noise.numerics_spread(apart) == pytest.approx((0.16 / 2 - 0.25 / 200) / 0.25)
    assert noise.numerics_spread([{"p": 0.3, "p_two_threads": float("nan"), "episodes_each": 200}]) is None


def test_docs_noise_is_rendered_from_the_committed_measurements_and_records():
    with open(os.path.join(ROOT, "docs", "noise.md")) as f:
        committed = f.read()
    assert committed == noise.render_doc(noise.read_measurements(), noise.suite_records(), noise.all_suite_records()), \
        "docs/noise.md is stale: python -m benchmarks.noise --render"


def components_records(seeds, gap_of_seed):
    """Records of the components table: every task, each row at a fixed success except the
    full model, ``gap_of_seed(seed)`` above the fusion-only row."""
    table = spec.TABLES["components"]
    level = {"frame": 0.3, "intent_current": 0.3, "intent_no_token": 0.5}
    return [{"row": row, "task": task, "seed": seed, "group": group, "cue_lag": 0, "replan": table.replans[0],
             "n_episodes": 50, "success_rate": level.get(row, 0.5 + gap_of_seed(seed))}
            for seed in seeds for group in table.groups for task in spec.group_tasks(group) for row in table.rows]


def test_the_resized_table_counts_the_claims_and_relations_that_resolve():
    spreads = {None: 0.05}
    # full 0.07 ahead of fusion only on 8 tasks: the band is about 0.076 on 3 seeds, 0.059 on 5
    recs = components_records(noise.RESIZED_SEEDS, lambda seed: 0.07)
    lines = noise.render_resized(recs, spreads)
    table = [line for line in lines if line.startswith("| ") and not line.startswith("| relation")]
    assert table[-1] == "| IntentVLA-mini (K = 16) > history fusion only, no intent token | within noise | holds |"
    assert "Moved from within noise to resolved: 1 of 1 claim within noise, 1 of 1 relations within noise" in "\n".join(lines)
    # no gap: within noise on both
    level = "\n".join(noise.render_resized(components_records(noise.RESIZED_SEEDS, lambda seed: 0.0), spreads))
    assert "Moved from within noise to resolved: 0 of 1 claim within noise, 0 of 1 relations within noise" in level
    # resolved already on the suite's seeds (a 0.3 gap): nothing left to move
    clear = "\n".join(noise.render_resized(components_records(noise.RESIZED_SEEDS, lambda seed: 0.3), spreads))
    assert "Moved from within noise to resolved: 0 of 0 claim within noise, 0 of 0 relations within noise" in clear
    # the means move with the seeds: seeds 13 and 14 close the gap, and the claim stays open
    closing = components_records(noise.RESIZED_SEEDS, lambda seed: 0.07 if seed in spec.FIRST_RECIPE_SEEDS else -0.1)
    assert "0 of 1 claim within noise" in "\n".join(noise.render_resized(closing, spreads))
    # the extra seeds not run yet
    partial = components_records(spec.FIRST_RECIPE_SEEDS, lambda seed: 0.07)
    assert "Not measured yet" in "\n".join(noise.render_resized(partial, spreads))

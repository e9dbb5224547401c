"""Tests of benchmarks/probe_history.py: the decision rows it probes, the probe itself, and the
probe table of docs/paper_tables.md against the committed record
(results/paper_tables/probe_history_multi_goal.json)."""
import json
import os

import numpy as np
import pytest
import torch

from benchmarks import probe_history as ph


class FakeDemos:
    episode = np.array([0, 0, 0, 0, 0, 1, 1, 1, 1])
    ambiguous = np.array([1, 0, 1, 1, 0, 1, 1, 0, 0], bool)  # episode 0: windows [0] and [2, 3]


def test_decision_is_the_last_row_of_each_episodes_last_ambiguity_window():
    assert ph.decision_rows(FakeDemos()).tolist() == [3, 6]


def test_probe_is_right_on_separable_labels_and_near_chance_on_noise():
    rng = np.random.default_rng(0)
    y = rng.integers(3, size=400)
    x = rng.normal(size=(400, 20))
    train = torch.as_tensor(np.arange(400) < 300)
    separable = x.copy()
    separable[:, 0] += 10 * y  # one feature carries the label (classes 10 sd apart)
    assert ph.probe_accuracy(separable, y, train) > 0.95
    assert ph.probe_accuracy(x, y, train) == pytest.approx(1 / 3, abs=0.15)


def test_swapped_window_comes_from_a_decision_with_another_intent():
    y = np.array([0, 0, 1, 2, 1, 0, 2])
    other = ph.swap_partners(y)
    assert (y[other] != y).all()
    assert len(set(other[y == 0].tolist())) > 1  # spread over the partners, not always the first


def test_docs_probe_table_is_the_committed_record():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    saved = json.load(open(os.path.join(root, "results", "paper_tables", "probe_history_multi_goal.json")))
    text = open(os.path.join(root, "docs", "paper_tables.md")).read()
    keys = ("chance", "current frame, g_phi tokens", "window, pixels g_phi sees", "window, g_phi per-frame",
            "window, U_t", "e_t", "fusion's addition", "chunk toward the intent", "chunk, swapped history")
    for r in saved["results"]:
        line = f"  | {r['task'].split('/')[-1].removesuffix('-v0')} | " + " | ".join(f"{r[k]:.2f}" for k in keys) + " |"
        assert line in text, line
    assert saved["command"] in text.replace("\n  ", " ")
    # what the prose says of the record: the label is kept in U_t, the chunk is at chance both
    # ways, and the gate is at its initial value sigma(0)
    label = next(r for r in saved["results"] if "InspectLabel" in r["task"])
    assert label["window, U_t"] > 0.9 and abs(label["chunk toward the intent"] - 0.5) < 0.05
    assert abs(label["chunk, swapped history"] - 0.5) < 0.05
    assert all(abs(r["gate sigma(alpha)"] - 0.5) < 0.01 for r in saved["results"])
    flash = next(r for r in saved["results"] if "PickFlashed" in r["task"])
    assert flash["window, U_t"] < flash["window, pixels g_phi sees"]


def test_the_probes_demo_seed_is_no_run_seed_and_not_kept_for_independent_checks():
    from benchmarks.paper_tables import spec
    seed = ph.PROBE_DEMO_SEED
    assert seed != 17 and seed < 30  # 17 and 30 and above: kept for independent checks
    assert seed not in range(0, 10) and seed not in spec.SUITE_SEEDS
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for path in ("results/paper_tables/records.json", "results/history_reader/records.json",
                 "results/default_job/records.json"):
        with open(os.path.join(root, path)) as f:
            data = json.load(f)
        records = data if isinstance(data, list) else data["records"]
        seeds = {r["seed"] for r in records if "seed" in r} | ({data["seed"]} if "seed" in data else set())
        assert seeds and seed not in seeds, path

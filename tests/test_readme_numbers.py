"""Slow: rerun the README's main job and the first seed of its seed table, and check their
numbers (about 5 + 7 minutes on 2 cores).

    .venv/bin/python -m pytest -m slow tests/test_readme_numbers.py

Training is deterministic for a seed on one machine; the tolerance covers other thread counts
and CPUs (kernels sum in other orders, and a closed loop amplifies tiny differences)."""
import json
import os

import pytest

import train_toy as tt

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def readme_table() -> dict:
    """The README's "Results of the default run" table (seed 0): success and model P_switch per
    (policy, task), read from the README itself so that the numbers live in one place."""
    with open(os.path.join(ROOT, "README.md")) as f:
        text = f.read()
    section = text[text.index("### Results of the default run"):]
    section = section[:section.index("\n\n", section.index("| task | policy |"))]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 8 and cells[1] in ("frame", "intent"):  # not the ablation rows
            rows[(cells[1], cells[0])] = dict(success_rate=float(cells[2].split()[0]),
                                               p_switch_model=float(cells[5]))
    return rows


def test_the_readme_table_is_readable():
    rows = readme_table()
    assert set(rows) == {(p, t) for p in ("frame", "intent")
                         for t in ("MoveBlockOutAndBack", "MoveBlockToOtherGrid")}
    for row in rows.values():
        assert 0.0 <= row["success_rate"] <= 1.0 and 0.0 <= row["p_switch_model"] <= 1.0


TOLERANCE = dict(success_rate=0.15, p_switch_model=0.1)


@pytest.mark.slow
def test_default_run_reproduces_the_readme_table(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    records = tt.run(tt.TrainConfig(out=str(tmp_path / "default"), figures=False))
    with open(tmp_path / "default" / tt.RESULTS_FILE) as f:
        assert json.load(f)  # the file the README documents was written
    got = {(r["policy"], r["task"].split("/")[1].removesuffix("-v0")): r for r in records}
    for key, expected in readme_table().items():
        for metric, value in expected.items():
            assert abs(got[key][metric] - value) <= TOLERANCE[metric], (key, metric, got[key][metric], value)


def readme_seed_table() -> tuple[list[int], dict]:
    """The README's table over seeds: its seeds, and per (policy, task) the success and model
    P_switch of every seed (read from the README, as ``readme_table``)."""
    with open(os.path.join(ROOT, "README.md")) as f:
        lines = f.read().splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("| task | policy | success, seeds"))
    seeds = [int(x) for x in lines[head].split("|")[3].split("seeds")[1].split("(")[0].split("/")]
    rows = {}
    for line in lines[head + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        success = [float(x) for x in cells[2].split("(")[0].split("/")]
        p_switch = [float(x) for x in cells[3].split("/")]
        rows[(cells[1], cells[0])] = dict(success_rate=success, p_switch_model=p_switch)
    return seeds, rows


def test_the_readme_seed_table_is_readable():
    seeds, rows = readme_seed_table()
    assert len(seeds) >= 5 and not {0, 1, 2, 3, 4} & set(seeds)  # none a development seed
    assert set(rows) == {(p, t) for p in ("frame", "intent", "oracle")
                         for t in ("MoveBlockOutAndBack", "MoveBlockToOtherGrid")}
    for row in rows.values():
        assert all(len(v) == len(seeds) for v in row.values())


# The oracle is given what the history can only infer, so it should lose nothing against
# IntentVLA-mini: its held-out flow loss no more than this above IntentVLA-mini's (the history
# already carries the intent on these tasks, so the two losses differ by training noise), and
# its success no more than 3 episodes in 50 below any other variant's.
ORACLE_LOSS_SLACK = 0.02
ORACLE_SUCCESS_SLACK = 0.06


@pytest.mark.slow
def test_first_seed_of_the_seed_table_reproduces_and_the_oracle_is_a_ceiling(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    seeds, expected = readme_seed_table()
    out = tmp_path / f"seed{seeds[0]}"
    records = tt.run(tt.TrainConfig(policies="frame,intent,oracle", seed=seeds[0], out=str(out), figures=False))
    got = {(r["policy"], r["task"].split("/")[1].removesuffix("-v0")): r for r in records}
    for key, row in expected.items():
        for metric, values in row.items():
            assert abs(got[key][metric] - values[0]) <= TOLERANCE[metric], (key, metric, got[key][metric], values[0])
    held_out = {}
    for variant in ("frame", "intent", "oracle"):
        with open(out / variant / "train_log.json") as f:
            held_out[variant] = json.load(f)["held_out_loss"][-1]
    assert held_out["oracle"] <= held_out["intent"] + ORACLE_LOSS_SLACK < held_out["frame"], held_out
    for task in ("MoveBlockOutAndBack", "MoveBlockToOtherGrid"):
        best_other = max(got[(v, task)]["success_rate"] for v in ("frame", "intent"))
        assert got[("oracle", task)]["success_rate"] >= best_other - ORACLE_SUCCESS_SLACK, task

"""The default run's and the seed table's numbers, from their records; slow: rerun the default
job and the first report seed and compare with those records (about 5 + 7 minutes on 2
cores).

    .venv/bin/python -m pytest -m slow tests/test_readme_numbers.py

The records are results/default_job/records.json (made by running the default job) and
results/seed_table/records.json (collected from one run per seed by results/collect.py, each
record naming the command that made it);
the README and docs/results_tables.md render them (tests/test_results_tables.py). Training is
deterministic for a seed on one machine; the tolerance covers other thread counts and CPUs
(kernels sum in other orders, and a closed loop amplifies tiny differences)."""
import json
import os

import pytest

import train_toy as tt

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_JOB = os.path.join(ROOT, "results", "default_job", "records.json")
SEED_TABLE = os.path.join(ROOT, "results", "seed_table", "records.json")
TASKS = ("MoveBlockOutAndBack", "MoveBlockToOtherGrid")


def short(task: str) -> str:
    return task.split("/")[1].removesuffix("-v0")


def default_job() -> dict:
    with open(DEFAULT_JOB) as f:
        return json.load(f)


def default_table() -> dict:
    """Success and model P_switch per (policy, task) of the default run (seed 0), without the
    history ablations."""
    return {(r["policy"], short(r["task"])): dict(success_rate=r["success_rate"], p_switch_model=r["p_switch_model"])
            for r in default_job()["records"] if (r.get("history_ablation") or "none") == "none"}


def test_the_default_job_records_are_the_default_job():
    job = default_job()
    rows = default_table()
    assert set(rows) == {(p, t) for p in ("frame", "intent") for t in TASKS}
    assert job["seed"] == tt.TrainConfig().seed == 0 and job["command"] == "python train_toy.py --out runs/default"
    for r in job["records"]:
        assert r["seed"] == 0 and r["n_episodes"] == tt.TrainConfig().eval_episodes
    for row in rows.values():
        assert 0.0 <= row["success_rate"] <= 1.0 and 0.0 <= row["p_switch_model"] <= 1.0
    ablations = {r.get("history_ablation") for r in job["records"] if r["policy"] == "intent"}
    assert ablations == {"none", "shuffle", "blank"}


def test_what_docs_results_says_of_the_default_run_is_its_records():
    """Frame-only's model P_switch at 1 - 1/M; IntentVLA-mini committed and successful on most
    episodes; blanked, no success and more switching than chance; shuffled, less success and
    more switching than with its own history."""
    rows = {(r["policy"], r.get("history_ablation") or "none", short(r["task"])): r for r in default_job()["records"]}
    for task in TASKS:
        frame, intent = rows[("frame", "none", task)], rows[("intent", "none", task)]
        blank, shuffle = rows[("intent", "blank", task)], rows[("intent", "shuffle", task)]
        assert abs(frame["p_switch_model"] - frame["p_switch_theory"]) <= 0.1, task
        assert intent["p_switch_model"] <= 0.05 and intent["success_rate"] >= 0.75, task
        assert blank["success_rate"] == 0.0 and blank["p_switch_model"] > blank["p_switch_theory"], task
        assert shuffle["success_rate"] < intent["success_rate"] and shuffle["p_switch_model"] >= intent["p_switch_model"], task


TOLERANCE = dict(success_rate=0.15, p_switch_model=0.1)


@pytest.mark.slow
def test_default_run_reproduces_its_records(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    records = tt.run(tt.TrainConfig(out=str(tmp_path / "default"), figures=False))
    with open(tmp_path / "default" / tt.RESULTS_FILE) as f:
        assert json.load(f)  # the file the documentation describes was written
    got = {(r["policy"], short(r["task"])): r for r in records}
    for key, expected in default_table().items():
        for metric, value in expected.items():
            assert abs(got[key][metric] - value) <= TOLERANCE[metric], (key, metric, got[key][metric], value)


def seed_table() -> tuple[list[int], dict]:
    """The report seeds, and per (policy, task) the success and model P_switch of every seed,
    in the seeds' order."""
    with open(SEED_TABLE) as f:
        table = json.load(f)
    seeds = table["seeds"]
    rows = {}
    for r in table["records"]:
        row = rows.setdefault((r["policy"], short(r["task"])), dict(success_rate={}, p_switch_model={}))
        for metric in row:
            row[metric][r["seed"]] = r[metric]
    return seeds, {key: {m: [v[s] for s in seeds] for m, v in row.items()} for key, row in rows.items()}


def test_the_seed_table_records_are_readable_and_say_where_they_come_from():
    seeds, rows = seed_table()
    assert len(seeds) >= 5 and not {0, 1, 2, 3, 4} & set(seeds)  # none a development seed
    assert set(rows) == {(p, t) for p in ("frame", "intent", "oracle") for t in TASKS}
    with open(SEED_TABLE) as f:
        table = json.load(f)
    assert table["collected_by"].startswith("python results/collect.py seed-table ")
    for r in table["records"]:
        assert f"--seed {r['seed']}" in r["command"] and "--policies frame,intent,oracle" in r["command"]
        assert r["n_episodes"] == 50 and r["code_version"], r


# The oracle is given what the history can only infer, so it should lose nothing against
# IntentVLA-mini: its held-out flow loss no more than this above IntentVLA-mini's (the history
# already carries the intent on these tasks, so the two losses differ by training noise), and
# its success no more than 3 episodes in 50 below any other variant's.
ORACLE_LOSS_SLACK = 0.02
ORACLE_SUCCESS_SLACK = 0.06


def test_what_the_docs_say_of_the_recorded_seed_table_is_the_records():
    """What docs/results.md says of the recorded seeds, from the records."""
    seeds, rows = seed_table()
    with open(SEED_TABLE) as f:
        table = json.load(f)
    loss = {(r["policy"], r["seed"]): r["held_out_loss"] for r in table["held_out_loss"]}
    frame_low = min(loss[("frame", seed)] for seed in seeds)
    for i, seed in enumerate(seeds):
        assert loss[("intent", seed)] < frame_low and loss[("oracle", seed)] < frame_low
    # "below IntentVLA-mini's on every seed but 7"
    assert [s for s in seeds if loss[("oracle", s)] > loss[("intent", s)]] == [7]
    # "misses on seeds 5 and 6 (seed 5 on both tasks, seed 6 on MoveBlockOutAndBack)"
    misses = {s: [t for t in TASKS if rows[("intent", t)]["success_rate"][i] < 0.85] for i, s in enumerate(seeds)}
    assert {s: t for s, t in misses.items() if t} == {5: list(TASKS), 6: [TASKS[0]]}
    # "at or above IntentVLA-mini on both tasks on seeds 5 and 7 only: on MoveBlockOutAndBack it
    # falls below it on seed 8 by 7 episodes in 50 ... and on seed 9 by 1; on
    # MoveBlockToOtherGrid on seeds 6 and 8 by 2"
    below = {t: {s: round(50 * (rows[("intent", t)]["success_rate"][i] - rows[("oracle", t)]["success_rate"][i]))
                 for i, s in enumerate(seeds)} for t in TASKS}
    assert {t: {s: g for s, g in gaps.items() if g > 0} for t, gaps in below.items()} == \
        {TASKS[0]: {8: 7, 9: 1}, TASKS[1]: {6: 2, 8: 2}}
    assert max(below[TASKS[0]].values()) > round(50 * ORACLE_SUCCESS_SLACK)  # "beyond the 3 the slow test allows"
    for i in range(len(seeds)):  # frame-only's P_switch within 0.15 of 1 - 1/M on every seed
        for t in TASKS:
            assert abs(rows[("frame", t)]["p_switch_model"][i] - 0.5) <= 0.15


@pytest.mark.slow
def test_first_seed_of_the_seed_table_reproduces_and_the_oracle_is_a_ceiling(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    seeds, expected = seed_table()
    out = tmp_path / f"seed{seeds[0]}"
    records = tt.run(tt.TrainConfig(policies="frame,intent,oracle", seed=seeds[0], out=str(out), figures=False))
    got = {(r["policy"], short(r["task"])): r for r in records}
    for key, row in expected.items():
        for metric, values in row.items():
            assert abs(got[key][metric] - values[0]) <= TOLERANCE[metric], (key, metric, got[key][metric], values[0])
    held_out = {}
    for variant in ("frame", "intent", "oracle"):
        with open(out / variant / "train_log.json") as f:
            held_out[variant] = json.load(f)["held_out_loss"][-1]
    assert held_out["oracle"] <= held_out["intent"] + ORACLE_LOSS_SLACK < held_out["frame"], held_out
    for task in TASKS:
        best_other = max(got[(v, task)]["success_rate"] for v in ("frame", "intent"))
        assert got[("oracle", task)]["success_rate"] >= best_other - ORACLE_SUCCESS_SLACK - 1e-9, task

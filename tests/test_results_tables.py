"""The results tables and the README's headline are what benchmarks/render_results.py makes of
the records: no number of the default run or the seed table is typed by hand."""
import json
import os

from benchmarks import render_results as rr


def test_docs_results_tables_are_rendered_from_the_records():
    job, table, dev = rr.load(rr.DEFAULT_JOB), rr.load(rr.SEED_TABLE), rr.load(rr.DEVELOPMENT)
    with open(rr.TABLES_MD) as f:
        assert f.read() == rr.tables_md(job, table, dev), "run: python benchmarks/render_results.py"


def test_readme_blocks_are_rendered_from_the_records():
    job, table = rr.load(rr.DEFAULT_JOB), rr.load(rr.SEED_TABLE)
    with open(rr.README) as f:
        text = f.read()
    for name in rr.BLOCKS:
        assert f"<!-- rendered: {name} -->" in text and f"<!-- end rendered: {name} -->" in text, name
    assert text == rr.render_readme(text, job, table), "run: python benchmarks/render_results.py"


def test_the_headline_is_three_sentences_of_record_numbers():
    table = rr.load(rr.SEED_TABLE)
    sentences = rr.headline(table)
    assert len(sentences) == 3
    intent = [r["p_switch_model"] for r in table["records"] if r["policy"] == "intent"]
    assert f"P_switch at most {max(intent):.2f}" in sentences[1]


def test_check_mode_agrees():
    assert rr.main(["--check"]) == 0


def test_transcribed_records_say_so():
    dev = rr.load(rr.DEVELOPMENT)
    for t in dev["tables"]:
        assert t["source"].startswith("transcribed from the README") and t["command"] in t["source"]
        assert all(len(row) == len(t["columns"]) for row in t["rows"]), t["name"]
    assert os.path.exists(rr.DEFAULT_JOB)


def test_the_history_reader_page_is_rendered_from_its_records():
    dev = rr.load(rr.HISTORY_READER)
    assert dev["records"] and {r["seed"] for r in dev["records"]} <= set(dev["seeds"]) == {15, 16}
    assert all(r["command"].startswith("python train_toy.py") and f"--seed {r['seed']}" in r["command"]
               for r in dev["records"])
    with open(rr.HISTORY_READER_MD) as f:
        text = f.read()
    blocks = {"history_reader": lambda job, table: rr.history_reader_table(dev)}
    assert text == rr.render_readme(text, None, None, blocks), "run: python benchmarks/render_results.py"


def test_what_the_history_reader_page_decides_is_what_its_records_show():
    """docs/history_reader.md: the age term gains nothing beyond a cell's band (about +-0.14 at
    50 episodes); at L = 12 both readers gain markedly from 2,000 steps and the bank stays ahead."""
    recs = rr.load(rr.HISTORY_READER)["records"]

    def mean(row, steps, lag):
        vals = [r["success_rate"] for r in recs if (r["row"], r["steps"], r["cue_lag"], r["group"])
                == (row, steps, lag, "MoveBlockToOtherGrid")]
        assert len(vals) == 2, (row, steps, lag)
        return sum(vals) / 2

    for lag in (8, 12):
        assert mean("intent_age", 1000, lag) - mean("intent", 1000, lag) < 0.14
    for row in ("intent", "memory_gphi"):
        assert mean(row, 2000, 12) - mean(row, 1000, 12) >= 0.1
    assert mean("memory_gphi", 2000, 12) > mean("intent", 2000, 12)


def test_the_attention_pool_gains_nothing_beyond_a_cell_band_as_the_page_says():
    recs = [r for r in rr.load(rr.HISTORY_READER)["records"] if r["group"] == "multi_goal" and r["cue_lag"] > 1]

    def mean(row):
        vals = [r["success_rate"] for r in recs if r["row"] == row]
        assert len(vals) >= 2, row  # both tasks, one seed or more
        return sum(vals) / len(vals)

    assert mean("intent_attn") - mean("intent") < 0.14


def test_the_cue_target_gains_on_the_multi_goal_family_and_the_chunk_follows_the_window():
    """docs/history_reader.md: with history_cue_target success rises on both multi-goal tasks
    at their benchmark lags (mean of both seeds and tasks by more than a two-seed band, ~0.10),
    and on InspectLabelAndPlace the chunk follows a swapped window well above its chance."""
    recs = [r for r in rr.load(rr.HISTORY_READER)["records"]
            if r["group"] == "multi_goal" and r["cue_lag"] > 1 and r["steps"] == 1000]

    def success(row):
        return {(r["seed"], r["task"]): r["success_rate"] for r in recs if r["row"] == row}

    plain, cue = success("intent"), success("intent_cue")
    assert set(plain) == set(cue) and len(cue) == 4  # two seeds, two tasks
    assert all(cue[k] >= plain[k] for k in cue)
    assert sum(cue.values()) / 4 - sum(plain.values()) / 4 >= 0.10
    for seed in (15, 16):
        swapped = {}
        for row in ("intent", "intent_cue"):
            path = os.path.join(rr.ROOT, "results", "history_reader", f"probe_s{seed}_Lbench_mg_{row}.json")
            with open(path) as f:
                inspect = [r for r in json.load(f)["results"] if "InspectLabel" in r["task"]][0]
            swapped[row] = inspect["chunk, swapped history"] - inspect["chance"]
        assert swapped["intent_cue"] >= 0.2 and swapped["intent_cue"] > swapped["intent"] + 0.1, (seed, swapped)

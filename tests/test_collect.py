"""results/collect.py: run folders become records, and what a file held before is kept, marked."""
import importlib.util
import json
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
spec = importlib.util.spec_from_file_location("collect", os.path.join(ROOT, "results", "collect.py"))
collect = importlib.util.module_from_spec(spec)
spec.loader.exec_module(collect)

TASKS = ("IntentVLAMini/MoveBlockOutAndBack-v0", "IntentVLAMini/MoveBlockToOtherGrid-v0")


def fake_run(folder, seed, policies, suffixes=("",)):
    os.makedirs(folder)
    for suffix in suffixes:
        records = [dict(seed=seed, policy=p, task=t, success_rate=0.5, history_ablation=suffix.strip("_") or "none")
                   for p in policies for t in TASKS]
        json.dump(records, open(os.path.join(folder, f"results{suffix}.json"), "w"))
    for i, p in enumerate(policies):
        os.makedirs(os.path.join(folder, p))
        json.dump(dict(held_out_loss=[0.9, 0.2 + i / 100]), open(os.path.join(folder, p, "train_log.json"), "w"))
    return str(folder)


def test_the_seed_table_keeps_every_field_and_the_final_held_out_loss(tmp_path):
    runs = [fake_run(tmp_path / f"seed{s}", s, collect.SEED_POLICIES) for s in (5, 6)]
    table = collect.collect_seed_table(runs)
    assert table["seeds"] == [5, 6] and len(table["records"]) == 2 * 3 * 2
    assert all(r["command"] == collect.SEED_COMMAND.format(seed=r["seed"]) and "success_rate" in r
               for r in table["records"])
    assert {(r["seed"], r["policy"]): r["held_out_loss"] for r in table["held_out_loss"]}[(6, "intent")] == pytest.approx(0.21)
    assert table["command"].startswith("for s in 5 6; do python train_toy.py --policies frame,intent,oracle --seed $s")


def test_a_run_of_the_wrong_shape_is_refused_with_what_is_accepted(tmp_path):
    with pytest.raises(SystemExit, match="policies .*accepted: one seed's run of --policies frame,intent,oracle"):
        collect.collect_seed_table([fake_run(tmp_path / "a", 5, ("frame", "intent"))])
    with pytest.raises(SystemExit, match="accepted: the default job's run"):
        collect.collect_default_job(fake_run(tmp_path / "b", 3, ("frame", "intent"), ("", "_shuffle", "_blank")))
    with pytest.raises(SystemExit, match="results_shuffle.json: no such file"):
        collect.collect_default_job(fake_run(tmp_path / "c", 0, ("frame", "intent")))


def test_a_collection_keeps_what_the_file_held_marked_with_why(tmp_path, monkeypatch):
    path = tmp_path / "records.json"
    monkeypatch.setattr(collect, "DEFAULT_JOB", str(path))
    run = fake_run(tmp_path / "default", 0, ("frame", "intent"), ("", "_shuffle", "_blank"))
    collect.main(["default-job", run])  # an empty file needs no reason
    first = json.load(open(path))
    assert len(first["records"]) == 12 and "earlier" not in first
    with pytest.raises(SystemExit, match="already holds records: say with --why"):
        collect.main(["default-job", run])
    collect.main(["default-job", run, "--why", "made before a recipe change"])
    collect.main(["default-job", run, "--why", "a second change"])
    third = json.load(open(path))
    assert [e["no_longer_counts"] for e in third["earlier"]] == ["made before a recipe change", "a second change"]
    assert third["earlier"][0]["records"] == first["records"] and "earlier" not in third["earlier"][1]


def test_the_committed_records_say_how_they_were_made_and_why_earlier_ones_no_longer_count():
    for path in (collect.DEFAULT_JOB, collect.SEED_TABLE):
        table = json.load(open(path))
        assert "collected_by" in table or "source" in table, path
        for earlier in table.get("earlier", []):
            assert earlier["no_longer_counts"] and earlier["records"], path

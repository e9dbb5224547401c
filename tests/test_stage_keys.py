"""The paper-tables suite's stage keys against deliberate mutations of the code.

Each test copies the project's code to a temporary tree, edits one function there, and measures
the stage fingerprints of that tree (``keys.measure``, a tiny run of every stage per unit) next
to this code's:

* a no-op edit of the memory reader (a refactor: same numbers) leaves every digest, and so
  every key, as it was: nothing would run again;
* an edit that changes the memory reader's numbers changes the memory rows' train digests and
  no other row's: their jobs, and only they, get new keys;
* an edit of the q_psi pretraining changes every row's digests: every job runs again.

The end-to-end version (the suite run, the code edited, the suite run again: which jobs ran) is
the slow test at the end.
"""
import json
import os
import shutil
import subprocess
import sys

import pytest

from benchmarks.paper_tables import keys, spec

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAMILY = "crossing_path"
UNITS = [("memory", FAMILY), ("frame", FAMILY)]
READER_RETURN = "        return g * feats + (1 - g) * r\n"
MUTATIONS = {
    "memory reader, no-op": ("intentvla_mini.py", READER_RETURN,
                             "        out = g * feats + (1 - g) * r\n        return out\n"),
    "memory reader, numbers": ("intentvla_mini.py", READER_RETURN, "        return g * feats + (1 - g) * r * 1.001\n"),
    "q_psi pretraining": ("train_toy.py", 'group["lr"] = lr * (0.1 + 0.45', 'group["lr"] = lr * (0.11 + 0.45'),
}


def mutated_tree(tmp_path, name: str) -> str:
    """A copy of the project's code with one mutation applied (checked to apply exactly once)."""
    tree = str(tmp_path / "tree")
    shutil.copytree(ROOT, tree, ignore=shutil.ignore_patterns(".git", ".venv", "runs", "results", "docs", "notebooks",
                                                            "demos_cache", "__pycache__", "*.ipynb", "*.png", "*.gif"))
    path, old, new = MUTATIONS[name]
    text = open(os.path.join(tree, path)).read()
    assert text.count(old) == 1, (name, "the mutation no longer applies: update it to the code")
    open(os.path.join(tree, path), "w").write(text.replace(old, new))
    return tree


@pytest.fixture(scope="module")
def this_code(tmp_path_factory):
    """This code's digests of the units (measured once on this machine, then read back)."""
    found = keys.Keys(str(tmp_path_factory.mktemp("ledger")))
    found.ensure([spec.Job(row, spec.FAST_GROUP, 0, 4, 10) for row, _ in UNITS])
    return {keys.unit_name(*u): found.known[found.entry(found.source)]["units"][keys.unit_name(*u)] for u in UNITS}


def differing(a: dict, b: dict) -> dict:
    return {u: sorted(s for s in a[u] if a[u][s] != b[u][s]) for u in a if a[u] != b[u]}


def test_a_no_op_edit_of_the_memory_reader_changes_no_key(tmp_path, this_code):
    tree = mutated_tree(tmp_path, "memory reader, no-op")
    assert differing(keys.measure(UNITS, tree), this_code) == {}


def test_an_edit_of_the_memory_reader_that_changes_numbers_changes_the_memory_row_only(tmp_path, this_code):
    tree = mutated_tree(tmp_path, "memory reader, numbers")
    memory = keys.unit_name("memory", FAMILY)
    assert differing(keys.measure(UNITS, tree), this_code) == {memory: ["eval", "train"]}


def test_an_edit_of_the_q_psi_pretraining_changes_every_row(tmp_path, this_code):
    tree = mutated_tree(tmp_path, "q_psi pretraining")
    changed = differing(keys.measure(UNITS, tree), this_code)
    assert set(changed) == {keys.unit_name(*u) for u in UNITS}
    assert all("context" in stages and "train" in stages for stages in changed.values())


@pytest.mark.slow
def test_the_suite_reruns_the_memory_rows_only_after_an_edit_of_the_memory_reader(tmp_path):
    """The main table in FAST mode run in a copy of the project; the memory reader's numbers
    edited there; the same command again: new records for the two memory rows' jobs only (both
    banks read through it), every other record as it was (its train_seconds too), the memory
    rows' old records kept and marked.
    A few minutes (the table's fingerprints twice, its jobs, then one job)."""
    tree = mutated_tree(tmp_path, "memory reader, no-op")  # any copy; the real edit comes below
    out = str(tmp_path / "out")
    cmd = [sys.executable, "-m", "benchmarks.paper_tables", "--fast", "--tables", "main", "--out", out, "--workers", "1"]
    env = {**os.environ, "PYTHONPATH": tree}
    subprocess.run(cmd, cwd=tree, env=env, check=True, capture_output=True)
    before = json.load(open(os.path.join(out, "records.json")))
    path = os.path.join(tree, "intentvla_mini.py")
    text = open(path).read()
    open(path, "w").write(text.replace(MUTATIONS["memory reader, no-op"][2], MUTATIONS["memory reader, numbers"][2]))
    subprocess.run(cmd, cwd=tree, env=env, check=True, capture_output=True)
    after = json.load(open(os.path.join(out, "records.json")))
    memory = {row for row in spec.TABLES["main"].rows if spec.ROWS[row].variant == "memory"}  # both banks read it
    new = {r["row"]: r["eval_key"] for r in after[len(before):]}
    assert sorted(new) == sorted(memory) and len(after) == len(before) + len(memory)
    assert after[: len(before)] == [{**r, "replaced_by": new[r["row"]]} if r["row"] in memory else r for r in before]

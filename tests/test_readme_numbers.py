"""Slow: rerun the README's main job and check its numbers (about 5 minutes on 2 cores).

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

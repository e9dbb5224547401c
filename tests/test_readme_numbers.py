"""Slow: rerun the README's main job and check its numbers (about 5 minutes on 2 cores).

    .venv/bin/python -m pytest -m slow tests/test_readme_numbers.py

Training is deterministic for a seed on one machine; the tolerance covers other thread counts
and CPUs (kernels sum in other orders, and a closed loop amplifies tiny differences)."""
import json
import os

import pytest

import train_toy as tt

# README "Results of the default run" (seed 0): success and model P_switch per (policy, task).
README = {
    ("frame", "MoveBlockOutAndBack"): dict(success_rate=0.06, p_switch_model=0.45),
    ("frame", "MoveBlockToOtherGrid"): dict(success_rate=0.36, p_switch_model=0.44),
    ("intent", "MoveBlockOutAndBack"): dict(success_rate=0.66, p_switch_model=0.13),
    ("intent", "MoveBlockToOtherGrid"): dict(success_rate=0.92, p_switch_model=0.00),
}
TOLERANCE = dict(success_rate=0.15, p_switch_model=0.1)


@pytest.mark.slow
def test_default_run_reproduces_the_readme_table(tmp_path, monkeypatch):
    monkeypatch.chdir(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    records = tt.run(tt.TrainConfig(out=str(tmp_path / "default"), figures=False))
    with open(tmp_path / "default" / tt.RESULTS_FILE) as f:
        assert json.load(f)  # the file the README documents was written
    got = {(r["policy"], r["task"].split("/")[1].removesuffix("-v0")): r for r in records}
    for key, expected in README.items():
        for metric, value in expected.items():
            assert abs(got[key][metric] - value) <= TOLERANCE[metric], (key, metric, got[key][metric], value)

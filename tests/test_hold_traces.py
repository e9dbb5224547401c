"""Tests of benchmarks/hold_traces.py: what its two measures count, on made-up steps and on the
expert (whose hold is the cue lag), and its refusal of bad input."""
import os
import shutil

import numpy as np
import pytest

import toy_env
from benchmarks import hold_traces as ht

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def steps_of(positions, holding=True):
    return [{"agent": np.array(p, float), "holding": holding} for p in positions]


def test_still_frames_counts_the_identical_held_frames_in_a_row():
    moving = [(0.07 * i, 0.0) for i in range(5)]
    held = moving + [moving[-1]] * 3 + [(0.5, 0.07 * i) for i in range(1, 3)]
    assert ht.still_frames(steps_of(held)) == 4  # the frame that arrived and 3 repeats
    assert ht.still_frames(steps_of(moving)) == 1
    assert ht.still_frames(steps_of([(0, 0)] * 6, holding=False)) == 1  # not carrying: no hold
    drift = [(0.005 * i, 0.0) for i in range(8)]  # each step under STILL_TOL, the drift is not
    assert ht.still_frames(steps_of(drift)) == 2


def test_dwell_counts_the_first_held_stretch_near_the_staging_point_with_small_steps_too():
    stage = np.zeros(2)
    hover = [(0.01 * (i % 2), 0.0) for i in range(7)]  # small steps, never still
    steps = steps_of([(1.0, 0.0), (0.15, 0.0)] + hover + [(0.5, 0.0), (0.1, 0.0)])
    assert ht.dwell(steps, stage) == 8  # the stretch ends at the first frame outside NEAR
    assert ht.still_frames(steps) == 1


@pytest.mark.parametrize("lag", [1, 8])
def test_the_experts_still_stretch_is_the_cue_lag_and_its_dwell_adds_the_way_in_and_out(lag):
    task = toy_env.resolve_task("MoveBlockToOtherGrid")
    seed = toy_env.episode_seeds(10, 1, split="eval")[0]
    ep = ht.expert_episode(task, seed, lag)
    assert ep["success"]
    assert ht.still_frames(ep["steps"]) == lag
    assert ht.dwell(ep["steps"], ht.staging_point(task, seed)) == lag + 4


@pytest.mark.parametrize("argv, message", [
    (["--episodes", "0"], "argument --episodes: '0'; accepted: an integer >= 1"),
    (["--threads", "0"], "argument --threads: '0'; accepted: an integer >= 1"),
    (["--seed", "1000"], "argument --seed: '1000'; accepted: an integer in [0, 999] (a suite seed: 20, 21, 22; "
                         "10, 11, 12 under the first recipe)"),
])
def test_bad_input_is_refused_with_what_is_accepted(capsys, argv, message):
    with pytest.raises(SystemExit):
        ht.main(argv)
    assert message in capsys.readouterr().err


def test_a_runs_folder_without_finished_jobs_is_refused(capsys, tmp_path):
    """Into a results folder of its own (a copy of the report re-run's ledger): the keys it
    looks the trainings up by may need fingerprinting, which must not write a committed file."""
    results, runs = tmp_path / "results", tmp_path / "runs"
    results.mkdir(), runs.mkdir()
    shutil.copy(os.path.join(ROOT, "results", "paper_tables_report", "fingerprints.json"), results)
    with pytest.raises(SystemExit):
        ht.main(["--runs", str(runs), "--results", str(results), "--steps", "2000", "--seed", "20", "--episodes", "1"])
    assert f"no lag-sweep job of seed 20 under --runs={runs} has finished" in capsys.readouterr().err

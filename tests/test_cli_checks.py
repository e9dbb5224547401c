"""Every command refuses what it cannot do before it works, in one line with exit status 2, and
writes nowhere the user did not name but under runs/ or its run folder (one test per mistake
that used to pass silently, fail late or end in a traceback), plus a fuzz of every command
line's flags."""
import dataclasses
import os
import random
import subprocess
import sys

import numpy as np
import pytest

import cli_checks
import evaluation
import intentvla_policy as ivp
import run_utils
import toy_env
import train_toy as tt
from benchmarks import (aliasing_ceiling, bench_env, bench_eval, bench_model, failure_traces, history_learnability,
                        hold_traces, paper_tables, probe_history, suite_cost, vggt_memory, window_coverage)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = dict(d_model=32, history_dim=32, n_heads=2, n_context_layers=1, n_dit_layers=2, history_k=4)


class Started(Exception):
    """The work began: raised by a stand-in for the first expensive step."""


def saved_run(tmp_path, tasks="MoveBlockToOtherGrid", cue_lag=1, policies=("frame",), finished=True, seed=0):
    """A run folder with untrained small policies and its run.json, as train_toy.py leaves it."""
    cfg = tt.TrainConfig(tasks=tasks, policies=",".join(policies), cue_lag=cue_lag, seed=seed,
                         out=str(tmp_path / "run"))
    cfg.model = dataclasses.replace(cfg.model, **SMALL)
    for variant in policies:
        ivp.IntentVLAPolicy(cfg.model_config(variant)).save_pretrained(os.path.join(cfg.out, variant))
    tt.write_run_record(cfg, finished=finished)
    return cfg


def refused(capsys, main, argv, *needles):
    """Run ``main(argv)``: it must end with exit status 2 and one line ``error: ...`` that holds
    every needle, without a traceback. Returns that line."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2, err
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("warning:")]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def stop_rollouts(monkeypatch):
    def run_episode(*a, **kw):
        raise Started(kw.get("cue_lag", 1))
    monkeypatch.setattr(evaluation, "run_episode", run_episode)


# ----------------------------------------------------------------------------- evaluation.py
def test_the_gif_is_drawn_at_the_runs_cue_lag(tmp_path, monkeypatch):
    cfg = saved_run(tmp_path, cue_lag=5)
    stop_rollouts(monkeypatch)
    with pytest.raises(Started) as started:
        evaluation.main([cfg.out, "--policies", "frame", "--task", "MoveBlockToOtherGrid",
                         "--out", str(tmp_path / "x.gif")])
    assert started.value.args == (5,)


def test_a_task_the_policies_were_not_trained_on_is_refused(tmp_path, monkeypatch, capsys):
    cfg = saved_run(tmp_path)
    stop_rollouts(monkeypatch)
    refused(capsys, evaluation.main, [cfg.out, "--policies", "frame", "--task", "CookAndReturn",
                                      "--out", str(tmp_path / "x.gif")],
            "trained on MoveBlockToOtherGrid, not on CookAndReturn", "--allow-untrained")


def test_a_task_of_another_action_size_is_refused_naming_the_trained_one(tmp_path, monkeypatch, capsys):
    cfg = saved_run(tmp_path)
    stop_rollouts(monkeypatch)
    refused(capsys, evaluation.main, [cfg.out, "--policies", "frame", "--task", "HandOverPillBottle",
                                      "--out", str(tmp_path / "x.gif"), "--allow-untrained"],
            "6 action values", "trained for 3", "MoveBlockToOtherGrid")


def test_the_default_gif_goes_into_the_run_folder_not_over_the_committed_figure(tmp_path, monkeypatch):
    cfg = saved_run(tmp_path)
    seen = {}

    def animate(policies, task_id, seed, out, **kw):
        seen.update(out=out, task=task_id)
        return out
    monkeypatch.setattr(evaluation, "animate_rollouts", animate)
    evaluation.main([cfg.out, "--policies", "frame"])
    assert seen == {"out": os.path.join(cfg.out, "rollouts_MoveBlockToOtherGrid.gif"),
                    "task": "IntentVLAMini/MoveBlockToOtherGrid-v0"}


@pytest.mark.parametrize("fps", ["0", "-3", "x"])
def test_a_bad_fps_is_refused_before_the_rollout(tmp_path, monkeypatch, capsys, fps):
    cfg = saved_run(tmp_path)
    stop_rollouts(monkeypatch)
    refused(capsys, evaluation.main, [cfg.out, "--policies", "frame", "--fps", fps], "--fps", repr(fps))


def test_an_unwritable_or_folder_or_non_gif_out_is_refused_before_the_rollout(tmp_path, monkeypatch, capsys):
    cfg = saved_run(tmp_path)
    stop_rollouts(monkeypatch)
    base = [cfg.out, "--policies", "frame", "--out"]
    refused(capsys, evaluation.main, base + [str(tmp_path)], "is a folder", ".gif")
    refused(capsys, evaluation.main, base + [str(tmp_path / "x.png")], "format 'png'")
    blocked = tmp_path / "a_file"
    blocked.write_text("")  # a folder that cannot be made: a file is in the way
    refused(capsys, evaluation.main, base + [str(blocked / "missing" / "x.gif")], "cannot write there")


def test_a_results_record_without_its_seed_is_a_clear_error(tmp_path, monkeypatch, capsys):
    cfg = saved_run(tmp_path)
    os.remove(os.path.join(cfg.out, "run.json"))
    run_utils.write_json(os.path.join(cfg.out, "results.json"), [{"policy": "frame"}])
    stop_rollouts(monkeypatch)
    refused(capsys, evaluation.main, [cfg.out, "--policies", "frame", "--task", "MoveBlockToOtherGrid",
                                      "--out", str(tmp_path / "x.gif")], "seed", "--seed")


# ----------------------------------------------------------------------------- failure_traces.py
@pytest.fixture
def no_traces(monkeypatch):
    def traced(*a, **kw):
        raise Started(a[3] if len(a) > 3 else kw.get("cue_lag"))
    monkeypatch.setattr(failure_traces, "traced_episode", traced)


def test_traces_run_at_the_trained_cue_lag_by_default(tmp_path, no_traces):
    cfg = saved_run(tmp_path, cue_lag=4)
    with pytest.raises(Started) as started:
        failure_traces.main([os.path.join(cfg.out, "frame"), "--episodes", "1"])
    assert started.value.args == (4,)


@pytest.mark.parametrize("argv, needles", [
    (["--n-action-steps", "99"], ["--n-action-steps 99", "chunk of 8", "[1, 8]"]),
    (["--n-action-steps", "0"], ["--n-action-steps", "'0'"]),
    (["--num-inference-steps", "0", "-1"], ["--num-inference-steps", "'0'"]),
    (["--episodes", "0"], ["--episodes", "'0'", ">= 1"]),
    (["--task", "CookAndReturn"], ["not on CookAndReturn"]),
    (["--cue-lag", "8"], ["cue lag 8", "trained on MoveBlockToOtherGrid at cue lag 1"]),
    (["--task", "HandOverRoller", "--allow-untrained"], ["6 action values", "trained for 3"]),
])
def test_impossible_or_untrained_trace_settings_are_refused(tmp_path, no_traces, capsys, argv, needles):
    cfg = saved_run(tmp_path)
    refused(capsys, failure_traces.main, [os.path.join(cfg.out, "frame")] + argv, *needles)


# ----------------------------------------------------------------------------- hold_traces.py
def test_a_missing_runs_folder_is_refused_before_any_expert_episode(monkeypatch, capsys):
    def expert(*a, **kw):
        raise Started()
    monkeypatch.setattr(hold_traces, "expert_episode", expert)
    refused(capsys, hold_traces.main, ["--runs", "/nonexistent/runs", "--episodes", "1"], "/nonexistent/runs")


def test_the_hold_table_goes_under_runs_unless_out_names_a_file(monkeypatch, tmp_path):
    seen = []

    def check_output(path, formats, flag="--out"):
        seen.append(path)
        raise Started()
    monkeypatch.setattr(hold_traces.cli_checks, "check_output", check_output)
    with pytest.raises(Started):
        hold_traces.main(["--runs", str(tmp_path), "--seed", "11"])
    assert seen == [os.path.join(ROOT, "runs", "hold_traces", "hold_traces_seed11.md")]


# ----------------------------------------------------------------------------- window_coverage.py
def test_an_output_format_matplotlib_cannot_write_is_refused_before_the_computation(monkeypatch, capsys, tmp_path):
    def episodes(*a, **kw):
        raise Started()
    monkeypatch.setattr(window_coverage, "layout_episodes", episodes)
    refused(capsys, window_coverage.main, ["--out", str(tmp_path / "w.txt"), "--layouts", "1"], "format 'txt'", ".png")


# ----------------------------------------------------------------------------- the envs
def test_an_unknown_reset_option_and_a_cue_lag_option_are_refused():
    env = toy_env.make_env("MoveBlockToOtherGrid")
    with pytest.raises(ValueError, match=r"reset options 'cue_lag'.*make_env\(task, cue_lag=L\)"):
        env.reset(seed=0, options={"cue_lag": 5})
    with pytest.raises(ValueError, match=r"reset options 'colour' on MoveBlockOutAndBack; accepted: None"):
        toy_env.make_env("MoveBlockOutAndBack").reset(seed=0, options={"colour": 1})
    env.reset(seed=0, options={"start_place": 1})  # the task's own option still works


def test_a_step_after_truncation_or_success_is_refused():
    env = toy_env.make_env("MoveBlockToOtherGrid")
    env.reset(seed=0)
    truncated = False
    while not truncated:
        _, _, terminated, truncated, _ = env.step(np.zeros(3))
        assert not terminated
    with pytest.raises(RuntimeError, match=r"truncated at step 70, the step limit\); accepted: reset\(\)"):
        env.step(np.zeros(3))
    env.reset(seed=0)
    while not env.step(toy_env.expert_action(env))[2]:
        pass
    with pytest.raises(RuntimeError, match="success"):
        env.step(toy_env.expert_action(env))
    env.reset(seed=0)
    env.step(np.zeros(3))  # a reset starts the next episode


# ----------------------------------------------------------------------------- train_toy.py
@pytest.fixture
def no_training(monkeypatch):
    def work(*a, **kw):
        raise Started()
    monkeypatch.setattr(tt, "_run_in_folder", work)


@pytest.mark.parametrize("flag, value, needles", [
    ("--tasks", ",", ["empty item"]),
    ("--tasks", "default,bimanual", ["'default' alone", "families (back_and_forth, bimanual"]),
    ("--tasks", "Nope", ["unknown task 'Nope'", "families"]),
    ("--policies", "frame,frame", ["frame more than once"]),
    ("--seed", "-1", ["--seed", "[0, 999]"]),
])
def test_bad_task_and_policy_lists_are_refused_at_parse_time(tmp_path, no_training, capsys, flag, value, needles):
    refused(capsys, tt.main, ["--out", str(tmp_path / "run"), flag, value], *needles)


def test_a_fresh_run_into_an_unfinished_run_of_its_settings_keeps_its_checkpoints(tmp_path, no_training, capsys):
    cfg = saved_run(tmp_path, finished=False)
    ckpt = os.path.join(cfg.out, "frame", "checkpoint.pt")
    open(ckpt, "wb").write(b"kept")
    model = [f"--{k.replace('_', '-')}={v}" for k, v in SMALL.items()]
    refused(capsys, tt.main, ["--tasks", cfg.tasks, "--policies", "frame", "--out", cfg.out] + model,
            "unfinished run", "--resume")
    assert open(ckpt, "rb").read() == b"kept"
    with pytest.raises(Started):  # --resume goes on
        tt.main(["--tasks", cfg.tasks, "--policies", "frame", "--out", cfg.out, "--resume"] + model)


def test_the_default_run_folder_lies_in_the_project_whatever_the_current_folder(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(tt, "run", lambda cfg: seen.append(cfg.out))
    monkeypatch.chdir(tmp_path)
    tt.main([])
    assert seen == [os.path.join(ROOT, "runs", "default")]


# ----------------------------------------------------------------------------- plumbing
def test_a_killed_writers_temporary_file_is_removed_by_the_next_write(tmp_path):
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    stale = tmp_path / f".tmp-{child.pid}-abc"
    stale.write_bytes(b"")
    live = tmp_path / f".tmp-{os.getppid()}-abc"  # a writer that still runs keeps its file
    live.write_bytes(b"")
    run_utils.write_json(str(tmp_path / "table.json"), [1])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, "table.json"])


def test_a_bug_keeps_its_traceback_and_a_user_error_is_one_line(capsys):
    def bug(argv):
        raise RuntimeError("a bug")
    with pytest.raises(RuntimeError, match="a bug"):
        cli_checks.command(bug)([])

    def user(argv):
        raise cli_checks.UsageError("x=1; accepted:\n  2")
    with pytest.raises(SystemExit) as exit_info:
        cli_checks.command(user)([])
    assert exit_info.value.code == 2 and capsys.readouterr().err == "error: x=1; accepted: 2\n"


def test_the_filmstrip_command_refuses_a_bad_cue_lag_in_one_line(capsys, tmp_path):
    refused(capsys, toy_env.main, ["--cue-lag", "-3", "--out", str(tmp_path / "s.png")], "--cue-lag", "'-3'")
    refused(capsys, toy_env.main, ["--cue-lag", "x", "--out", str(tmp_path / "s.png")], "--cue-lag", "'x'")


# ----------------------------------------------------------------------------- fuzz
BAD_INT = ["abc", "1.5", "", "0x10", "1e400", "-99999999999"]
BAD_FLOAT = ["abc", "", "nan", "inf", "-inf"]
BAD_TASKS = [",", "Nope", "default,Nope", " , "]


def command_lines(tmp_path):
    """Per command: (main, the argv before the fuzzed flag, {flag: bad values})."""
    run = saved_run(tmp_path)
    policy = os.path.join(run.out, "frame")
    gif, png = str(tmp_path / "x.gif"), str(tmp_path / "x.png")
    pos_ints = {f: BAD_INT + ["-3", "0"] for f in ("--episodes", "--threads")}
    return {
        "train_toy": (tt.main, ["--out", str(tmp_path / "fresh")], train_toy_flags()),
        "evaluation": (evaluation.main, [run.out, "--policies", "frame", "--out", gif], {
            "--fps": BAD_INT + ["0", "-3", "51"], "--seed": BAD_INT + ["-1"], "--cue-lag": BAD_INT + ["-1", "101"],
            "--task": ["Nope", ""], "--policies": [",", "frame,frame", "nope"], "--out": [str(tmp_path), png]}),
        "toy_env": (toy_env.main, ["--out", png], {
            "--seed": BAD_INT + ["-1"], "--every": BAD_INT + ["0"], "--size": BAD_INT + ["8", "5000"],
            "--cue-lag": BAD_INT + ["0", "101", "-3"], "--task": ["Nope"], "--out": [str(tmp_path / "x.txt")]}),
        "failure_traces": (failure_traces.main, [policy], {
            **pos_ints, "--seed": BAD_INT + ["-1", "1000"], "--cue-lag": BAD_INT + ["-1", "101"],
            "--num-inference-steps": BAD_INT + ["0"], "--n-action-steps": BAD_INT + ["0", "9"],
            "--show": BAD_INT + ["-1"], "--task": ["Nope", "HandOverRoller"]}),
        "hold_traces": (hold_traces.main, ["--runs", str(tmp_path)], {
            **pos_ints, "--seed": BAD_INT + ["-1", "1000"], "--runs": [str(tmp_path / "none")],
            "--out": [str(tmp_path / "t.txt"), str(tmp_path)]}),
        "window_coverage": (window_coverage.main, [], {
            "--layouts": BAD_INT + ["0"], "--tasks": BAD_TASKS, "--out": [str(tmp_path / "w.txt"), str(tmp_path)]}),
        "aliasing_ceiling": (aliasing_ceiling.main, [], {
            "--episodes": BAD_INT + ["0"], "--n-action-steps": BAD_INT + ["0"], "--seed": BAD_INT + ["-1", "1000"],
            "--tasks": BAD_TASKS}),
        "bench_env": (bench_env.main, [], {
            "--steps": BAD_INT + ["0"], "--size": BAD_INT + ["8"], "--repeats": BAD_INT + ["0"], "--tasks": BAD_TASKS}),
        "bench_eval": (bench_eval.main, [policy], {
            **pos_ints, "--seed": BAD_INT + ["-1"], "--model-samples": BAD_INT + ["-1"], "--task": ["Nope", "CookAndReturn"],
            "--cue-lag": BAD_INT + ["101", "5"]}),
        "bench_model": (bench_model.main, [], {"--calls": BAD_INT + ["0"], "--threads": BAD_INT + ["0"]}),
        "history_learnability": (history_learnability.main, [], {
            "--episodes": BAD_INT + ["1"], "--held-out": BAD_INT + ["0", "200"], "--steps": BAD_INT + ["0"],
            "--k": BAD_INT + ["0"], "--lr": BAD_FLOAT + ["0", "-1"], "--seed": BAD_INT + ["-1"],
            "--threads": BAD_INT + ["0"], "--runs": ["nope"]}),
        "probe_history": (probe_history.main, [run.out], {
            "--threads": BAD_INT + ["0"], "--json": [str(tmp_path / "p.txt"), str(tmp_path)]}),
        "paper_tables": (paper_tables.main, ["--render", "--out", str(tmp_path / "tables")], {
            "--seeds": BAD_INT + ["-5"], "--threads": BAD_INT + ["-3"], "--workers": BAD_INT + ["0"],
            "--steps": BAD_INT + ["0"], "--episodes": BAD_INT + ["0"], "--tables": ["nope"], "--rows": ["nope"],
            "--groups": ["nope"], "--engine": ["nope"], "--scheduler": ["tcp://127.0.0.1:1"]}),
        "suite_cost": (suite_cost.main, [], {"--seeds": BAD_INT + ["-1"], "--workers": BAD_INT + ["0"],
                                             "--tables": ["nope"]}),
        "vggt_memory": (vggt_memory.main, [], {
            "--frames": BAD_INT + ["0"], "--side": BAD_INT + ["15", "0"], "--threads": BAD_INT + ["0"]}),
    }


def train_toy_flags() -> dict:
    """Every flag of train_toy.py with bad values of its type (and out-of-range ones for the
    ranges TrainConfig.validate checks)."""
    ranges = {"--steps": ["0"], "--batch-size": ["0"], "--eval-every": ["0"], "--model-samples": ["0"],
              "--cue-lag": ["-1", "101"], "--eval-episodes": ["-1"], "--threads": ["-1"], "--warmup-steps": ["-1"],
              "--minutes": ["-1", "nan"], "--lr": ["0", "inf"], "--decay-start": ["2"], "--demo-perturb": ["1"],
              "--grad-clip": ["0"], "--n-demos": ["3"], "--n-action-steps": ["8"], "--history-ablation": ["nope"]}
    flags = {}
    for action in tt.build_parser()._actions:
        flag = action.option_strings[-1] if action.option_strings else None
        if flag is None or action.type is None and not ranges.get(flag):
            continue
        bad = {int: BAD_INT, float: ["abc", ""]}.get(action.type, [])
        if flag == "--tasks":
            bad = BAD_TASKS
        elif flag == "--policies":
            bad = [",", "frame,frame", "nope"]
        elif action.type is not None and action.type not in (int, float, str) and not bad:
            bad = ["abc", ""]  # the seed's range, JSON objects
        flags[flag] = bad + ranges.get(flag, [])
    return flags


def test_fuzz_every_command_line_refuses_bad_flags_in_one_line(tmp_path, monkeypatch, capsys):
    """Random bad values of every flag of every command: exit status 2, one line naming the
    flag or value, never a traceback, and no work started."""
    def started(*a, **kw):
        raise AssertionError(f"a bad value was accepted and the work started ({a[:1]})")
    for module, name in ((tt, "_run_in_folder"), (failure_traces, "traced_episode"), (evaluation, "run_episode"),
                         (hold_traces, "expert_episode"), (window_coverage, "layout_episodes"),
                         (aliasing_ceiling, "uncommitted_episode"), (bench_env, "steps_per_second"),
                         (bench_model, "worker"), (vggt_memory, "run_child"), (toy_env, "draw_filmstrip"),
                         (history_learnability.toy_env, "collect_demos"), (probe_history.toy_env, "collect_demos"),
                         (paper_tables.keys, "measure"), (paper_tables.jobs, "run_units"), (suite_cost, "job_parts")):
        monkeypatch.setattr(module, name, started)
    monkeypatch.setattr(bench_eval.evaluation, "run_episodes", started)
    rng = random.Random(0)
    seen = 0
    for command, (main, base, flags) in command_lines(tmp_path).items():
        for flag, values in flags.items():
            for value in rng.sample(values, min(3, len(values))):
                line = refused(capsys, main, base + [f"{flag}={value}"])
                assert flag in line or (value.strip() and value in line) or flag.lstrip("-").replace("-", "_") in line, \
                    (command, flag, value, line)
                seen += 1
    assert seen > 200

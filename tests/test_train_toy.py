"""Fast end-to-end checks of train_toy.py: a tiny run writes a valid results file, resume
after an interruption ends where an uninterrupted run ends, and bad flags are refused."""
import dataclasses
import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

import train_toy as tt

RESULT_KEYS = {"policy", "task", "success_rate", "success_ci", "n_episodes", "icc_l2_mean",
               "icc_l2_p90", "icc_l2_std", "p_switch_rollout", "p_switch_model",
               "p_switch_theory", "train_seconds", "eval_seconds", "seed", "history_ablation",
               "config"}


def tiny(tmp_path, **kw):
    base = dict(tasks="MoveBlockToOtherGrid", policies="frame,intent", steps=6, eval_every=3,
                n_demos=10, eval_episodes=2, batch_size=8, warmup_steps=2,
                model_samples=4, context_pretrain_steps=5, out=str(tmp_path / "run"), figures=False)
    base.update(kw)
    return tt.TrainConfig(**base)


@pytest.fixture(autouse=True)
def _small_pretraining(monkeypatch):
    """The geometry pretraining takes ~30 s at full length; a few steps prove the plumbing."""
    real = tt.pretrain_history_encoder

    def short(*args, **kwargs):
        return real(*args, **{**kwargs, "frame_steps": 5, "window_steps": 5})

    monkeypatch.setattr(tt, "pretrain_history_encoder", short)


def test_tiny_run_writes_a_valid_results_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = tiny(tmp_path)
    records = tt.run(cfg)
    path = os.path.join(cfg.out, "results.json")
    with open(path) as f:
        text = f.read()
    assert "NaN" not in text  # strict JSON: metrics without samples are null
    saved = json.loads(text)
    assert len(saved) == len(records) == 2  # (frame, intent) x one task
    for rec in saved:
        assert RESULT_KEYS <= set(rec)
        assert rec["n_episodes"] == 2 and 0.0 <= rec["success_rate"] <= 1.0
        lo, hi = rec["success_ci"]
        assert 0.0 <= lo <= rec["success_rate"] <= hi <= 1.0
        assert rec["p_switch_theory"] in (None, 0.5)  # M = 2, or no in-window pair
    assert {r["policy"] for r in saved} == {"frame", "intent"}
    # the saved policies load back and evaluate (--eval-only)
    again = tt.run(tiny(tmp_path, eval_only=True, history_ablation="shuffle"))
    assert os.path.exists(os.path.join(cfg.out, "results_shuffle.json"))
    assert all(r["history_ablation"] == "shuffle" for r in again)


@pytest.mark.parametrize("variant,saved_at", [("intent", 5), ("memory", 3)])
def test_resume_ends_where_an_uninterrupted_run_ends(tmp_path, monkeypatch, variant, saved_at):
    """Ctrl-C at step 5 of 8 (checkpoints every 3), then --resume. A bank of q_psi's entries is
    rebuilt every 3 steps from q_psi as it then is, so that row keeps the checkpoint of step 3:
    resuming at 5 would rebuild its banks from step 5's q_psi."""
    monkeypatch.chdir(tmp_path)
    torch.set_num_threads(1)
    demos = tt.load_demos(["IntentVLAMini/MoveBlockToOtherGrid-v0"], tiny(tmp_path))
    straight = tiny(tmp_path, out=str(tmp_path / "a"), steps=8)
    p1, log1 = tt.train_policy(variant, straight, demos)
    broken = tiny(tmp_path, out=str(tmp_path / "b"), steps=8)
    with pytest.raises(KeyboardInterrupt):
        tt.train_policy(variant, broken, demos, interrupt_at=5)
    assert tt.load_checkpoint(os.path.join(broken.out, variant, "checkpoint.pt"))["step"] == saved_at
    resumed = tiny(tmp_path, out=str(tmp_path / "b"), steps=8, resume=True)
    p2, log2 = tt.train_policy(variant, resumed, demos)
    for (k, a), (_, b) in zip(p1.state_dict().items(), p2.state_dict().items()):
        torch.testing.assert_close(a, b, msg=k)
    assert log1["held_out_loss"] == pytest.approx(log2["held_out_loss"])


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")  # the garbage bytes' header
def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(b"\x80\x04garbage")
    with pytest.raises(ValueError, match="damaged|not a readable checkpoint"):
        tt.load_checkpoint(str(path))


@pytest.mark.parametrize("flags,message", [
    (["--policies", "frame,bogus"], "'bogus' in 'frame,bogus'; accepted"),
    (["--tasks", "Nope"], "unknown task 'Nope'"),
    (["--history-ablation", "erase"], "history_ablation='erase'; accepted"),
    (["--steps", "0"], "steps=0; accepted"),
])
def test_bad_flags_are_refused_with_the_accepted_values(flags, message, capsys):
    with pytest.raises(SystemExit):
        tt.main(flags + ["--out", "/nonexistent/never-written"])
    assert message in capsys.readouterr().err


def test_lr_schedule_warms_up_holds_then_decays():
    cfg = tt.TrainConfig(steps=100, warmup_steps=10, decay_start=0.7)
    assert tt.lr_factor(0.0, 0, cfg) == pytest.approx(0.1)
    assert tt.lr_factor(0.5, 50, cfg) == 1.0
    assert tt.lr_factor(1.0, 100, cfg) == pytest.approx(0.1)
    assert 0.1 < tt.lr_factor(0.85, 85, cfg) < 1.0


def test_task_selection():
    assert tt.TrainConfig(tasks="crossing_path").task_ids() == [
        "IntentVLAMini/MoveBlockToOtherGrid-v0", "IntentVLAMini/MoveBlockToOppositeGrid-v0"]
    one_gripper = "back_and_forth,crossing_path,multi_goal"
    assert len(tt.TrainConfig(tasks=one_gripper).task_ids()) == len(tt.toy_env.TASKS) - 2
    assert tt.TrainConfig(tasks="CookAndReturn").task_ids() == [
        "IntentVLAMini/CookAndReturn-v0"]
    assert np.all([t in tt.toy_env.TASKS for t in tt.TrainConfig().task_ids()])


def test_measuring_model_samples_does_not_change_the_rollout(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = tiny(tmp_path, steps=2)
    demos = tt.load_demos(["IntentVLAMini/MoveBlockToOtherGrid-v0"], cfg)
    policy, _ = tt.train_policy("frame", cfg, demos)
    policy.eval()
    seed = tt.toy_env.episode_seeds(0, 1, "eval")[0]
    runs = []
    for n in (0, 4):
        torch.manual_seed(seed)
        runs.append(tt.evaluation.run_episode(policy, "MoveBlockToOtherGrid", seed, model_samples=n))
    assert runs[0]["steps"] == runs[1]["steps"] and runs[0]["icc"] == runs[1]["icc"]
    assert runs[0]["switches"] == runs[1]["switches"]


def test_resume_refuses_other_settings_and_r_must_be_below_h(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    demos = tt.load_demos(["IntentVLAMini/MoveBlockToOtherGrid-v0"], tiny(tmp_path))
    tt.train_policy("frame", tiny(tmp_path, steps=3), demos)
    with pytest.raises(ValueError, match=r"--resume with other training settings.*'lr'"):
        tt.train_policy("frame", tiny(tmp_path, steps=3, lr=0.5, resume=True), demos)
    with pytest.raises(ValueError, match="n_action_steps=8; accepted: 1 <= r < chunk_size = 8"):
        cfg = tiny(tmp_path)
        dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, n_action_steps=8)).validate()


def test_torchrun_two_processes_give_the_one_process_loss_curve(tmp_path):
    """DDP on gloo with two CPU processes against one process, same global batch: each rank
    trains on a strided half of one global batch and one draw of flow noise, so the curves
    agree up to float summation order (stated tolerance: 1e-4 relative)."""
    args = ["train_toy.py", "--tasks", "MoveBlockToOtherGrid", "--policies", "frame",
            "--steps", "30", "--batch-size", "16", "--n-demos", "10", "--eval-episodes", "0",
            "--eval-every", "10", "--context-pretrain-steps", "5", "--no-figures", "--threads", "1"]
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    logs = {}
    for name, launcher in (("one", []), ("two", ["-m", "torch.distributed.run", "--standalone",
                                                "--nproc-per-node", "2"])):
        out = tmp_path / name
        done = subprocess.run([sys.executable, *launcher, *args, "--out", str(out)], cwd=root,
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        with open(out / "frame" / "train_log.json") as f:
            logs[name] = json.load(f)
    for key in ("held_out_loss", "loss"):
        np.testing.assert_allclose(logs["two"][key], logs["one"][key], rtol=1e-4, err_msg=key)
    assert logs["one"]["step"] == logs["two"]["step"] == [10, 20, 30]


def test_ctrl_c_stops_at_a_step_boundary_and_the_checkpoint_resumes(tmp_path, monkeypatch):
    """A real SIGINT in the middle of step 3: the step completes, the checkpoint says step 3,
    and resuming from it ends with the weights of an uninterrupted run."""
    monkeypatch.chdir(tmp_path)
    torch.set_num_threads(1)
    cfg = tiny(tmp_path, policies="frame", steps=6)
    demos = tt.load_demos(cfg.task_ids(), cfg)
    full, _ = tt.train_policy("frame", dataclasses.replace(cfg, out=str(tmp_path / "full")), demos)
    real, calls = tt.DemoBatches.sample, []

    def sample_then_ctrl_c(self, gen):
        calls.append(1)
        if len(calls) == 3:
            signal.raise_signal(signal.SIGINT)  # as if the user pressed Ctrl-C right now
        return real(self, gen)

    monkeypatch.setattr(tt.DemoBatches, "sample", sample_then_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        tt.train_policy("frame", cfg, demos)
    assert tt.load_checkpoint(os.path.join(cfg.out, "frame", "checkpoint.pt"))["step"] == 3
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handler restored
    monkeypatch.setattr(tt.DemoBatches, "sample", real)
    resumed, _ = tt.train_policy("frame", dataclasses.replace(cfg, resume=True), demos)
    for k, v in full.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[k], v, msg=k)


def test_tiny_bimanual_run_trains_and_evaluates_six_value_policies(tmp_path, monkeypatch):
    """One policy per action space: a bimanual run's policies act with 6 values and read 6
    proprio values, and a tiny run of both variants trains and evaluates end to end."""
    monkeypatch.chdir(tmp_path)
    cfg = tiny(tmp_path, tasks="HandOverRoller", steps=3, eval_every=3)
    model = cfg.model_config("intent")
    assert (model.action_dim, model.proprio_dim, model.geometry_dim) == (6, 6, tt.toy_env.BIMANUAL_GEOMETRY_DIM)
    records = tt.run(cfg)
    assert {r["policy"] for r in records} == {"frame", "intent"}
    assert all(r["n_episodes"] == 2 and 0.0 <= r["success_rate"] <= 1.0 for r in records)


def test_a_run_mixing_action_sizes_is_refused():
    cfg = tt.TrainConfig(tasks="MoveBlockToOtherGrid,HandOverRoller")
    with pytest.raises(ValueError, match=r"different action sizes.*MoveBlockToOtherGrid: 3, HandOverRoller: 6"):
        cfg.validate()

"""Runs that cannot be silently corrupted: every edge of a run where a mistake used to pass
silently or fail late now fails early and clearly (one test per kind of mistake)."""
import json
import os
import stat
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch

import intentvla_mini as ivm
import intentvla_policy as ivp
import run_utils
import toy_env
import train_toy as tt

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "notebooks"))
import lesson_helpers as lh  # noqa: E402


def tiny(tmp_path, **kw):
    base = dict(tasks="MoveBlockToOtherGrid", policies="frame", steps=4, eval_every=2, n_demos=10,
                eval_episodes=1, batch_size=8, warmup_steps=1, model_samples=2, context_pretrain_steps=2,
                history_pretrain_frame_steps=2, history_pretrain_window_steps=2,
                out=str(tmp_path / "run"), figures=False)
    base.update(kw)
    return tt.TrainConfig(**base)


def tiny_policy(variant="frame"):
    torch.manual_seed(0)
    return ivp.IntentVLAPolicy(ivm.IntentVLAConfig(variant=variant, d_model=32, history_dim=32, n_heads=2,
                                                   n_context_layers=1, n_dit_layers=2, history_k=4,
                                                   instructions=tt.TOY_INSTRUCTIONS))


def obs(image=None, proprio=None, **extra):
    env = toy_env.make_env("MoveBlockToOtherGrid")
    o, _ = env.reset(seed=0)
    o = {**o, **extra}
    if image is not None:
        o["image"] = image
    if proprio is not None:
        o["proprio"] = proprio
    return o


# ----------------------------------------------------------------------------- 1. one run per folder
def test_a_second_run_into_a_locked_folder_is_refused_and_a_stale_lock_taken_over(tmp_path):
    folder = tmp_path / "run"
    with run_utils.RunLock(str(folder)):
        with pytest.raises(ValueError, match=r"in use by process \d+ .*another --out"):
            run_utils.RunLock(str(folder)).acquire()
    assert not (folder / run_utils.LOCK_FILE).exists()  # released on exit
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (folder / run_utils.LOCK_FILE).write_text(dead.stdout.strip())  # a killed run's lock
    assert run_utils.RunLock(str(folder)).busy() is None  # its owner is gone
    parent = os.getppid()
    (folder / run_utils.LOCK_FILE).write_text(f"{parent} {run_utils.process_start(parent)}")
    assert run_utils.RunLock(str(folder)).busy() == parent  # another live process holds it
    for stale in (str(parent), f"{parent} 1"):  # no start time, or another: a reused pid, no owner
        (folder / run_utils.LOCK_FILE).write_text(stale)
        assert run_utils.RunLock(str(folder)).busy() is None
    (folder / run_utils.LOCK_FILE).write_text(dead.stdout.strip())
    with pytest.warns(UserWarning, match="stale lock"):
        with run_utils.RunLock(str(folder)):
            assert (folder / run_utils.LOCK_FILE).read_text().split() == [str(os.getpid()),
                                                                          run_utils.process_start(os.getpid())]
            assert run_utils.RunLock(str(folder)).busy() is None  # this process's own lock


def test_the_job_refuses_a_folder_another_run_holds_before_any_work(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(tt, "load_demos", lambda *a, **k: calls.append(1))
    with run_utils.RunLock(str(tmp_path / "run")):
        with pytest.raises(ValueError, match="in use by process"):
            tt.run(tiny(tmp_path))
    assert not calls


def test_a_run_with_other_settings_into_a_finished_folder_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tt.run(tiny(tmp_path))
    assert tt.run_folder_mismatch(tiny(tmp_path)) == ""
    with pytest.raises(ValueError, match=r"made with other settings .*'lr'"):
        tt.run(tiny(tmp_path, lr=0.5))
    with pytest.raises(ValueError, match=r"made with other settings .*'lr'"):
        tt.run(tiny(tmp_path, lr=0.5, eval_only=True))
    assert "lr" in tt.run_folder_mismatch(tiny(tmp_path, lr=0.5))


# ----------------------------------------------------------------------------- 2. the demo cache
@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_a_damaged_demo_cache_is_rebuilt_with_a_warning(tmp_path, damage):
    path = tmp_path / "demos.npz"
    demos = toy_env.collect_demos("MoveBlockToOtherGrid", 2, seed=0, image_size=32, path=path)
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    else:
        data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.warns(UserWarning, match="damaged"):
        again = toy_env.collect_demos("MoveBlockToOtherGrid", 2, seed=0, image_size=32, path=path)
    np.testing.assert_array_equal(again.images, demos.images)
    assert toy_env.Demos.load(path).cache_key == demos.cache_key  # and written anew


def test_loading_a_npy_as_demos_says_what_it_is(tmp_path):
    np.save(tmp_path / "x.npy", np.zeros(3))
    with pytest.raises(ValueError, match="not a demo file"):
        toy_env.Demos.load(tmp_path / "x.npy")


# ----------------------------------------------------------------------------- 3. divergence
def test_a_diverged_training_stops_at_once_naming_the_step(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = tiny(tmp_path, lr=1e4, steps=20, eval_every=1)
    with pytest.raises(tt.TrainingDiverged, match=r"step \d+: .*not finite.*--lr 10000"):
        tt.run(cfg)
    ckpt = os.path.join(cfg.out, "frame", "checkpoint.pt")
    if os.path.exists(ckpt):  # the last checkpoint kept is a good one
        state = tt.load_checkpoint(ckpt)
        assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())
    assert not os.path.exists(os.path.join(cfg.out, "frame", ivp.WEIGHTS_FILE))


# ----------------------------------------------------------------------------- 4. unwritable folders
@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_refused_before_any_work(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    with pytest.raises(ValueError, match="cannot write"):
        tt.run(tiny(tmp_path, out=str(folder)))


def test_an_unwritable_folder_is_refused_before_any_work(tmp_path, monkeypatch):
    """As root a read-only mode does not stop writes, so the check's own probe is made to fail."""
    def refuse(path, write):
        raise PermissionError(13, "Permission denied", path)

    monkeypatch.setattr(run_utils, "_probe_write", refuse)
    calls = []
    monkeypatch.setattr(tt, "load_demos", lambda *a, **k: calls.append(1))
    with pytest.raises(ValueError, match="cannot write"):
        tt.run(tiny(tmp_path))
    with pytest.raises(ValueError, match="cannot write"):
        tt.run(tiny(tmp_path, eval_only=True))
    assert not calls


def test_eval_only_on_an_empty_folder_is_a_clear_error_and_creates_nothing(tmp_path):
    folder = tmp_path / "nothing"
    with pytest.raises(ValueError, match="holds no finished run"):
        tt.run(tiny(tmp_path, out=str(folder), eval_only=True))
    assert not folder.exists()


# ----------------------------------------------------------------------------- 5. input ranges
def test_out_of_range_inputs_are_refused_at_select_action():
    policy = tiny_policy()
    image = obs()["image"]
    with pytest.raises(ValueError, match=r"\[0, 1\].*divide by 255"):
        policy.select_action(obs(image=torch.as_tensor(image).permute(2, 0, 1).float()))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        policy.select_action(obs(image=np.full((3, 48, 48), -1e6, np.float32)))
    with pytest.raises(ValueError, match="proprio.*within"):
        policy.select_action(obs(proprio=np.array([1e20, 0, 0], np.float32)))
    with pytest.raises(ValueError, match="instruction.*a string"):
        policy.select_action(obs(instruction=None))
    assert policy.select_action(obs()).shape == (3,)  # good input still works
    batch = {"image": np.zeros((2, 3, 48, 48), np.float32) + 2.0, "proprio": np.zeros((2, 3)),
             "actions": np.zeros((2, 8, 3))}
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        policy.compute_loss(batch)


def test_non_finite_config_values_are_refused():
    with pytest.raises(ValueError, match="gate_init=nan; accepted: a finite number"):
        ivm.IntentVLAConfig(gate_init=float("nan"))
    with pytest.raises(ValueError, match="flow_beta_alpha=nan; accepted: a finite number"):
        ivm.IntentVLAConfig(flow_beta_alpha=float("nan"))


# ----------------------------------------------------------------------------- 6. checkpoints
def test_a_flipped_byte_or_nan_weights_are_refused(tmp_path):
    policy = tiny_policy()
    policy.save_pretrained(tmp_path / "p")
    path = tmp_path / "p" / ivp.WEIGHTS_FILE
    good = path.read_bytes()
    with zipfile.ZipFile(path) as z:  # flip a byte inside the largest stored tensor
        info = max(z.infolist(), key=lambda i: i.file_size)
    data = bytearray(good)
    name_len, extra_len = np.frombuffer(bytes(data[info.header_offset + 26: info.header_offset + 30]), "<u2")
    data[info.header_offset + 30 + int(name_len) + int(extra_len) + info.file_size // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=f"{ivp.WEIGHTS_FILE}: damaged"):
        ivp.IntentVLAPolicy.from_pretrained(tmp_path / "p")
    path.write_bytes(good)
    with torch.no_grad():
        next(policy.parameters()).fill_(float("nan"))
    policy.save_pretrained(tmp_path / "p")
    with pytest.raises(ValueError, match="NaN or inf"):
        ivp.IntentVLAPolicy.from_pretrained(tmp_path / "p")


def test_a_checkpoint_of_another_variant_or_an_impossible_step_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = tiny(tmp_path, policies="frame,intent", steps=2, eval_every=1)
    demos = tt.load_demos(cfg.task_ids(), cfg)
    tt.train_policy("frame", cfg, demos)
    tt.train_policy("intent", cfg, demos)
    frame_ckpt = os.path.join(cfg.out, "frame", "checkpoint.pt")
    intent_ckpt = os.path.join(cfg.out, "intent", "checkpoint.pt")
    os.replace(intent_ckpt, frame_ckpt)  # the wrong variant's checkpoint copied over
    resume = tiny(tmp_path, policies="frame,intent", steps=2, eval_every=1, resume=True)
    with pytest.raises(ValueError, match=r"checkpoint of the 'intent' policy; accepted: one of 'frame'"):
        tt.train_policy("frame", resume, demos)
    for bad in (-3, 99):
        state = tt.load_checkpoint(frame_ckpt)
        state.update(step=bad, variant="frame")
        torch.save(state, frame_ckpt)
        with pytest.raises(ValueError, match=f"step {bad}; accepted: 0 <= step <= 2"):
            tt.train_policy("frame", resume, demos)


# ----------------------------------------------------------------------------- 7. smaller ones
def test_the_expert_and_chunk_intent_before_reset_say_so():
    env = toy_env.make_env("MoveBlockOutAndBack")
    with pytest.raises(RuntimeError, match="reset"):
        toy_env.expert_action(env)
    with pytest.raises(RuntimeError, match="reset"):
        env.unwrapped.chunk_intent(np.zeros((4, 3)))


@pytest.mark.parametrize("start", [1.7, "1", True])
def test_start_place_must_be_an_integer(start):
    env = toy_env.make_env("MoveBlockToOtherGrid")
    with pytest.raises(ValueError, match="start_place=.*accepted: an integer"):
        env.reset(seed=0, options={"start_place": start})


def test_corrupt_json_files_are_named(tmp_path):
    path = tmp_path / "train_log.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match=f"{path}: not a readable JSON file"):
        run_utils.read_json(str(path))
    results = tmp_path / "results.json"
    results.write_text('{"a": 1}')
    with pytest.raises(ValueError, match=f"{results}: not a results file"):
        lh._results(str(results))


def test_written_files_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        run_utils.write_json(str(tmp_path / "a.json"), {"x": 1})
        tiny_policy().save_pretrained(tmp_path / "p")
        with run_utils.RunLock(str(tmp_path / "locked")):
            lock_mode = stat.S_IMODE(os.stat(tmp_path / "locked" / run_utils.LOCK_FILE).st_mode)
    finally:
        os.umask(old)
    assert lock_mode == 0o644
    for p in (tmp_path / "a.json", tmp_path / "p" / ivp.WEIGHTS_FILE, tmp_path / "p" / ivp.CONFIG_FILE):
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o644, p
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 1}

"""Tests of intentvla_mini.py and intentvla_policy.py: shapes, input checks, the paper's
equations, the history pathway, checkpoints and the train/inference agreement of the history
window.

Synthetic data only (a bright square moving on a dark 16 px frame), tiny configs, fixed seeds:
the whole file runs in well under two minutes on two CPU cores.
"""
import dataclasses
import json
import math
import os

import numpy as np
import pytest
import torch

import evaluation
import intentvla_mini as ivm
import intentvla_policy as ivp
import toy_env
import train_toy as tt

torch.set_num_threads(2)

INSTR = "push the block there and back"
TINY = dict(image_size=16, history_image_size=8, d_model=32, history_dim=32, n_heads=2,
            n_context_layers=1, n_dit_layers=2, mlp_ratio=2, history_k=4, history_mix_layers=1,
            chunk_size=4, n_action_steps=2, raw_k=2, raw_span=4, memory_length=3, context_keypoints=3,
            instructions=(INSTR,))


def tiny(variant="intent", **kw):
    return ivm.IntentVLAConfig(variant=variant, **{**TINY, **kw})


def frame_at(x: float, size: int = 16) -> np.ndarray:
    """A 3 px bright square at horizontal position x in [-1, 1] on a dark frame."""
    img = np.full((size, size, 3), 20, np.uint8)
    col = int(round((x + 1) / 2 * (size - 3)))
    img[6:9, col:col + 3] = (230, 60, 60)
    return img


def make_demos(n_episodes=2, T=10, size=16, seed=0):
    """Episodes of a square moving right (even episodes) or left (odd), intent = direction."""
    rng = np.random.default_rng(seed)
    cols = {k: [] for k in ("images", "proprio", "actions", "episode", "step", "intent", "geometry")}
    for e in range(n_episodes):
        xs = np.linspace(-0.8, 0.8, T) * (1 if e % 2 == 0 else -1)
        for t, x in enumerate(xs):
            cols["images"].append(frame_at(x, size))
            cols["proprio"].append([x, 0.1 * e, float(t % 2)])
            cols["actions"].append([np.clip(x + 0.2 * (1 if e % 2 == 0 else -1), -1, 1), rng.uniform(-1, 1),
                                    1.0 if t > T // 2 else -1.0])
            cols["episode"].append(e)
            cols["step"].append(t)
            cols["intent"].append(e % 2)
            cols["geometry"].append([x, 0.1 * e] + [0.0] * 11)
    demos = {k: np.asarray(v) for k, v in cols.items()}
    demos["images"] = demos["images"].astype(np.uint8)
    for k in ("proprio", "actions", "geometry"):
        demos[k] = demos[k].astype(np.float32)
    demos["instruction"] = INSTR
    return demos


def obs_of(demos, i):
    return {"image": demos["images"][i], "proprio": demos["proprio"][i], "intent": int(demos["intent"][i])}


def build(variant, demos=None, **kw):
    torch.manual_seed(0)
    policy = ivp.IntentVLAPolicy(tiny(variant, **kw))
    demos = make_demos() if demos is None else demos
    policy.set_normalization(tt.normalization_from_demos(demos["proprio"], demos["actions"]))
    if policy.model.history_encoder is not None:  # the default route: pretrained, then frozen
        tt.pretrain_history_encoder(policy, demos["images"], demos["geometry"], demos["episode"],
                                   demos["step"], frame_steps=2, window_steps=2, frame_batch=4, window_batch=4)
    return policy, tt.DemoBatches(policy, [demos], batch_size=4), demos


# ----------------------------------------------------------------------------- config checks
@pytest.mark.parametrize("kw, pattern", [
    (dict(variant="transformer"), r"variant='transformer'; accepted: \('frame'"),
    (dict(history_encoder="resnet"), r"history_encoder='resnet'; accepted: a registered name \('vggt_mini', 'cnn', "),
    (dict(history_window="random"), r"history_window='random'; accepted: \('last', 'uniform'"),
    (dict(history_k=0), r"history_k=0; accepted: an integer >= 1"),
    (dict(n_action_steps=9, chunk_size=8), r"n_action_steps=9; accepted: .*1 <= r <= chunk_size H = 8"),
    (dict(n_action_steps=0), r"n_action_steps=0; accepted"),
    (dict(image_size=50), r"image_size=50; accepted: a multiple of 8"),
    (dict(history_window="uniform", history_k=20, history_span=16), r"history_k=20; accepted: <= history_span"),
    (dict(variant="memory", memory_entries="history", freeze_history_encoder=False), r"freeze_history_encoder=False"),
    (dict(variant="memory", memory_entries="vlm"), r"memory_entries=.vlm.; accepted: \(.context., .history.\)"),
    (dict(intent_pool="max"), r"intent_pool='max'; accepted: \('mean', 'attention'\)"),
    (dict(history_frame_age=1), r"history_frame_age=1; accepted: True or False"),
    (dict(history_cue_target="yes"), r"history_cue_target='yes'; accepted: True or False"),
    (dict(variant="frame", intent_pool="sum"), r"intent_pool='sum'; accepted: \('mean', 'attention'\)"),
])
def test_config_rejects_bad_values(kw, pattern):
    with pytest.raises(ValueError, match=pattern):
        ivm.IntentVLAConfig(**kw)


def test_config_json_round_trip_and_unknown_fields():
    cfg = tiny("raw_uniform")
    assert ivm.IntentVLAConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match=r"unknown config fields \['colour'\]"):
        ivm.IntentVLAConfig.from_dict({**cfg.to_dict(), "colour": 1})


def test_defaults_are_cpu_sized():
    for variant in ivm.VARIANTS:
        p = ivp.IntentVLAPolicy(dataclasses.replace(tt.toy_model_config(), variant=variant))
        total = p.parameter_counts()["total"]
        assert 1e5 <= total <= 2e6, (variant, total)
        assert (p.config.chunk_size, p.config.n_action_steps, p.config.num_inference_steps) == (8, 4, 4)
    assert ivm.IntentVLAConfig().history_k == 16


def test_instructions_come_from_the_tasks():
    assert ivm.IntentVLAConfig().instructions == ()  # the model names no task
    with pytest.raises(ValueError, match=r"instructions=\(\); accepted: a non-empty list of non-empty strings"):
        ivp.IntentVLAPolicy(ivm.IntentVLAConfig())
    # the toy's default vocabulary, recorded in every run's settings: the first two families' tasks
    assert tt.TOY_INSTRUCTIONS == tuple(s.instruction for s in toy_env.TASKS.values()
                                        if s.family in ("back_and_forth", "crossing_path"))
    assert len(tt.TOY_INSTRUCTIONS) == 4 and tt.toy_model_config().instructions == tt.TOY_INSTRUCTIONS


# ----------------------------------------------------------------------------- windows
def test_window_rules_with_episode_start_padding():
    assert ivm.WindowSpec(4, "last").steps(2).tolist() == [[0, 0, 0, 1]]
    assert ivm.WindowSpec(4, "last").steps(10).tolist() == [[6, 7, 8, 9]]
    assert ivm.WindowSpec(4, "uniform", span=16).steps(20).tolist() == [[4, 9, 14, 19]]
    assert ivm.WindowSpec(3, "stride", stride=2).steps(10).tolist() == [[5, 7, 9]]
    assert ivm.WindowSpec(5, "current").steps(7).tolist() == [[7]]
    assert ivm.WindowSpec(2, "last", include_current=True).steps(5).tolist() == [[3, 4, 5]]
    episode = np.array([0, 0, 0, 1, 1])
    step = np.array([0, 1, 2, 0, 1])
    assert ivm.history_indices(episode, step, ivm.WindowSpec(2, "last")).tolist() == [[0, 0], [0, 0], [0, 1], [3, 3], [3, 3]]
    assert ivm.chunk_indices(episode, step, 3).tolist() == [[0, 1, 2], [1, 2, 2], [2, 2, 2], [3, 4, 4], [4, 4, 4]]
    with pytest.raises(ValueError, match="contiguous"):
        ivm.history_indices(np.array([0, 0, 1]), np.array([0, 2, 0]), ivm.WindowSpec(2))


@pytest.mark.parametrize("variant, window", [("intent", "last"), ("intent", "stride"),
                                             ("raw_uniform", "last"), ("memory", "last")])
def test_select_action_sees_the_training_history(variant, window):
    """At every step of an episode, the history select_action feeds the model equals the one
    DemoBatches builds for that dataset row: training and inference use one window rule."""
    policy, data, demos = build(variant, history_window=window)
    policy.reset()
    for t in range(10):
        frame = policy._observe([obs_of(demos, t)])[0]
        live, train = policy._inference_batch(frame, policy.rollout), data.batch(torch.tensor([t]))
        keys = [k for k in ("history_tokens", "history_images", "memory_tokens", "memory_age", "memory_mask") if k in train]
        assert keys
        for k in keys:
            torch.testing.assert_close(live[k].to(train[k].dtype), train[k], msg=f"{k} at t={t}")
        policy.select_action(obs_of(demos, t))


# ----------------------------------------------------------------------------- shapes and inputs
def test_spatial_softmax_finds_a_peak():
    maps = torch.full((1, 2, 5, 9), -30.0)
    maps[0, 0, 4, 0] = 30.0  # bottom-left pixel: x = -1, y = +1 (rows grow downward)
    maps[0, 1, 2, 4] = 30.0  # the centre
    xy = ivm.SpatialSoftmax()(maps).view(2, 2).T  # (maps, [x, y])
    torch.testing.assert_close(xy, torch.tensor([[-1.0, 1.0], [0.0, 0.0]]), atol=1e-4, rtol=0)


@pytest.mark.parametrize("variant", ivm.VARIANTS)
def test_shapes_every_variant(variant):
    policy, data, demos = build(variant)
    batch = data.batch(torch.arange(6))
    context, mask = policy.model.encode_context(policy.model_batch(batch))
    per_frame = 4 + 3  # (16 / 8)^2 patch tokens + 3 keypoint tokens
    n_ctx = per_frame * (1 + (2 if variant in ivm.RAW_VARIANTS else 0)) + len(INSTR.split()) + 1
    n_ctx += {"intent": 1, "oracle": 2}.get(variant, 0)  # e_t; the oracle's intent token too
    assert context.shape == (6, n_ctx, 32) and mask is None
    loss = policy.compute_loss(batch)
    assert loss.dim() == 0 and torch.isfinite(loss)
    assert policy.generate_chunks(batch, 3).shape == (6, 3, 4, 3)
    policy.reset()
    for t in range(5):
        a = policy.select_action(obs_of(demos, t))
        assert a.shape == (3,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
    chunks = policy.sample_chunks(obs_of(demos, 5), 7)
    assert chunks.shape == (7, 4, 3) and chunks.dtype == np.float32


@pytest.mark.parametrize("kw, n_ctx", [
    (dict(use_intent_token=False), 7 + 6 + 1),  # 4 patch + 3 keypoint, words, proprio; no e_t
    (dict(history_window="current"), 7 + 6 + 1 + 1),  # history encoder on o_t only
    (dict(history_window="uniform", history_k=2, history_span=4), 15),
    (dict(history_include_current=True, history_encoder="cnn"), 15),
    (dict(freeze_history_encoder=False), 15),  # jointly trained: fed raw window frames
    (dict(intent_pool="attention", history_frame_age=True), 15),
])
def test_intent_ablations_run(kw, n_ctx):
    policy, data, demos = build("intent", **kw)
    batch = data.batch(torch.arange(3))
    assert ("history_tokens" in batch) == policy.config.freeze_history_encoder
    assert policy.model.encode_context(policy.model_batch(batch))[0].shape == (3, n_ctx, 32)
    assert torch.isfinite(policy.compute_loss(batch))
    policy.reset()
    policy.select_action(obs_of(demos, 0))
    assert policy.sample_chunks(obs_of(demos, 1), 2).shape == (2, 4, 3)


def test_cached_history_tokens_equal_the_frames_path():
    """A frozen encoder gives the same loss from cached per-frame tokens as from the frames."""
    policy, data, _ = build("intent")
    batch = data.batch(torch.arange(5))
    frames = {k: v for k, v in batch.items() if k != "history_tokens"}
    frames["history_images"] = data.images[data.hist_idx[torch.arange(5)]]
    torch.manual_seed(1)
    a = policy.compute_loss(batch)
    torch.manual_seed(1)
    torch.testing.assert_close(policy.compute_loss(frames), a)


def test_instructions_of_different_lengths_are_padded_and_masked():
    policy, data, demos = build("intent", instructions=(INSTR, "push it"))
    assert policy.tokenizer.max_len == 6
    short = {**data.batch(torch.arange(3)), "instruction_ids": policy.tokenize(["push it"] * 3)}
    assert short["instruction_ids"][0].tolist()[2:] == [0, 0, 0, 0]
    context, mask = policy.model.encode_context(policy.model_batch(short))
    assert mask is not None and mask.shape == context.shape[:2] and int(mask.sum(1)[0]) == 4
    assert torch.isfinite(policy.compute_loss(short))
    with pytest.raises(ValueError, match="outside the vocabulary"):
        tt.DemoBatches(policy, [{**demos, "instruction": "lift the cup"}], 4)


def test_bad_inputs_raise_value_errors_naming_them():
    policy, data, demos = build("intent")
    batch = data.batch(torch.arange(4))
    with pytest.raises(ValueError, match=r"image: got uint8 shape \(4, 24, 24, 3\); accepted: .*\(N, 16, 16, 3\)"):
        policy.compute_loss({**batch, "image": np.zeros((4, 24, 24, 3), np.uint8)})
    with pytest.raises(ValueError, match=r"image: got uint8 shape \(4, 16, 16, 4\)"):
        policy.compute_loss({**batch, "image": np.zeros((4, 16, 16, 4), np.uint8)})
    with pytest.raises(ValueError, match=r"image: got float shape \(4, 1, 16, 16\)"):
        policy.compute_loss({**batch, "image": torch.zeros(4, 1, 16, 16)})
    nan_img = batch["image"].clone()
    nan_img[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="image: contains NaN"):
        policy.compute_loss({**batch, "image": nan_img})
    bad = batch["proprio"].clone()
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match="proprio: contains NaN"):
        policy.compute_loss({**batch, "proprio": bad})
    bad = batch["actions"].clone()
    bad[0, 1, 0] = float("inf")
    with pytest.raises(ValueError, match="actions: contains NaN or inf"):
        policy.compute_loss({**batch, "actions": bad})
    with pytest.raises(ValueError, match=r"actions: got shape \(4, 3, 3\); accepted: \(4, 4, 3\)"):
        policy.compute_loss({**batch, "actions": batch["actions"][:, :3]})
    with pytest.raises(ValueError, match=r"obs\['image'\]: got uint8 shape \(1, 16, 16, 1\)"):
        policy.select_action({"image": np.zeros((16, 16, 1), np.uint8), "proprio": np.zeros(3)})
    with pytest.raises(ValueError, match=r"obs\['proprio'\]: contains NaN"):
        policy.select_action({"image": demos["images"][0], "proprio": np.array([0, np.nan, 0])})
    with pytest.raises(ValueError, match=r"n=0; accepted: an integer >= 1"):
        policy.sample_chunks(obs_of(demos, 0), 0)
    with pytest.raises(ValueError, match=r"history_tokens"):
        policy.compute_loss({k: v for k, v in batch.items() if k != "history_tokens"})
    nan_demos = {**demos, "actions": demos["actions"].copy()}
    nan_demos["actions"][3, 0] = np.nan
    with pytest.raises(ValueError, match=r"demos\['actions'\]: contains NaN"):
        tt.DemoBatches(policy, [nan_demos], 4)


# ----------------------------------------------------------------------------- equations
def test_gate_closed_gives_exactly_f():
    torch.manual_seed(0)
    fusion = ivm.GatedCrossAttentionFusion(16, 2, gate_init=0.0)
    feats, u = torch.randn(3, 7, 16), torch.randn(3, 10, 16)
    assert torch.sigmoid(fusion.alpha).item() == 0.5  # the documented initial value
    assert not torch.allclose(fusion(feats, u), feats)  # an open gate changes F
    with torch.no_grad():
        fusion.alpha.fill_(-math.inf)  # sigma(alpha) = 0
    assert torch.equal(fusion(feats, u), feats)


def test_history_projection_pools_and_ages():
    """Eq. 4-5 with the two switches the paper leaves open: attention pooling puts e_t on the
    token its score picks, and the age term tells apart frames that g_phi encoded alike."""
    torch.manual_seed(0)
    u = torch.zeros(2, 3 * ivm.N_SPECIAL, 8)
    u[:, 4] = 5.0  # one token of the window carries a cue
    mean = ivm.HistoryProjection(8, 16)
    u_tilde, e = mean(u)
    assert u_tilde.shape == (2, 15, 16) and e.shape == (2, 1, 16)
    assert torch.allclose(e[:, 0], mean.W_e(u.mean(1)))
    attention = ivm.HistoryProjection(8, 16, pool="attention")
    with torch.no_grad():
        attention.score.weight.fill_(10.0)  # scores the cue token far above the rest
    assert torch.allclose(attention(u)[1][:, 0], attention.W_e(u[:, 4]), atol=1e-4)
    aged = ivm.HistoryProjection(8, 16, ages=torch.tensor([3, 2, 1]))
    frames = aged(torch.zeros(1, 15, 8))[0].view(3, ivm.N_SPECIAL, 16)
    assert torch.equal(frames[0, 0], frames[0, 4]) and not torch.allclose(frames[0], frames[1])
    assert torch.allclose(mean(torch.zeros(1, 15, 8))[0][0, 0], mean(torch.zeros(1, 15, 8))[0][0, 14])


def test_switches_added_later_leave_the_default_network_and_its_keys_as_they_were():
    """A field added after records were made changes nothing while it holds its old value:
    the same initial weights (its modules are built on a forked RNG), the same settings."""
    torch.manual_seed(0)
    plain = ivp.IntentVLAPolicy(tiny(**ivm.FIELDS_ADDED_LATER)).state_dict()
    torch.manual_seed(0)
    switched = ivp.IntentVLAPolicy(tiny(intent_pool="attention", history_frame_age=True,
                                        history_cue_target=True)).state_dict()
    assert set(switched) - set(plain) and all(torch.equal(plain[k], switched[k]) for k in plain)
    added = [switched[k] for k in set(switched) - set(plain)]  # a stream of their own, no copy of a module's
    assert not any(a.shape == b.shape and torch.equal(a, b) for a in added for b in plain.values())
    cfg = tt.TrainConfig()
    old_values = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **ivm.FIELDS_ADDED_LATER))
    assert not set(ivm.FIELDS_ADDED_LATER) & set(tt.training_fields(old_values)["model"])
    assert tt.training_fields(cfg)["model"]["history_cue_target"] is True  # a default decided later
    on = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, intent_pool="attention"))
    assert tt.training_fields(on)["model"]["intent_pool"] == "attention"
    assert set(ivm.FIELDS_ADDED_LATER) <= {f.name for f in dataclasses.fields(ivm.IntentVLAConfig)}
    assert {k for k, v in ivm.FIELDS_ADDED_LATER.items() if getattr(ivm.IntentVLAConfig(), k) != v} == \
        {"history_cue_target"}  # the one default decided on development seeds
    stored = {k: v for k, v in ivm.IntentVLAConfig(intent_pool="attention").to_dict().items()
              if k not in ivm.FIELDS_ADDED_LATER}  # a config saved before the fields existed
    assert {k: getattr(ivm.IntentVLAConfig.from_dict(stored), k) for k in ivm.FIELDS_ADDED_LATER} == \
        ivm.FIELDS_ADDED_LATER


@pytest.mark.parametrize("task", sorted(toy_env.TASKS))
def test_cue_target_is_what_the_frame_shows(task):
    """The cue target is read from the pixels: it shows on exactly the frames where the env
    draws a cue (on the tasks without one, on none: there the target changes nothing), its
    position is zero elsewhere and tells the marker's place apart."""
    rows = [(rec["obs"]["image"], rec["cue"]) for ep in range(4) for rec in toy_env.run_expert_episode(task, ep)[0]]
    cue = tt.cue_marker_targets(ivp.prepare_images(np.stack([im for im, _ in rows]), 48))
    shows = torch.tensor([c for _, c in rows])
    assert torch.equal(cue[:, 0] > 0, shows)
    assert torch.equal(cue[~shows, 1:], torch.zeros(int((~shows).sum()), 2))
    assert bool(shows.any()) == (toy_env.TASKS[task].family == "multi_goal")
    if shows.any():
        assert cue[shows, 1].std() > 0.1  # the marker's column differs between episodes' cues


def cue_demos(n_episodes=4):
    """make_demos with a cue-coloured marker on frame 2 of each episode, left or right."""
    demos = make_demos(n_episodes=n_episodes)
    for i in np.flatnonzero(demos["step"] == 2):
        col = 2 if demos["episode"][i] % 2 else 11
        demos["images"][i, 12:15, col:col + 3] = toy_env.CUE_RGB.astype(np.uint8)
    return demos


def test_cue_target_is_taught_to_the_camera_token_and_leaves_cueless_tasks_alone():
    def pretrained(demos, on):
        torch.manual_seed(0)
        policy = ivp.IntentVLAPolicy(tiny("intent", history_cue_target=on))
        tt.pretrain_history_encoder(policy, demos["images"], demos["geometry"], demos["episode"], demos["step"],
                                    frame_steps=150, window_steps=20, frame_batch=16, window_batch=8, lr=3e-3)
        return policy

    demos = cue_demos()
    policy = pretrained(demos, True)
    with torch.no_grad():
        pred = policy.model.history_encoder.cue_head(tt.history_frame_tokens(policy, demos["images"])[:, 0])
    shows, left = demos["step"] == 2, demos["episode"] % 2 == 1
    assert pred[shows, 0].min() > pred[~shows, 0].max()  # whether it shows
    assert pred[shows & left, 1].max() < pred[shows & ~left, 1].min()  # where
    plain = make_demos(n_episodes=2)  # no cue anywhere: the switch changes no weight
    on, off = pretrained(plain, True).state_dict(), pretrained(plain, False).state_dict()
    assert all(torch.equal(off[k], on[k]) for k in off)


def test_flow_loss_matches_hand_computation():
    actions = torch.tensor([[[1.0, -1.0], [0.5, 0.0]]])  # (B=1, H=2, d_a=2)
    noise = torch.tensor([[[0.0, 1.0], [-0.5, 2.0]]])
    s = torch.tensor([0.25])
    x = ivm.flow_interpolate(noise, actions, s)
    # X_s = (1 - s) eps + s tau, element by element
    torch.testing.assert_close(x, torch.tensor([[[0.25, 0.5], [-0.25, 1.5]]]))
    velocity = torch.tensor([[[1.0, -2.0], [0.0, 0.0]]])
    # target tau - eps = [[1, -2], [1, -2]]; errors [[0, 0], [-1, 2]]; mean of squares = 5 / 4
    assert ivm.flow_matching_loss(velocity, actions, noise).item() == pytest.approx(1.25)


def test_euler_sampler_closed_forms():
    x0 = torch.tensor([[1.0, -2.0], [0.5, 3.0]])
    c = torch.tensor([0.3, -0.7])
    for n in (1, 4, 10):
        # constant field: x_N = x_0 + c
        torch.testing.assert_close(ivm.euler_sample(lambda x, s: c.expand_as(x), x0, n), x0 + c)
        # v = s c: Euler sums (1/N) sum_k (k/N) c = c (N - 1) / (2N)
        out = ivm.euler_sample(lambda x, s: s[:, None] * c, x0, n)
        torch.testing.assert_close(out, x0 + c * (n - 1) / (2 * n))
        # v = lam x: x_N = x_0 (1 + lam / N)^N
        torch.testing.assert_close(ivm.euler_sample(lambda x, s: -0.5 * x, x0, n), x0 * (1 - 0.5 / n) ** n)
    # the ideal conditional field of flow matching, (tau - x) / (1 - s), lands exactly on tau
    tau = torch.tensor([[0.2, -0.9], [1.0, 0.0]])
    out = ivm.euler_sample(lambda x, s: (tau - x) / (1 - s[:, None]), x0, 4)
    torch.testing.assert_close(out, tau)


def _ks_statistic(samples: np.ndarray, cdf) -> float:
    x = np.sort(samples)
    n = len(x)
    f = cdf(x)
    return max(np.max(np.arange(1, n + 1) / n - f), np.max(f - np.arange(n) / n))


def test_flow_time_sampler_matches_its_beta_law():
    torch.manual_seed(0)
    n, cap, alpha = 20000, 0.999, 1.5
    s = ivm.sample_flow_time(n).numpy()
    assert s.min() >= 0 and s.max() < 1
    law = lambda x: 1 - (cap * (1 - np.clip(x, 0, 1))) ** alpha  # u ~ Beta(1.5, 1), s = (cap - u) / cap
    critical = 1.63 / math.sqrt(n)  # KS at the 1% level
    assert _ks_statistic(s, law) < critical
    assert _ks_statistic(s, lambda x: np.clip(x, 0, 1)) > 10 * critical  # the test can tell a uniform s apart
    assert np.mean(s) < 0.5  # leans toward the noise end (s = 0), as GR00T's


# ----------------------------------------------------------------------------- history pathway
def test_history_changes_intent_chunks_not_frame_chunks():
    """Two histories (square moving right vs left) ending in the same current frame."""
    xs = np.linspace(-0.8, 0.0, 6)
    current = {"image": frame_at(0.0), "proprio": np.array([0.0, 0.0, 0.0], np.float32)}
    out = {}
    for variant in ("intent", "frame"):
        policy, _, _ = build(variant)
        for name, path in (("right", xs), ("left", -xs)):
            policy.reset()
            for x in path[:-1]:
                policy.select_action({"image": frame_at(x), "proprio": np.array([x, 0, 0], np.float32)})
            torch.manual_seed(7)
            out[variant, name] = policy.sample_chunks(current, 4)
    assert np.array_equal(out["frame", "right"], out["frame", "left"])
    # untrained weights: a small but real change (an ignored history would give exactly 0)
    assert np.abs(out["intent", "right"] - out["intent", "left"]).max() > 1e-5


@pytest.mark.parametrize("kind", ivm.TOY_HISTORY_ENCODERS)
def test_only_camera_and_register_tokens_leave_the_history_encoder(kind):
    for image_size, hist_size in ((16, 8), (32, 16)):  # 4 vs 16 patches per frame: still 5 tokens
        cfg = tiny(history_encoder=kind, image_size=image_size, history_image_size=hist_size)
        enc = ivm.build_history_encoder(cfg)
        frames = torch.rand(2, cfg.history_k, 3, image_size, image_size)
        assert enc(frames).shape == (2, 5 * cfg.history_k, cfg.history_dim)
        assert enc.encode_frames(frames[0]).shape == (cfg.history_k, 5, cfg.history_dim)
    policy, data, _ = build("intent", history_encoder=kind)
    assert tt.history_frame_tokens(policy, data.images).shape == (len(data), 5, 32)
    assert policy.model.history_encoder.pretrain_steps.item() == 4


@pytest.mark.parametrize("kind", ivm.TOY_HISTORY_ENCODERS)
def test_pretraining_learns_geometry_then_freezes(kind):
    demos = make_demos(n_episodes=4)
    torch.manual_seed(0)
    policy = ivp.IntentVLAPolicy(tiny("intent", history_encoder=kind))
    enc = policy.model.history_encoder
    assert not any(p.requires_grad for p in enc.parameters())
    out = tt.pretrain_history_encoder(policy, demos["images"], demos["geometry"], demos["episode"],
                                     demos["step"], frame_steps=150, window_steps=100, frame_batch=16,
                                     window_batch=16, lr=3e-3)
    # phase 1: the camera token of a single frame tells where the square is (R^2 of x)
    with torch.no_grad():
        pred = enc.camera_head(tt.history_frame_tokens(policy, demos["images"])[:, 0])[:, 0]
    x = torch.as_tensor(demos["geometry"][:, 0])
    x = (x - x.mean()) / x.std()
    assert 1 - ((pred - x) ** 2).mean().item() > 0.9
    # phase 2: the cross-frame stage learns the camera and register targets of windows
    assert np.mean(out["window_loss"][-20:]) < 0.5 * np.mean(out["window_loss"][:5])
    assert not any(p.requires_grad for p in enc.parameters())
    assert enc.pretrain_steps.item() == 250
    joint = ivp.IntentVLAPolicy(tiny("intent", freeze_history_encoder=False))
    assert all(p.requires_grad for p in joint.model.history_encoder.parameters())
    with pytest.raises(ValueError, match="history_images"):  # cached tokens would skip its gradients
        joint.compute_loss({**tt.DemoBatches(joint, [demos], 4).batch(torch.arange(2)),
                            "history_tokens": torch.zeros(2, 4, 5, 32)})


def test_memory_bank_merges_the_most_similar_adjacent_pair():
    bank = ivm.MemoryBank(3)
    e = [torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 1.0]]), torch.tensor([[0.1, 1.0]]), torch.tensor([[-1.0, 0.0]])]
    for t, x in enumerate(e):
        bank.add(x, t)
    assert bank.steps == [0, 1, 3]  # entries 1 and 2 were the most similar: merged, earlier step kept
    torch.testing.assert_close(bank.tokens[1], (e[1] + e[2]) / 2)
    tokens, age, empty = bank.read(5, e[0])
    assert age.tolist() == [5, 4, 2] and not empty.any() and tokens.shape == (3, 1, 2)
    tokens, age, empty = ivm.MemoryBank(3).read(0, e[0])  # empty bank: padded with o_0
    assert empty.tolist() == [False, True, True] and torch.equal(tokens[0], e[0])


# ----------------------------------------------------------------------------- learning
@pytest.mark.parametrize("variant", ivm.VARIANTS)
def test_every_variant_overfits_a_tiny_batch(variant):
    policy, data, _ = build(variant, flow_repeats=4)
    batch = data.batch(torch.tensor([0, 3, 6, 9, 10, 13, 16, 19]))

    def fixed_loss():
        torch.manual_seed(99)
        with torch.no_grad():
            return np.mean([policy.compute_loss(batch).item() for _ in range(4)])

    before = fixed_loss()
    opt = tt.make_optimizer(policy.parameters(), 3e-3)
    torch.manual_seed(0)
    for _ in range(250):
        loss = policy.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = fixed_loss()
    assert after < before / 10, (variant, before, after)


# ----------------------------------------------------------------------------- rollout API
def test_sample_chunks_is_reproducible_and_side_effect_free():
    policy, _, demos = build("intent")
    policy.reset()
    for t in range(3):
        policy.select_action(obs_of(demos, t))
    r = policy.rollout
    state = (dict(r.frames), r.t, list(r.queue))
    torch.manual_seed(3)
    a = policy.sample_chunks(obs_of(demos, 3), 5)
    torch.manual_seed(3)
    b = policy.sample_chunks(obs_of(demos, 3), 5)
    assert np.array_equal(a, b) and not np.allclose(a[0], a[1])  # reproducible, n independent draws
    assert (r.frames.keys(), r.t) == (state[0].keys(), state[1])
    assert all(np.array_equal(x, y) for x, y in zip(r.queue, state[2])) and len(r.queue) == len(state[2])


@pytest.mark.parametrize("variant", ["intent", "memory", "raw_uniform", "oracle"])
def test_select_actions_keeps_each_episode_its_own_history(variant):
    """Batched rollouts: after every step, what each episode would feed the model equals what
    it feeds when stepped alone, and one episode in a batch of one draws select_action's chunks."""
    policy, _, demos = build(variant)
    starts = [0, 3, 7]
    obs = lambda t: {**obs_of(demos, t), "intent": 1}  # noqa: E731  (the oracle reads it)
    together = [policy.new_rollout() for _ in starts]
    alone = [policy.new_rollout() for _ in starts]
    for step in range(6):
        policy.select_actions([obs(s + step) for s in starts], together)
        for s, r in zip(starts, alone):
            policy.select_actions([obs(s + step)], [r])
        for s, r1, r2 in zip(starts, together, alone):
            frame = policy._observe([obs(s + step + 1)])[0]
            torch.manual_seed(0)
            b1 = policy._inference_batch(frame, r1)
            torch.manual_seed(0)
            b2 = policy._inference_batch(frame, r2)
            assert b1.keys() == b2.keys() and (r1.t, len(r1.queue)) == (r2.t, len(r2.queue))
            for k in b1:
                torch.testing.assert_close(b1[k], b2[k], msg=f"{k} at step {step}")
    policy.reset()
    torch.manual_seed(5)
    one = [policy.select_action(obs(t)) for t in range(6)]
    r = policy.new_rollout()
    torch.manual_seed(5)
    batch_of_one = [policy.select_actions([obs(t)], [r])[0] for t in range(6)]
    assert all(np.array_equal(x, y) for x, y in zip(one, batch_of_one))


def test_action_queue_replans_every_r_steps():
    policy, _, demos = build("frame")
    policy.reset()
    calls = []
    original = policy.generate_chunks
    policy.generate_chunks = lambda batch, n=1: calls.append(1) or original(batch, n)
    for t in range(7):
        policy.select_action(obs_of(demos, t))
    assert len(calls) == 4  # r = 2: chunks at t = 0, 2, 4, 6


def test_queue_empty_and_last_chunk():
    policy, _, demos = build("intent")
    policy.reset()
    assert policy.queue_empty() and policy.last_chunk is None
    a0 = policy.select_action(obs_of(demos, 0))
    assert policy.last_chunk.shape == (4, 3) and np.array_equal(a0, policy.last_chunk[0])
    assert not policy.queue_empty()
    a1 = policy.select_action(obs_of(demos, 1))  # r = 2: the chunk's second action, then replan
    assert np.array_equal(a1, policy.last_chunk[1]) and policy.queue_empty()


@pytest.mark.parametrize("variant", ["intent", "raw_last", "memory"])
def test_history_ablations_at_evaluation(variant):
    policy, _, demos = build(variant)
    with pytest.raises(ValueError, match=r"history_ablation='zero'; accepted: \('none', 'shuffle', 'blank'\)"):
        evaluation.history_transform("zero")
    current = obs_of(demos, 6)
    out = {}
    for mode in evaluation.HISTORY_ABLATIONS:
        rollout = policy.new_rollout(evaluation.history_transform(mode))
        for t in range(6):
            policy.select_actions([obs_of(demos, t)], [rollout])
        torch.manual_seed(2)
        out[mode] = policy.sample_chunks_batch([current], [rollout], 3)[0]
    assert not np.allclose(out["none"], out["blank"])
    if variant != "memory":  # blank = a window that holds only o_t, as at the episode start
        rollout = policy.new_rollout(evaluation.history_transform("blank"))
        torch.manual_seed(2)
        assert np.array_equal(policy.sample_chunks_batch([current], [rollout], 3)[0], out["blank"])


# ----------------------------------------------------------------------------- checkpoints
def test_checkpoints_with_the_later_switches_round_trip_and_older_ones_still_load(tmp_path):
    """A policy with every field added later switched on saves and loads whole; a checkpoint
    saved before those fields existed (its config.json lacks them) loads as the old values."""
    policy, _, _ = build("intent", intent_pool="attention", history_frame_age=True, history_cue_target=True)
    policy.save_pretrained(tmp_path / "on")
    loaded = ivp.IntentVLAPolicy.from_pretrained(tmp_path / "on")
    assert loaded.config == policy.config and loaded.model.history_encoder.cue_head is not None
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in policy.state_dict().items())
    old, _, _ = build("intent", **ivm.FIELDS_ADDED_LATER)
    old.save_pretrained(tmp_path / "old")
    path = tmp_path / "old" / ivp.CONFIG_FILE
    path.write_text(json.dumps({k: v for k, v in json.loads(path.read_text()).items()
                                if k not in ivm.FIELDS_ADDED_LATER}))
    assert ivp.IntentVLAPolicy.from_pretrained(tmp_path / "old").config == old.config


def test_save_load_round_trip_and_corrupt_files(tmp_path):
    policy, data, demos = build("intent")
    policy.save_pretrained(tmp_path / "ckpt")
    assert sorted(os.listdir(tmp_path / "ckpt")) == ["config.json", "model.pt", "normalization.json"]
    loaded = ivp.IntentVLAPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config == policy.config
    assert loaded.normalization_stats() == policy.normalization_stats()
    assert loaded.model.history_encoder.pretrain_steps.item() == 4
    assert not any(p.requires_grad for p in loaded.model.history_encoder.parameters())
    batch = data.batch(torch.arange(3))
    torch.manual_seed(5)
    a = policy.generate_chunks(batch, 2)
    torch.manual_seed(5)
    assert torch.equal(a, loaded.generate_chunks(batch, 2))

    weights = tmp_path / "ckpt" / "model.pt"
    raw = weights.read_bytes()
    weights.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match=r"model\.pt: (damaged|not a readable weights file)"):
        ivp.IntentVLAPolicy.from_pretrained(tmp_path / "ckpt")

    other, _, _ = build("intent", d_model=48)  # same keys, other shapes
    torch.save(other.state_dict(), weights)
    with pytest.raises(ValueError, match=r"model\.pt: weights do not match .*config\.json"):
        ivp.IntentVLAPolicy.from_pretrained(tmp_path / "ckpt")

    (tmp_path / "ckpt" / "config.json").write_text('{"variant": "intent", "colour": 3}')
    with pytest.raises(ValueError, match=r"config\.json: not a valid config .*colour"):
        ivp.IntentVLAPolicy.from_pretrained(tmp_path / "ckpt")


def test_normalisation_round_trip():
    demos = make_demos()
    stats = tt.normalization_from_demos(demos["proprio"], demos["actions"])
    policy = ivp.IntentVLAPolicy(tiny("frame"))
    policy.set_normalization(stats)
    a = torch.as_tensor(demos["actions"])
    n = policy.normalize_actions(a)
    assert n.min() >= -1 - 1e-6 and n.max() <= 1 + 1e-6
    torch.testing.assert_close(policy.unnormalize_actions(n), a)
    p = policy.normalize_proprio(torch.as_tensor(demos["proprio"]))
    torch.testing.assert_close(p.mean(0), torch.zeros(3), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="normalisation stats: got keys"):
        policy.set_normalization({"proprio_mean": [0, 0, 0]})


def test_context_pretraining_learns_geometry_and_checks_its_input():
    policy, _, demos = build("frame")
    out = tt.pretrain_context_encoder(policy, demos["images"], demos["geometry"], steps=40, batch=8)
    assert len(out["loss"]) == 40 and np.mean(out["loss"][-5:]) < 0.7 * np.mean(out["loss"][:5])
    with pytest.raises(ValueError, match="geometry: got shape"):
        tt.pretrain_context_encoder(policy, demos["images"], demos["geometry"][:, :4], steps=1)


def test_context_pretraining_teaches_a_frozen_encoder_and_keeps_it_frozen():
    policy, _, demos = build("frame", freeze_context_encoder=True)
    before = [p.detach().clone() for p in policy.model.context_encoder.parameters()]
    tt.pretrain_context_encoder(policy, demos["images"], demos["geometry"], steps=3, batch=4)
    after = list(policy.model.context_encoder.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(after, before))
    assert not any(p.requires_grad for p in after)


def test_the_oracle_reads_history_and_is_conditioned_on_the_true_intent():
    """The oracle is IntentVLA-mini plus the true intent: it has the history pathway, and its
    intent reaches every DiT block through the adaptive norms, so the id alone changes the flow
    field even with the extra context token's attention removed."""
    policy, data, _ = build("oracle")
    assert policy.model.history_encoder is not None and policy.model.fusion is not None
    inputs = policy.model_batch(data.batch(torch.arange(4)))
    with torch.no_grad():
        for p in policy.model.action_head.parameters():  # leave the zero-initialised AdaLN
            p.add_(0.05 * torch.randn_like(p))
        context, mask = policy.model.encode_context(inputs)
        x, s = torch.randn(4, 4, 3), torch.full((4,), 0.5)
        cond = policy.model.condition(inputs)
        v = policy.model.action_head(x, s, context, mask, inputs["proprio"], cond)
        other = policy.model.condition({**inputs, "intent": 1 - inputs["intent"]})
        assert not torch.allclose(v, policy.model.action_head(x, s, context, mask, inputs["proprio"], other))

"""Tests of the hooks for full-size backbones: the two encoder registries, the checks a plugged
encoder meets when the policy is built, freezing, autocast, the train_toy flags, VGGT's token
selection, and the adapters over transformers (Qwen3-VL) and timm (a ViT with registers).

The adapter tests build tiny models with random weights (nothing is downloaded) and skip, saying
why, where the optional extra is not installed (pip install -r requirements-backbones.txt).
The vggt package is not on PyPI: its adapter is run here on a stand-in module with VGGT's layout.
"""
import importlib.util

import numpy as np
import pytest
import torch
import torch.nn as nn

import intentvla_backbones as ivb
import intentvla_mini as ivm
import intentvla_policy as ivp
import train_toy as tt

torch.set_num_threads(2)
# the frozen toy g_phi of most tests here is never pretrained: its warning is expected
pytestmark = pytest.mark.filterwarnings("ignore:the history encoder is frozen but was never pretrained")

INSTR = "push the block there and back"
TINY = dict(image_size=16, history_image_size=8, d_model=32, history_dim=32, n_heads=2,
            n_context_layers=1, n_dit_layers=2, mlp_ratio=2, history_k=4, history_mix_layers=1,
            chunk_size=4, n_action_steps=2, raw_k=2, raw_span=4, memory_length=3,
            instructions=(INSTR,))


def tiny(variant="intent", **kw):
    return ivm.IntentVLAConfig(variant=variant, **{**TINY, **kw})


def make_demos(n_episodes=2, T=6, size=16, seed=0):
    """Two short episodes of random frames (the hooks' plumbing, not learning, is tested here)."""
    rng = np.random.default_rng(seed)
    n = n_episodes * T
    return {"images": rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8),
            "proprio": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
            "episode": np.repeat(np.arange(n_episodes), T), "step": np.tile(np.arange(T), n_episodes),
            "intent": np.repeat(np.arange(n_episodes) % 2, T),
            "geometry": rng.uniform(-1, 1, (n, 13)).astype(np.float32), "instruction": INSTR}


def one_training_step(policy, demos):
    """Normalise, batch all rows, one AdamW step. Returns the parameters before the step."""
    policy.set_normalization(tt.normalization_from_demos(demos["proprio"], demos["actions"]))
    data = tt.DemoBatches(policy, [demos], 4)
    before = {k: v.detach().clone() for k, v in policy.named_parameters()}
    opt = tt.make_optimizer(policy.parameters(), 1e-2)
    policy.train()
    loss = policy.compute_loss(data.batch(torch.arange(len(data))))
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    opt.zero_grad()
    loss.backward()
    opt.step()
    return before, data


def changed(policy, before, prefix):
    """Whether any parameter under ``prefix`` moved in the step."""
    names = [k for k in before if k.startswith("model." + prefix)]
    assert names, prefix
    return any(not torch.equal(before[k], dict(policy.named_parameters())[k]) for k in names)


# ----------------------------------------------------------------------------- registries
@pytest.mark.parametrize("field, registry", [("context_encoder", ivm.CONTEXT_ENCODER_REGISTRY),
                                             ("history_encoder", ivm.HISTORY_ENCODER_REGISTRY)])
def test_an_unknown_backbone_name_lists_the_registered_ones(field, registry):
    with pytest.raises(ValueError) as err:
        tiny(**{field: "resnet9000"})
    assert f"{field}='resnet9000'" in str(err.value)
    assert str(tuple(registry)) in str(err.value)
    assert {"toy", "qwen3_vl"} <= set(ivm.CONTEXT_ENCODER_REGISTRY)
    assert {"vggt_mini", "cnn", "timm_vit_reg", "vggt"} <= set(ivm.HISTORY_ENCODER_REGISTRY)
    with pytest.raises(ValueError, match=r"resnet9000.*accepted: a registered name \("):  # the flag too
        tt.config_from_args(tt.build_parser().parse_args(["--" + field.replace("_", "-"), "resnet9000"]))


def test_registering_a_taken_name_is_refused_and_bad_kwargs_are_named():
    with pytest.raises(ValueError, match=r"'toy' is already registered .*replace=True"):
        ivm.register_context_encoder("toy", lambda cfg, n: None)
    with pytest.raises(ValueError, match=r"history_encoder_kwargs=\{'depth': 3\}; accepted: \{\} for the toy"):
        ivp.IntentVLAPolicy(tiny(history_encoder_kwargs={"depth": 3}))
    with pytest.raises(ValueError, match=r"context_encoder_kwargs=.*accepted: a JSON object"):
        tiny(context_encoder_kwargs={"f": object()})
    with pytest.raises(SystemExit):  # the flag: argparse names it and exits with status 2
        tt.build_parser().parse_args(["--history-encoder-kwargs", "[1]"])


def test_train_toy_flags_reach_the_model_config():
    args = tt.build_parser().parse_args(
        ["--history-encoder", "cnn", "--history-encoder-kwargs", "{}", "--context-encoder", "toy",
         "--freeze-context-encoder", "--autocast-dtype", "bf16", "--device", "cpu", "--history-dim", "48"])
    model = tt.config_from_args(args).model_config("intent")
    assert (model.history_encoder, model.context_encoder, model.freeze_context_encoder,
            model.autocast_dtype, model.device, model.history_dim) == ("cnn", "toy", True, "bf16", "cpu", 48)


# ----------------------------------------------------------------------------- checks at construction
class WrongContext(nn.Module):
    """A plugged q_psi of the wrong width."""

    def __init__(self, cfg, n_extra_frames, width):
        super().__init__()
        self.lin = nn.Linear(3, width)

    def forward(self, image, text_ids, proprio, extra_images=None):
        return self.lin(image.flatten(2).transpose(1, 2)), None


class WrongHistory(nn.Module):
    """A plugged g_phi with the wrong token count or width."""

    def __init__(self, cfg, tokens_per_frame=4, width=None):
        super().__init__()
        self.n, self.lin = tokens_per_frame, nn.Linear(3, width or cfg.history_dim)

    def forward(self, frames):
        b, k = frames.shape[:2]
        return self.lin(frames.mean((-1, -2))).repeat_interleave(self.n, 1).view(b, k * self.n, -1)


@pytest.fixture
def plug(monkeypatch):
    def add(registry, name, factory):
        monkeypatch.setitem(registry, name, factory)
    return add


def test_a_context_encoder_of_the_wrong_width_fails_at_construction(plug):
    plug(ivm.CONTEXT_ENCODER_REGISTRY, "too_narrow", lambda cfg, n, **kw: WrongContext(cfg, n, **kw))
    with pytest.raises(ValueError, match=r"context encoder 'too_narrow': F_t has shape \(1, 256, 24\); "
                                         r"expected \(1, N, d_model = 32\)"):
        ivp.IntentVLAPolicy(tiny("frame", context_encoder="too_narrow", context_encoder_kwargs={"width": 24}))
    ivp.IntentVLAPolicy(tiny("frame", context_encoder="too_narrow", context_encoder_kwargs={"width": 32}))


@pytest.mark.parametrize("kwargs, pattern", [
    ({"tokens_per_frame": 4}, r"U_t has shape \(1, 16, 32\) for K = 4 frames; expected \(1, 5K, history_dim\) = \(1, 20, 32\)"),
    ({"tokens_per_frame": 5, "width": 48}, r"U_t has shape \(1, 20, 48\) for K = 4 frames; expected .* = \(1, 20, 32\)"),
], ids=["token count", "width"])
def test_a_history_encoder_of_the_wrong_size_fails_at_construction(plug, kwargs, pattern):
    plug(ivm.HISTORY_ENCODER_REGISTRY, "wrong", lambda cfg, **kw: WrongHistory(cfg, **kw))
    with pytest.raises(ValueError, match=r"history encoder 'wrong': " + pattern):
        ivp.IntentVLAPolicy(tiny(history_encoder="wrong", history_encoder_kwargs=kwargs))
    with pytest.raises(ValueError, match=r"history_encoder='wrong'; accepted: one with per-frame tokens"):
        ivp.IntentVLAPolicy(tiny("memory", memory_entries="history", history_encoder="wrong", history_encoder_kwargs={"tokens_per_frame": 5}))


def test_a_whole_window_encoder_trains_on_window_frames(plug):
    """A g_phi without the per-frame split (like vggt): no cache, batches carry the frames."""
    plug(ivm.HISTORY_ENCODER_REGISTRY, "window", lambda cfg, **kw: WrongHistory(cfg, tokens_per_frame=5))
    torch.manual_seed(0)
    policy = ivp.IntentVLAPolicy(tiny(history_encoder="window"))
    before, data = one_training_step(policy, make_demos())
    assert data.frame_tokens is None and "history_images" in data.batch(torch.arange(2))
    assert not changed(policy, before, "history_encoder.") and changed(policy, before, "fusion.")
    policy.eval()
    policy.reset()
    assert policy.select_action({"image": make_demos()["images"][0], "proprio": np.zeros(3)}).shape == (3,)


# ----------------------------------------------------------------------------- freeze, precision, device
def test_freeze_flags_and_frozen_encoders_stay_in_eval_mode():
    policy = ivp.IntentVLAPolicy(tiny(freeze_context_encoder=True))
    assert not any(p.requires_grad for p in policy.model.context_encoder.parameters())
    assert not any(p.requires_grad for p in policy.model.history_encoder.parameters())
    assert all(p.requires_grad for p in policy.model.action_head.parameters())
    policy.train()
    assert policy.training and policy.model.action_head.training
    assert not policy.model.context_encoder.training and not policy.model.history_encoder.training
    before, _ = one_training_step(policy, make_demos())
    assert not changed(policy, before, "context_encoder.") and changed(policy, before, "action_head.")


def test_bf16_autocast_trains_and_samples_in_float32():
    torch.manual_seed(0)
    policy = ivp.IntentVLAPolicy(tiny(autocast_dtype="bf16"))
    before, data = one_training_step(policy, make_demos())
    assert changed(policy, before, "fusion.")
    assert all(p.dtype == torch.float32 for p in policy.parameters())
    chunks = policy.generate_chunks(data.batch(torch.arange(2)), 2)
    assert chunks.dtype == torch.float32 and chunks.shape == (2, 2, 4, 3)


def test_device_and_precision_are_checked():
    with pytest.raises(ValueError, match=r"autocast_dtype='fp8'; accepted: \('none', 'bf16'\)"):
        tiny(autocast_dtype="fp8")
    with pytest.raises(ValueError, match=r"device='gpu0'; accepted: a torch device string"):
        tiny(device="gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match=r"device='cuda'; accepted: cpu"):
            ivp.IntentVLAPolicy(tiny(device="cuda"))


# ----------------------------------------------------------------------------- VGGT
def test_vggt_token_selection_keeps_camera_and_registers_of_every_frame():
    b, k, p, c = 2, 3, 5 + 7, 4
    # value = 1000 b + 100 k + p: where every token came from
    x = (1000 * torch.arange(b).view(b, 1, 1, 1) + 100 * torch.arange(k).view(1, k, 1, 1)
         + torch.arange(p).view(1, 1, p, 1)).float().expand(b, k, p, c)
    u = ivb.select_camera_and_register_tokens(x, patch_start_idx=5)
    assert u.shape == (b, 5 * k, c)
    expect = [1000 * i + 100 * f + t for i in range(b) for f in range(k) for t in range(5)]
    assert u[..., 0].flatten().tolist() == expect
    with pytest.raises(ValueError, match=r"patch_start_idx=1"):
        ivb.select_camera_and_register_tokens(x, patch_start_idx=1)
    with pytest.raises(ValueError, match=r"accepted: a tensor \(B, K, P, C\)"):
        ivb.select_camera_and_register_tokens(x[0])


# ----------------------------------------------------------------------------- adapters (optional extra)
def extra(module):
    """The module, or a skip that names the extra to install."""
    ivb._allow_torchvision_without_ops()
    return pytest.importorskip(module, reason=f"{module} is not installed: the backbone adapters' tests "
                                              f"need the optional extra ({ivb.EXTRA})")


@pytest.mark.skipif(importlib.util.find_spec("transformers") is not None, reason="transformers is installed")
def test_a_missing_extra_is_named():
    with pytest.raises(ImportError, match=r"'qwen3_vl' backbone needs the package 'transformers', from the "
                                          r"optional extra: pip install -r requirements-backbones.txt"):
        ivp.IntentVLAPolicy(tiny("frame", context_encoder="qwen3_vl", context_encoder_kwargs={"config": {}}))


def tiny_qwen3_vl_config(d=32):
    """A Qwen3-VL of ~0.1 M parameters: 1 vision block (patch 4, merge 2), 1 text layer."""
    return dict(
        vision_config=dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=4,
                           temporal_patch_size=2, spatial_merge_size=2, out_hidden_size=d,
                           num_position_embeddings=64, deepstack_visual_indexes=[0]),
        text_config=dict(vocab_size=64, hidden_size=d, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, num_key_value_heads=1, head_dim=16, pad_token_id=0,
                         rope_parameters=dict(rope_type="default", rope_theta=10000.0,
                                              mrope_section=[4, 2, 2], mrope_interleaved=True)),
        image_token_id=60, video_token_id=61, vision_start_token_id=62, vision_end_token_id=63)


@pytest.fixture
def word_tokenizer(tmp_path):
    """A word-level Hugging Face tokenizer saved to a folder (as a checkpoint ships its own)."""
    transformers = extra("transformers")
    from tokenizers import Tokenizer, models, pre_tokenizers
    words = sorted(set(INSTR.split()) | {"move", "it"})
    tok = Tokenizer(models.WordLevel({"<pad>": 0, "<unk>": 1, **{w: i + 2 for i, w in enumerate(words)}},
                                     unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    transformers.PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>").save_pretrained(tmp_path)
    return str(tmp_path)


def test_qwen3_vl_patches_match_the_transformers_image_processor():
    extra("transformers")
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil
    image = np.random.default_rng(0).integers(0, 255, (16, 16, 3), dtype=np.uint8)
    proc = Qwen2VLImageProcessorPil(patch_size=4, merge_size=2, temporal_patch_size=2, image_mean=[0.5] * 3,
                                    image_std=[0.5] * 3, do_resize=False)
    ref = proc(images=[image], return_tensors="pt")
    x = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255
    mine, g = ivb.qwen_vl_patches((x - 0.5) / 0.5, patch=4, merge=2, temporal=2)
    assert ref["image_grid_thw"].tolist() == [[1, g, g]]
    torch.testing.assert_close(mine, ref["pixel_values"].float(), atol=1e-5, rtol=0)


def test_qwen3_vl_context_encoder_trains_the_whole_policy(word_tokenizer):
    torch.manual_seed(0)
    kwargs = {"config": tiny_qwen3_vl_config(), "tokenizer": word_tokenizer}
    policy = ivp.IntentVLAPolicy(tiny(context_encoder="qwen3_vl", context_encoder_kwargs=kwargs))
    assert policy.tokenize([INSTR]).tolist()[0][:2] == [7, 8]  # "push the" in the word tokenizer's vocab
    before, data = one_training_step(policy, make_demos())
    assert changed(policy, before, "context_encoder.vlm.language_model.")  # q_psi trains (as the paper)
    assert changed(policy, before, "context_encoder.vlm.visual.")
    assert not changed(policy, before, "history_encoder.")  # g_phi frozen
    policy.eval()
    policy.reset()
    assert policy.select_action({"image": make_demos()["images"][0], "proprio": np.zeros(3)}).shape == (3,)
    # the raw-history baseline feeds its past frames as more images; a frozen VLM must match d_model
    raw = ivp.IntentVLAPolicy(tiny("raw_last", context_encoder="qwen3_vl", context_encoder_kwargs=kwargs))
    raw.set_normalization(tt.normalization_from_demos(make_demos()["proprio"], make_demos()["actions"]))
    assert torch.isfinite(raw.compute_loss(tt.DemoBatches(raw, [make_demos()], 4).batch(torch.arange(3))))
    with pytest.raises(ValueError, match=r"hidden size 32 != d_model 64 with freeze_context_encoder=True"):
        ivp.IntentVLAPolicy(tiny("frame", d_model=64, freeze_context_encoder=True, context_encoder="qwen3_vl",
                               context_encoder_kwargs=kwargs))
    projected = ivp.IntentVLAPolicy(tiny("frame", d_model=64, context_encoder="qwen3_vl", context_encoder_kwargs=kwargs))
    assert isinstance(projected.model.context_encoder.proj, nn.Linear)


def test_timm_vit_with_registers_is_a_frozen_history_encoder():
    extra("timm")
    torch.manual_seed(0)
    vit = {"model_name": "vit_small_patch14_reg4_dinov2", "image_size": 16,
           "model_kwargs": {"patch_size": 8, "embed_dim": 32, "depth": 1, "num_heads": 2}}
    with pytest.raises(ValueError, match=r"gives tokens of width 32; config.history_dim = 64; accepted: history_dim = 32"):
        ivp.IntentVLAPolicy(tiny(history_encoder="timm_vit_reg", history_encoder_kwargs=vit, history_dim=64))
    with pytest.raises(ValueError, match=r"has class token True and 0 register tokens"):
        ivp.IntentVLAPolicy(tiny(history_encoder="timm_vit_reg", history_encoder_kwargs={
            **vit, "model_name": "vit_tiny_patch16_224"}))
    policy = ivp.IntentVLAPolicy(tiny(history_encoder="timm_vit_reg", history_encoder_kwargs=vit))
    demos = make_demos()
    tt.pretrain_history_encoder(policy, demos["images"], demos["geometry"], demos["episode"], demos["step"],
                               frame_steps=1, window_steps=1, frame_batch=4, window_batch=4)
    before, data = one_training_step(policy, demos)
    assert data.frame_tokens.shape == (len(demos["images"]), 5, 32)  # per-frame stage cached
    assert not changed(policy, before, "history_encoder.vit.") and not changed(policy, before, "history_encoder.blocks.")
    assert changed(policy, before, "fusion.") and changed(policy, before, "context_encoder.")

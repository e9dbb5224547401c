"""Tests of the ``vggt`` history encoder (intentvla_backbones.VGGTHistoryEncoder).

On stand-ins for the vggt package (run everywhere): the adapter asks VGGT.from_pretrained for the
aggregator alone where VGGT's constructor takes the head flags (enable_camera, ...) and makes the
plain call where it does not, and a bf16 aggregator takes float32 frames outside autocast.

On the real vggt code (run where vggt is installed; it is not on PyPI, so CI skips them and says
why): a tiny real Aggregator (2 layers, width 32, conv patch embedding, 28 px) inside a real VGGT
is saved with save_pretrained, loaded through the adapter, and trains and samples a policy.
VGGT's own constructor fixes 24 layers, 16 heads and a ViT-L patch embedding, so while the tiny
model is saved and loaded the name ``Aggregator`` in vggt.models.vggt points at a factory that
builds the real class at the small size. Nothing is downloaded.
"""
import importlib.util
import sys
import types

import numpy as np
import pytest
import torch
import torch.nn as nn

import intentvla_backbones as ivb
import intentvla_policy as ivp

torch.set_num_threads(2)


def vggt_installed() -> bool:
    """Whether vggt's model module can be found (vggt is a namespace package: a leftover empty
    ``vggt`` folder on sys.path, as ``pip uninstall vggt`` can leave, makes ``vggt`` alone findable)."""
    try:
        return importlib.util.find_spec("vggt.models.vggt") is not None
    except ImportError:
        return False


HAS_VGGT = vggt_installed()
needs_vggt = pytest.mark.skipif(not HAS_VGGT, reason=f"the vggt package is not installed: {ivb.VGGT_INSTALL}")

HEADS = ("camera_head", "point_head", "depth_head", "track_head")
# the tiny policy config, demos and one-training-step helpers of the backbone-hook tests
from test_backbone_hooks import changed, make_demos, one_training_step, tiny  # noqa: E402


# ----------------------------------------------------------------------------- stand-ins (run everywhere)
class StandInAggregator(nn.Module):
    """VGGT's aggregator layout: a list of per-layer tokens (B, K, 5 + P, 2C) and
    patch_start_idx = 5; a conv patch embedding, so bf16 weights reject float32 frames."""

    def __init__(self, c=16, patch=14):
        super().__init__()
        self.special = nn.Parameter(torch.randn(2, 5, c))
        self.patch = nn.Conv2d(3, c, patch, patch)

    def forward(self, images):
        b, k = images.shape[:2]
        p = self.patch(images.flatten(0, 1)).flatten(2).transpose(1, 2).view(b, k, -1, self.patch.out_channels)
        special = self.special[(torch.arange(k) > 0).long()].expand(b, -1, -1, -1).to(p.dtype) + p.mean(2, keepdim=True)
        tokens = torch.cat([special, p], 2)
        return [torch.cat([tokens, tokens.cumsum(1)], -1)], 5



@pytest.fixture
def fake_vggt(monkeypatch):
    """A stand-in for the vggt package: VGGT.from_pretrained gives an aggregator with VGGT's
    output layout (a list of per-layer tokens (B, K, 5 + P, 2C), patch_start_idx = 5)."""
    class VGGT(nn.Module):
        def __init__(self):
            super().__init__()
            self.aggregator = StandInAggregator()

        @classmethod
        def from_pretrained(cls, name):
            assert name == "facebook/VGGT-1B"
            return cls()

    for name in ("vggt", "vggt.models"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    module = types.ModuleType("vggt.models.vggt")
    module.VGGT = VGGT
    monkeypatch.setitem(sys.modules, "vggt.models.vggt", module)


def test_the_vggt_adapter_trains_the_policy_with_a_frozen_aggregator(fake_vggt):
    torch.manual_seed(0)
    with pytest.raises(ValueError, match=r"history encoder 'vggt': U_t has shape \(1, 20, 32\) .* = \(1, 20, 64\)"):
        ivp.IntentVLAPolicy(tiny(history_encoder="vggt", history_dim=64, history_encoder_kwargs={"image_size": 28}))
    policy = ivp.IntentVLAPolicy(tiny(history_encoder="vggt", history_encoder_kwargs={"image_size": 28}))
    before, data = one_training_step(policy, make_demos())
    assert data.frame_tokens is None
    assert not changed(policy, before, "history_encoder.") and changed(policy, before, "history_projection.")


class NewVGGT(nn.Module):
    """VGGT from July 2025 on: the four heads can be left out. from_pretrained passes its keyword
    arguments to the constructor, as huggingface_hub's PyTorchModelHubMixin does."""
    calls: list = []

    def __init__(self, img_size=518, patch_size=14, embed_dim=1024,
                 enable_camera=True, enable_point=True, enable_depth=True, enable_track=True):
        super().__init__()
        self.aggregator = StandInAggregator()
        for name, on in zip(HEADS, (enable_camera, enable_point, enable_depth, enable_track)):
            setattr(self, name, nn.Linear(2, 2) if on else None)

    @classmethod
    def from_pretrained(cls, name, **model_kwargs):
        cls.calls.append((name, model_kwargs))
        model = cls(**model_kwargs)  # a TypeError for keywords the constructor does not take
        cls.built.append(model)
        return model


class OldVGGT(NewVGGT):
    """VGGT of March 2025: no head flags; every head is built."""

    def __init__(self, img_size=518, patch_size=14, embed_dim=1024):
        super().__init__(img_size, patch_size, embed_dim)


@pytest.fixture(params=[NewVGGT, OldVGGT], ids=["with head flags", "without head flags"])
def stand_in_vggt(request, monkeypatch):
    """vggt.models.vggt.VGGT is one of the stand-ins; yields that class."""
    cls = request.param
    monkeypatch.setattr(cls, "calls", [], raising=False)
    monkeypatch.setattr(cls, "built", [], raising=False)
    for name in ("vggt", "vggt.models"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    module = types.ModuleType("vggt.models.vggt")
    module.VGGT = cls
    monkeypatch.setitem(sys.modules, "vggt.models.vggt", module)
    return cls


def test_the_heads_are_left_out_where_vggt_can_leave_them_out(stand_in_vggt):
    encoder = ivb.VGGTHistoryEncoder(tiny(), model_name_or_path="a/folder", image_size=28)
    [(name, kwargs)] = stand_in_vggt.calls
    [model] = stand_in_vggt.built
    assert name == "a/folder" and encoder.aggregator is model.aggregator
    if stand_in_vggt is NewVGGT:
        assert kwargs == {flag: False for flag in ivb.VGGT_HEAD_FLAGS}
        assert all(getattr(model, h) is None for h in HEADS)
    else:
        assert kwargs == {}
        assert all(isinstance(getattr(model, h), nn.Linear) for h in HEADS)
        with pytest.raises(TypeError, match="enable_camera"):  # what passing the flags would do
            stand_in_vggt.from_pretrained("a/folder", enable_camera=False)
    assert ivb.vggt_aggregator_only_kwargs(stand_in_vggt) == kwargs


def test_a_bf16_aggregator_takes_float32_frames_outside_autocast(stand_in_vggt):
    encoder = ivb.VGGTHistoryEncoder(tiny(autocast_dtype="bf16"), image_size=28)
    assert {p.dtype for p in encoder.aggregator.parameters()} == {torch.bfloat16}  # frozen under bf16
    frames = torch.rand(2, 4, 3, 16, 16)  # float32, no autocast
    with pytest.raises(RuntimeError, match="should be the same"):  # what the adapter has to avoid
        encoder.aggregator(frames)
    u = encoder(frames)
    assert u.shape == (2, 20, 32) and u.dtype == torch.float32 and torch.isfinite(u).all()


def test_a_missing_vggt_names_the_install_line(monkeypatch):
    for name in ("vggt", "vggt.models", "vggt.models.vggt"):  # importing them raises ImportError
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError, match=r"needs the vggt package: pip install einops==\S+ huggingface_hub==\S+ "
                                          r"safetensors==\S+ && pip install --no-deps git\+https://github.com/"
                                          r"facebookresearch/vggt \(vggt is not on PyPI"):
        ivp.IntentVLAPolicy(tiny(history_encoder="vggt", history_dim=32))


# ----------------------------------------------------------------------------- the real vggt code
@pytest.fixture
def tiny_vggt_folder(tmp_path, monkeypatch):
    """A real VGGT around a real 2-layer Aggregator of width 32 (U_t width 64, 28 px frames: 2 x 2
    patches of 14 px), saved with save_pretrained. While the test runs, VGGT's constructor builds
    its Aggregator at that size. Returns (folder, the saved aggregator's state dict)."""
    from vggt.models import vggt as vggt_module
    from vggt.models.aggregator import Aggregator

    def small_aggregator(img_size, patch_size, embed_dim):  # VGGT passes these three
        return Aggregator(img_size=img_size, patch_size=patch_size, embed_dim=embed_dim, depth=2, num_heads=2,
                          patch_embed="conv")

    monkeypatch.setattr(vggt_module, "Aggregator", small_aggregator)
    torch.manual_seed(0)
    model = vggt_module.VGGT(img_size=28, patch_size=14, embed_dim=32,
                             **ivb.vggt_aggregator_only_kwargs(vggt_module.VGGT))
    for head in HEADS:  # vggt without the head flags builds them (115 M parameters here): not saved
        setattr(model, head, None)
    folder = tmp_path / "tiny_vggt"
    model.save_pretrained(folder)
    return str(folder), {k: v.clone() for k, v in model.aggregator.state_dict().items()}


@needs_vggt
def test_the_real_vggt_aggregator_loads_trains_and_samples_a_policy(tiny_vggt_folder, monkeypatch):
    from vggt.models.aggregator import Aggregator
    from vggt.models.vggt import VGGT
    folder, saved = tiny_vggt_folder
    built = []
    load = VGGT.from_pretrained

    def spy(name, **kwargs):
        built.append(load(name, **kwargs))
        return built[-1]

    monkeypatch.setattr(VGGT, "from_pretrained", spy)
    torch.manual_seed(0)
    kwargs = {"model_name_or_path": folder, "image_size": 28}
    policy = ivp.IntentVLAPolicy(tiny(history_encoder="vggt", history_dim=64, history_encoder_kwargs=kwargs))
    aggregator = policy.model.history_encoder.aggregator
    assert isinstance(aggregator, Aggregator) and len(aggregator.frame_blocks) == 2
    heads_off = bool(ivb.vggt_aggregator_only_kwargs(VGGT))
    assert all((getattr(built[0], h) is None) == heads_off for h in HEADS)
    loaded = aggregator.state_dict()
    assert loaded.keys() == saved.keys() and all(torch.equal(loaded[k], saved[k]) for k in saved)

    # U_t is tokens 0..4 of every frame in the aggregator's last layer
    frames = torch.rand(1, 4, 3, 28, 28)
    with torch.no_grad():
        result = aggregator(frames)
        layers, start = result[0], result[-1]
        u = policy.model.history_encoder(frames)
    assert start == 5 and layers[-1].shape == (1, 4, 5 + 4, 64)
    torch.testing.assert_close(u, layers[-1][:, :, :5].reshape(1, 20, 64))

    before, data = one_training_step(policy, make_demos())
    assert data.frame_tokens is None  # a whole-window encoder: no per-frame cache
    assert not changed(policy, before, "history_encoder.") and changed(policy, before, "history_projection.")
    policy.eval()
    policy.reset()
    chunks = policy.sample_chunks({"image": make_demos()["images"][0], "proprio": np.zeros(3)}, 2)
    assert chunks.shape == (2, 4, 3) and np.isfinite(chunks).all()


@needs_vggt
def test_the_real_vggt_aggregator_in_bf16_takes_float32_frames(tiny_vggt_folder):
    folder, _ = tiny_vggt_folder
    encoder = ivb.VGGTHistoryEncoder(tiny(autocast_dtype="bf16", history_dim=64), model_name_or_path=folder,
                                     image_size=28)
    assert {p.dtype for p in encoder.aggregator.parameters()} == {torch.bfloat16}
    encoder.eval()
    with torch.no_grad():
        u = encoder(torch.rand(2, 4, 3, 16, 16))
    assert u.shape == (2, 20, 64) and u.dtype == torch.float32 and torch.isfinite(u).all()

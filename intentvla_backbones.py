"""Adapters that plug full-size backbones into IntentVLA-mini's encoder hooks (an optional extra).

    pip install -r requirements-backbones.txt     # transformers, timm (and torchvision for timm)
    # vggt is not on PyPI: install it from source without its pins (VGGT_INSTALL)

Importing this module registers them in intentvla_mini's registries (``register_context_encoder``,
``register_history_encoder``; train_toy.py imports it) as
    qwen3_vl      ``Qwen3VLContextEncoder``     q_psi: Qwen3-VL through transformers; its last
                                                hidden layer is F_t (as StarVLA's QwenGR00T)
    timm_vit_reg  ``TimmViTRegHistoryEncoder``  g_phi: a timm ViT with a class token and 4
                                                registers (DINOv2-with-registers), standing in for VGGT
    vggt          ``VGGTHistoryEncoder``        g_phi: VGGT's aggregator, per frame token 0
                                                (camera) and 1..4 (registers) of its last layer
and chosen by config.context_encoder / history_encoder plus their *_kwargs. The protocols they
follow are written above the registries in intentvla_mini.py.

This module imports only torch and intentvla_mini (its public names; the model file does not
know this one); each adapter imports its library when it is built, and a missing one raises ImportError naming what to install. Nothing here downloads
unless a kwarg names weights to load (model_name_or_path, pretrained=True).
"""
from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import inspect
import os
import sys

import torch
import torch.nn as nn
import torch.nn.functional as F

import intentvla_mini as ivm

Tensor = torch.Tensor
EXTRA = "pip install -r requirements-backbones.txt"
# vggt's own requirements pin numpy<2 (pip would replace numpy 2.x by 1.26.4) and pull opencv-python,
# which the model code never imports: install the three packages the model needs, then vggt without
# its requirements (checked in a fresh venv with torch 2.13.0 and numpy 2.4.6, which stay; `pip check`
# then reports vggt's unmet numpy<2 and opencv-python, which is expected).
VGGT_INSTALL = ("pip install einops==0.8.2 huggingface_hub==2.4.0 safetensors==0.8.0 && "
                "pip install --no-deps git+https://github.com/facebookresearch/vggt "
                "(vggt is not on PyPI; weights: facebook/VGGT-1B)")
VGGT_HEAD_FLAGS = ("enable_camera", "enable_point", "enable_depth", "enable_track")
_TORCHVISION_STUB = None  # keeps the placeholder op schemas alive (a Library deregisters when freed)


def _allow_torchvision_without_ops() -> None:
    """Let ``import torchvision`` succeed where its C++ ops cannot load.

    PyPI's torchvision wheels are built against CUDA torch. Beside a CPU-only torch (this
    project's default) their _C extension does not load, and torchvision's import then fails
    while registering fake kernels for two ops it never defined (``torchvision::nms``, ``::qnms``;
    pytorch/vision#9085). timm imports torchvision, and so does transformers whenever it is
    installed. Where the extension does not load, this defines those two op schemas (without
    kernels: torchvision.ops.nms still fails, as it would anyway) so that the import goes
    through; no adapter uses torchvision's ops. A no-op where torchvision is absent, already
    imported, or has working ops."""
    global _TORCHVISION_STUB
    if _TORCHVISION_STUB is not None or "torchvision" in sys.modules:
        return
    spec = importlib.util.find_spec("torchvision")
    if spec is None or not spec.submodule_search_locations:
        return
    folder = list(spec.submodule_search_locations)[0]
    paths = [os.path.join(folder, "_C" + suffix) for suffix in importlib.machinery.EXTENSION_SUFFIXES]
    path = next((p for p in paths if os.path.exists(p)), None)
    if path is not None:
        try:
            torch.ops.load_library(path)
            return  # the ops load: nothing to work around
        except (ImportError, OSError, RuntimeError):
            pass
    stub = torch.library.Library("torchvision", "FRAGMENT")
    for op in ("nms", "qnms"):
        stub.define(f"{op}(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    _TORCHVISION_STUB = stub


def _import(module: str, adapter: str):
    """Import an optional library for ``adapter``, or raise ImportError naming the extra."""
    _allow_torchvision_without_ops()
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"the {adapter!r} backbone needs the package {module!r}, from the optional "
                          f"extra: {EXTRA} ({type(err).__name__}: {err})") from err


def _weight_dtype(cfg: ivm.IntentVLAConfig, frozen: bool) -> torch.dtype:
    """bfloat16 for a frozen backbone under bf16 autocast (no optimiser state), else float32."""
    return torch.bfloat16 if frozen and cfg.autocast_dtype == "bf16" else torch.float32


def _resize(frames: Tensor, size: tuple[int, int], mode: str) -> Tensor:
    if tuple(frames.shape[-2:]) == tuple(size):
        return frames
    return F.interpolate(frames, size=tuple(size), mode=mode, align_corners=False).clamp(0, 1)


# ============================================================================ q_psi: Qwen3-VL
def qwen_vl_patches(images: Tensor, patch: int, merge: int, temporal: int) -> tuple[Tensor, int]:
    """Normalised square images (N, C, S, S) -> Qwen-VL's flattened patches (N*g*g, C*T*p*p) and
    g = S / p, the grid side: per image, patches in merge-window order (g/m, g/m, m, m), each
    patch as (channel, temporal copy, row, column), the image repeated over T = ``temporal``
    (one still frame is one temporal patch). The layout of transformers' Qwen2-VL / Qwen3-VL
    image processors, so pixel_values can be made on the device without them."""
    n, c, side = images.shape[0], images.shape[1], images.shape[-1]
    p, m, g = patch, merge, images.shape[-1] // patch
    if images.shape[-2] != side or side % (p * m):
        raise ValueError(f"images: got {tuple(images.shape)}; accepted: square, side a multiple of {p * m}")
    x = images.reshape(n, c, g // m, m, p, g // m, m, p).permute(0, 2, 5, 3, 6, 1, 4, 7)
    x = x.unsqueeze(6).expand(-1, -1, -1, -1, -1, -1, temporal, -1, -1)
    return x.reshape(n * g * g, c * temporal * p * p), g


class Qwen3VLContextEncoder(nn.Module):
    """q_psi = Qwen3-VL (transformers' Qwen3VLForConditionalGeneration, whose LM head is
    dropped): F_t is its last hidden layer over [image tokens of each frame ; instruction
    tokens], with the attention mask of the instruction's padding (as StarVLA's QwenGR00T
    conditions GR00T's head), then a linear map to d_model when the widths differ.

    Frames are resized to ``image_size``, normalised with ``image_mean`` / ``image_std`` and cut
    into Qwen's flattened patch layout (what its image processor gives, one temporal patch per
    frame), so no processor download is needed. Instruction ids come from the checkpoint's
    tokenizer (``tokenize``), padded to a fixed length. The proprio is not fed to the VLM (GR00T
    gives it to the action head: config.head_proprio_token). The raw-history variants put each
    extra frame in as one more image. Toy departure: no chat template around the instruction.

    kwargs (config.context_encoder_kwargs), exactly one of the first two:
      model_name_or_path  a local checkpoint folder or hub id, e.g. "Qwen/Qwen3-VL-4B-Instruct"
      config              a Qwen3VLConfig as a dict: a randomly initialised model (tests)
      tokenizer           tokenizer folder or id (default: model_name_or_path)
      image_size          side the frames are resized to (default: the frame side rounded up to
                          a multiple of patch_size * spatial_merge_size)
      image_mean, image_std  per-channel normalisation (Qwen3-VL's processor: 0.5, 0.5)
      max_text_tokens     instruction length T (default: the longest of config.instructions)
      attn_implementation transformers' attention kernel (default "sdpa")
    """

    def __init__(self, cfg: ivm.IntentVLAConfig, n_extra_frames: int = 0, model_name_or_path: str | None = None,
                 config: dict | None = None, tokenizer: str | None = None, image_size: int | None = None,
                 image_mean=(0.5, 0.5, 0.5), image_std=(0.5, 0.5, 0.5), max_text_tokens: int | None = None,
                 attn_implementation: str = "sdpa"):
        super().__init__()
        transformers = _import("transformers", "qwen3_vl")
        if (model_name_or_path is None) == (config is None):
            raise ValueError("qwen3_vl: context_encoder_kwargs needs exactly one of model_name_or_path "
                             "(pretrained weights) or config (a Qwen3VLConfig dict, random weights); got "
                             f"model_name_or_path={model_name_or_path!r}, config={'set' if config else None}")
        source = tokenizer or model_name_or_path
        if source is None:
            raise ValueError("qwen3_vl: no tokenizer; accepted: context_encoder_kwargs['tokenizer'] "
                             "(a tokenizer folder or id) when the model is built from config")
        dtype = _weight_dtype(cfg, cfg.freeze_context_encoder)
        if model_name_or_path is not None:
            full = transformers.Qwen3VLForConditionalGeneration.from_pretrained(
                model_name_or_path, dtype=dtype, attn_implementation=attn_implementation)
        else:
            vl_config = transformers.Qwen3VLConfig(**config)
            vl_config._attn_implementation = attn_implementation
            full = transformers.Qwen3VLForConditionalGeneration(vl_config).to(dtype)
        self.vlm = full.model  # Qwen3VLModel: vision tower + language model
        vc, tc = self.vlm.config.vision_config, self.vlm.config.text_config
        self.image_token_id = int(self.vlm.config.image_token_id)
        self.block_ids = (int(self.vlm.config.vision_start_token_id), int(self.vlm.config.vision_end_token_id))
        self.patch, self.merge, self.temporal = int(vc.patch_size), int(vc.spatial_merge_size), int(vc.temporal_patch_size)
        factor = self.patch * self.merge
        self.image_size = int(image_size or -(-cfg.image_size // factor) * factor)
        if self.image_size % factor:
            raise ivm.bad_value("qwen3_vl image_size", self.image_size, f"a multiple of patch_size * "
                                f"spatial_merge_size = {factor}")
        self.register_buffer("mean", torch.tensor(image_mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(image_std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.tokenizer = transformers.AutoTokenizer.from_pretrained(source)
        if self.tokenizer.pad_token_id is None:
            raise ValueError(f"qwen3_vl: the tokenizer from {source!r} has no pad token; accepted: one with pad_token set")
        self.pad_id = int(self.tokenizer.pad_token_id)
        self.vocab_size = int(tc.vocab_size)
        lengths = [len(self.tokenizer(t, add_special_tokens=False)["input_ids"]) for t in cfg.instructions]
        self.text_len = int(max_text_tokens or max(lengths))
        hidden = int(tc.hidden_size)
        if hidden != cfg.d_model and cfg.freeze_context_encoder:
            raise ValueError(f"qwen3_vl: hidden size {hidden} != d_model {cfg.d_model} with "
                             "freeze_context_encoder=True would freeze a random projection; "
                             f"accepted: d_model = {hidden}, or freeze_context_encoder=False")
        self.proj = nn.Identity() if hidden == cfg.d_model else nn.Linear(hidden, cfg.d_model)

    def tokenize(self, texts: list[str]) -> Tensor:
        """Instructions -> ids (len(texts), T), right-padded with the tokenizer's pad id."""
        out = self.tokenizer(list(texts), add_special_tokens=False, padding="max_length", truncation=True,
                             max_length=self.text_len, return_tensors="pt")
        return out["input_ids"]

    def patchify(self, frames: Tensor) -> tuple[Tensor, int]:
        """Frames (N,3,S,S) in [0,1] -> resized, normalised, ``qwen_vl_patches``."""
        x = (_resize(frames, (self.image_size,) * 2, "bicubic") - self.mean) / self.std
        return qwen_vl_patches(x, self.patch, self.merge, self.temporal)

    def forward(self, image: Tensor, text_ids: Tensor, proprio: Tensor,
                extra_images: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        frames = image[:, None] if extra_images is None else torch.cat([extra_images, image[:, None]], 1)
        b, n_frames = frames.shape[:2]
        pixels, g = self.patchify(frames.flatten(0, 1))
        n_img = g * g // (self.merge * self.merge)
        dev = image.device
        start, end = self.block_ids
        block = torch.tensor([start] + [self.image_token_id] * n_img + [end], device=dev)
        ids = torch.cat([block.repeat(n_frames).expand(b, -1), text_ids], 1)
        keep = torch.cat([torch.ones(b, ids.shape[1] - text_ids.shape[1], dtype=torch.long, device=dev),
                          (text_ids != self.pad_id).long()], 1)
        out = self.vlm(input_ids=ids, attention_mask=keep, pixel_values=pixels,
                       image_grid_thw=torch.tensor([[1, g, g]] * (b * n_frames), device=dev),
                       mm_token_type_ids=(ids == self.image_token_id).int(), use_cache=False)
        feats = self.proj(out.last_hidden_state.float())
        pad = keep == 0
        return feats, (pad if bool(pad.any()) else None)


# ============================================================================ g_phi: timm ViT + registers
class TimmViTRegHistoryEncoder(ivm.HistoryEncoder):
    """g_phi from a timm ViT with a class token and 4 register tokens (DINOv2-with-registers),
    standing in for VGGT: per frame, the ViT's class token is the camera token and its four
    registers the register tokens (prefix tokens 0..4 of its final, normed layer; the patches
    stop here); across frames the same temporal mixing as the toy ``cnn`` encoder
    (``history_mix_layers`` transformer layers over the 5K tokens with a window-position
    embedding), so that the per-frame stage can be cached while the encoder is frozen.
    U_t has the ViT's width: set config.history_dim to it (384 for ViT-S/14).

    kwargs (config.history_encoder_kwargs):
      model_name       a timm architecture (default "vit_small_patch14_reg4_dinov2")
      pretrained       load timm's pretrained weights (downloads unless cached; default False)
      checkpoint_path  a local weights file to load instead (e.g. a downloaded model.safetensors)
      image_size       frames are resized to it (the ViT's img_size; default: timm's default)
      model_kwargs     more timm.create_model overrides (e.g. embed_dim, depth, num_heads, patch_size)
    """

    def __init__(self, cfg: ivm.IntentVLAConfig, model_name: str = "vit_small_patch14_reg4_dinov2",
                 pretrained: bool = False, checkpoint_path: str | None = None, image_size: int | None = None,
                 model_kwargs: dict | None = None):
        timm = _import("timm", "timm_vit_reg")
        super().__init__(cfg)
        kwargs = dict(model_kwargs or {})
        if image_size is not None:
            kwargs["img_size"] = int(image_size)
        self.vit = timm.create_model(model_name, pretrained=pretrained, checkpoint_path=checkpoint_path,
                                     num_classes=0, **kwargs)
        prefix, regs = int(getattr(self.vit, "num_prefix_tokens", 0)), int(getattr(self.vit, "num_reg_tokens", 0))
        if not getattr(self.vit, "has_class_token", False) or regs != ivm.N_REGISTERS or prefix != ivm.N_SPECIAL:
            raise ValueError(f"timm_vit_reg: {model_name!r} has class token "
                             f"{getattr(self.vit, 'has_class_token', False)} and {regs} register tokens; accepted: "
                             "a ViT with a class token and 4 registers (e.g. vit_small_patch14_reg4_dinov2)")
        width = int(self.vit.embed_dim)
        if width != cfg.history_dim:
            raise ValueError(f"timm_vit_reg: {model_name!r} gives tokens of width {width}; config.history_dim = "
                             f"{cfg.history_dim}; accepted: history_dim = {width}")
        self.vit.to(_weight_dtype(cfg, cfg.freeze_history_encoder))
        pcfg = getattr(self.vit, "pretrained_cfg", None) or {}
        self.register_buffer("mean", torch.tensor(pcfg.get("mean", (0.485, 0.456, 0.406))).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(pcfg.get("std", (0.229, 0.224, 0.225))).view(1, 3, 1, 1), persistent=False)
        self.input_size = tuple(self.vit.patch_embed.img_size)
        d_h = cfg.history_dim
        self.token_type = ivm.learned_embedding(1, 1, ivm.N_SPECIAL, d_h)  # camera vs register identity
        self.blocks = nn.ModuleList(ivm.TransformerBlock(d_h, cfg.n_heads, cfg.mlp_ratio)
                                    for _ in range(cfg.history_mix_layers))
        self.norm = nn.LayerNorm(d_h)

    def encode_frames(self, frames: Tensor) -> Tensor:
        x = (_resize(frames, self.input_size, "bicubic") - self.mean) / self.std
        x = x.to(next(self.vit.parameters()).dtype)  # bf16 weights when frozen under bf16
        return self.vit.forward_features(x)[:, : ivm.N_SPECIAL].float()

    mix = ivm.CNNHistoryEncoder.mix  # the toy cnn encoder's temporal mixing, same attributes


# ============================================================================ g_phi: VGGT
def select_camera_and_register_tokens(aggregated_tokens: Tensor, patch_start_idx: int = ivm.N_SPECIAL) -> Tensor:
    """VGGT aggregator output (B, K, P, C), per frame [camera (0) | 4 registers (1..4) | patches
    (patch_start_idx = 5 on)], -> U_t (B, 5K, C): each frame's camera token then its registers,
    oldest frame first (what IntentVLA keeps from VGGT)."""
    if not isinstance(aggregated_tokens, Tensor) or aggregated_tokens.dim() != 4:
        got = tuple(aggregated_tokens.shape) if isinstance(aggregated_tokens, Tensor) else type(aggregated_tokens).__name__
        raise ValueError(f"aggregated_tokens: got {got}; accepted: a tensor (B, K, P, C)")
    b, k, p, c = aggregated_tokens.shape
    if patch_start_idx != ivm.N_SPECIAL or p < ivm.N_SPECIAL:
        raise ValueError(f"patch_start_idx={patch_start_idx}, {p} tokens per frame; accepted: patch_start_idx = "
                         f"{ivm.N_SPECIAL} (1 camera + 4 register tokens first) and at least {ivm.N_SPECIAL} tokens")
    return aggregated_tokens[:, :, : ivm.N_SPECIAL].reshape(b, k * ivm.N_SPECIAL, c)


def vggt_aggregator_only_kwargs(vggt_class) -> dict:
    """``{enable_camera: False, ...}`` where ``vggt_class.__init__`` takes VGGT's four head flags
    (vggt from July 2025 on), so that from_pretrained builds the aggregator alone; ``{}`` where it
    does not (the March 2025 release, which builds every head). The aggregator's weights load the
    same either way (from_pretrained loads non-strictly: the heads' weights are skipped)."""
    try:
        params = inspect.signature(vggt_class.__init__).parameters
    except (TypeError, ValueError):
        return {}
    return {flag: False for flag in VGGT_HEAD_FLAGS} if all(f in params for f in VGGT_HEAD_FLAGS) else {}


class VGGTHistoryEncoder(nn.Module):
    """g_phi = VGGT's aggregator (the paper's frozen VGGT-1B): the window's K frames go in
    together, oldest first (the first is VGGT's reference frame), and U_t is token 0 (camera)
    and tokens 1..4 (registers) of every frame in the aggregator's last layer. Its camera,
    depth, point and track heads are not built where vggt's constructor can leave them out
    (``vggt_aggregator_only_kwargs``; older vggt builds them and they are dropped after loading).
    Frames are cast to the aggregator's dtype (bf16 when frozen under bf16), so the adapter also
    runs outside autocast. Because of its global attention a frame's tokens
    depend on the whole window, so it has no per-frame split: the policy runs it on the window
    frames of every sample (no caching; not for the memory variant). U_t has width 2 x 1024 =
    2048 for VGGT-1B: set config.history_dim = 2048.

    kwargs (config.history_encoder_kwargs):
      model_name_or_path  a local folder or hub id for VGGT.from_pretrained (default "facebook/VGGT-1B")
      image_size          frames are resized to it, a multiple of 14 (default 518, VGGT's)
      samples_per_call    samples per aggregator call (default 1): the aggregator returns the
                          tokens of every layer it keeps, for one 16-frame window at 518 px in
                          bf16 2.16 GB where vggt keeps all 24 layers (releases before May 2026)
                          and 0.36 GB where it keeps layers 4, 11, 17 and 23 only (May 2026 on)
                          (benchmarks/vggt_memory.py)
    """

    def __init__(self, cfg: ivm.IntentVLAConfig, model_name_or_path: str = "facebook/VGGT-1B",
                 image_size: int = 518, samples_per_call: int = 1):
        super().__init__()
        try:
            from vggt.models.vggt import VGGT
        except ImportError as err:
            raise ImportError(f"the 'vggt' history encoder needs the vggt package: {VGGT_INSTALL} "
                              f"({type(err).__name__}: {err})") from err
        if not isinstance(image_size, int) or image_size < 14 or image_size % 14:
            raise ivm.bad_value("vggt image_size", image_size, "a multiple of 14 (VGGT's patch size)")
        if not isinstance(samples_per_call, int) or samples_per_call < 1:
            raise ivm.bad_value("vggt samples_per_call", samples_per_call, "an integer >= 1")
        self.aggregator = VGGT.from_pretrained(model_name_or_path, **vggt_aggregator_only_kwargs(VGGT)).aggregator
        self.aggregator.to(_weight_dtype(cfg, cfg.freeze_history_encoder))
        self.image_size, self.samples_per_call = image_size, samples_per_call

    def forward(self, frames: Tensor) -> Tensor:
        """frames (B, K, 3, S, S) in [0, 1] -> U_t (B, 5K, C)."""
        b, k = frames.shape[:2]
        side = self.image_size
        x = _resize(frames.flatten(0, 1), (side, side), "bilinear").view(b, k, 3, side, side)
        x = x.to(next(self.aggregator.parameters()).dtype)  # bf16 weights when frozen under bf16
        out = []
        for i in range(0, b, self.samples_per_call):
            result = self.aggregator(x[i: i + self.samples_per_call])
            # (tokens per layer, patch_start_idx); some versions return a middle element too, and
            # from May 2026 the list holds None for the layers it does not keep (the last is kept)
            layers, start = result[0], result[-1]
            out.append(select_camera_and_register_tokens(layers[-1], int(start)).float())
        return torch.cat(out)


# The adapters join the model's registries under these names when this module is imported
# (train_toy.py imports it); each one imports its library only when it is built.
ivm.register_context_encoder("qwen3_vl", Qwen3VLContextEncoder)
ivm.register_history_encoder("timm_vit_reg", TimmViTRegHistoryEncoder)
ivm.register_history_encoder("vggt", VGGTHistoryEncoder)

"""IntentVLA-mini: a faithful, scaled-down IntentVLA (paper Sec. 3) in one readable file.

What lives here
    * ``IntentVLAConfig``: every size and switch, one dataclass (JSON round-trip).
    * The model, one ``nn.Module`` per paper equation:
        q_psi(o_t, l) -> F_t          ``CurrentContextEncoder``   (the Qwen3-VL 4B stand-in)
        g_phi(h_t^K)  -> U_t          ``VGGTMiniEncoder`` / ``CNNHistoryEncoder`` (the VGGT-1B stand-in)
        U~_t = LN(W_h U_t), e_t = W_e Pool(U_t)                       ``HistoryProjection``
        F'_t = F_t + sigma(alpha) MHA(LN(F_t), U~_t, U~_t)             ``GatedCrossAttentionFusion``
        C_t = [F'_t ; e_t]                                            ``IntentVLAPolicy.encode_context``
        GR00T / StarVLA flow-matching DiT head                        ``ActionEncoder``, ``DiTBlock``,
                                                                      ``FlowMatchingActionHead``
        X_s = (1 - s) eps + s tau, L_flow, p(s), Euler sampler        ``flow_interpolate``,
                                                                      ``flow_matching_loss``,
                                                                      ``sample_flow_time``, ``euler_sample``
    * Hooks for full-size backbones: q_psi and g_phi are chosen by name from two registries
      (``CONTEXT_ENCODER_REGISTRY``, ``HISTORY_ENCODER_REGISTRY``; protocols beside them), the
      toys above being the default entries, checked against the model when it is built.
    * The baselines as variants of the same code path (``variant``): frame-only (Qwen3-VL-GR00T),
      raw past frames as extra image tokens (last 4 / 4 uniformly from the last 16), a
      MemoryVLA-style bank (``MemoryBank``, ``GatedMemoryReader``), and an oracle intent token.
    * ``IntentVLAPolicy``: the LeRobot-style API (``reset``, ``select_action``, ``sample_chunks``,
      ``save_pretrained``, ``from_pretrained``; for the evaluation: ``queue_empty``,
      ``last_chunk``, ``history_ablation``) and the training-side entry points
      (``compute_loss``, ``compute_normalization``, ``set_normalization``,
      ``encode_history_frames``).
    * Data helpers shared by training and inference so that both see the same history:
      ``WindowSpec`` / ``history_indices`` (the window rule with episode-start padding),
      ``chunk_indices``, ``build_memory_banks``, ``DemoData`` (demo arrays -> ``compute_loss``
      batches) and ``pretrain_history_encoder`` (the geometry pretraining, no intent labels).

What does not live here
    Training loops, closed-loop evaluation, ICC-L2 / P_switch analysis: ``train_toy.py``.
    The environments and demos: ``toy_env.py``.
    The adapters over real backbones (Qwen3-VL, a timm ViT with registers, VGGT), an optional
    extra: ``intentvla_backbones.py``.

Where the toy departs from the paper (each is repeated beside its code)
    * No pretrained VLM: q_psi is a small conv stem + a few transformer layers over image
      patch, keypoint (spatial softmax), word and proprio tokens, taught where things are by a
      short geometry pretraining (``pretrain_context_encoder``) in place of the VLM's own
      pretraining, then trained with the policy as the paper trains its VLM. No pretrained VGGT: g_phi is a small encoder with VGGT's token
      layout (1 camera + 4 register tokens per frame) that we pretrain on toy geometry
      (``pretrain_history_encoder``) and then freeze, as the paper freezes VGGT.
    * To let a frozen g_phi be computed once per dataset frame (the 2-core CPU budget), its
      per-frame stage (``encode_frames``) is separated from its cross-frame stage (``mix``);
      in ``vggt_mini`` the global attention runs over the camera and register tokens only.

Training side in five lines (what train_toy.py is meant to do)
    policy = IntentVLAPolicy(IntentVLAConfig(variant="intent", instructions=(demos.instruction,)))
    policy.set_normalization(IntentVLAPolicy.compute_normalization(demos))
    pretrain_context_encoder(policy, demos.images, demos.geometry)
    pretrain_history_encoder(policy, demos.images, demos.geometry, demos.episode, demos.step)
    data = DemoData(policy, demos); opt = make_optimizer(policy.parameters(), 1e-3)
    loss = policy.compute_loss(data.batch(rows)); loss.backward(); opt.step()   # per step
    Keep the learning rate constant for the first ~1,000 steps: in a prototype an early decay
    stopped the policy from ever learning to read its history.

Conventions
    Flow time s follows GR00T: s = 1 is the data end, s = 0 the noise end. Images enter as
    uint8 (..., S, S, 3) or as float (..., 3, S, S) in [0, 1]; ``prepare_images`` converts once.
    Proprio and actions enter in env units; the policy normalises them with statistics from the
    demos (``compute_normalization``), stored beside the weights.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import os
import re
import tempfile
import time
import warnings
from collections import deque
from typing import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

Tensor = torch.Tensor

VARIANTS = ("frame", "raw_last", "raw_uniform", "memory", "intent", "oracle")
RAW_VARIANTS = ("raw_last", "raw_uniform")
HISTORY_ENCODERS = ("vggt_mini", "cnn")  # the toy kinds of g_phi; every name: HISTORY_ENCODER_REGISTRY
AUTOCAST_DTYPES = ("none", "bf16")
WINDOW_RULES = ("last", "uniform", "stride", "current")
HISTORY_ABLATIONS = ("none", "shuffle", "blank")  # evaluation-time: keep / permute / blank the history
N_SPECIAL = 5  # tokens kept per history frame: 1 camera + 4 registers (as IntentVLA keeps from VGGT)
N_REGISTERS = N_SPECIAL - 1
# The toy tasks' instructions (toy_env.TASKS); the first one is what select_action uses by default.
TOY_INSTRUCTIONS = (
    "move the block to the other pad and then bring it back",
    "cook the item on the other pad and then bring it back",
    "move the block to the other grid",
    "move the block to the opposite grid",
)
CONFIG_FILE, NORM_FILE, WEIGHTS_FILE = "config.json", "normalization.json", "model.pt"


def _accepted(name: str, value, accepted) -> ValueError:
    """A ValueError that names the bad value and what is accepted."""
    return ValueError(f"{name}={value!r}; accepted: {accepted}")


# ============================================================================ configuration
@dataclasses.dataclass
class IntentVLAConfig:
    """Every size and switch of IntentVLA-mini; ``variant`` picks the model (see ``VARIANTS``)."""

    variant: str = "intent"
    """One of VARIANTS: frame | raw_last | raw_uniform | memory | intent | oracle."""
    # --- observation and action format (fixed by toy_env.py)
    image_size: int = 48
    """Side S of the square RGB frames the policy is fed (a multiple of 8)."""
    proprio_dim: int = 3
    """Width of the proprio vector [agent_x, agent_y, gripper]."""
    action_dim: int = 3
    """d_a: width of one action [target_x, target_y, grip]."""
    geometry_dim: int = 13
    """G: width of the per-frame geometry target used only by the two geometry pretrainings
    (toy_env.AliasedTableEnv.geometry: agent, object, place centres, gripper state). The
    gripper state is in it because a history encoder pretrained on positions alone hardly
    encoded the ring's colour, the one cue of a release on the far pad (0.66 -> 0.88 success
    on MoveBlockOutAndBack, seed 0, when it was added)."""
    instructions: tuple = TOY_INSTRUCTIONS
    """Instructions the word-level tokenizer is built from; the first is select_action's default."""
    num_intents: int = 4
    """Number of intent ids the oracle variant can embed."""
    # --- chunking
    chunk_size: int = 8
    """H: actions per predicted chunk (GR00T's LIBERO setting)."""
    n_action_steps: int = 4
    """r: actions executed from each chunk before replanning (1 <= r <= H)."""
    # --- current-context encoder q_psi and the shared width d
    context_encoder: str = "toy"
    """q_psi by its name in CONTEXT_ENCODER_REGISTRY: toy (CurrentContextEncoder) or qwen3_vl (extra)."""
    context_encoder_kwargs: dict = dataclasses.field(default_factory=dict)
    """Keyword arguments of the context encoder's factory (JSON; none for toy), e.g. model_name_or_path."""
    freeze_context_encoder: bool = False
    """Freeze q_psi; the paper trains its Qwen3-VL jointly with the policy (StarVLA's recipe)."""
    d_model: int = 64
    """d: width of the current-context tokens, the fused context and the DiT."""
    n_heads: int = 4
    """Attention heads everywhere (d_model and history_dim must be multiples)."""
    context_keypoints: int = 16
    """Keypoint tokens per frame in the current-context encoder: spatial-softmax positions of
    this many feature maps at S/2 (0: patch tokens only; see CurrentContextEncoder)."""
    n_context_layers: int = 2
    """Transformer layers of the current-context encoder."""
    mlp_ratio: int = 2
    """Hidden width of every feed-forward block, as a multiple of its input width."""
    # --- history encoder g_phi and its window h_t^K
    history_encoder: str = "vggt_mini"
    """g_phi by its name in HISTORY_ENCODER_REGISTRY: the toys vggt_mini (alternating frame-wise /
    global attention) or cnn (keypoints), which learn the history equally fast once pretrained
    (vggt_mini is the paper's structure); or, with the extra, timm_vit_reg or vggt."""
    history_encoder_kwargs: dict = dataclasses.field(default_factory=dict)
    """Keyword arguments of the history encoder's factory (JSON; none for the toys)."""
    history_dim: int = 64
    """d_h: width of the history tokens U_t."""
    history_image_size: int = 24
    """The history encoder sees frames average-pooled to this size (a divisor of image_size)."""
    history_patch_size: int = 4
    """vggt_mini: pixels per patch side at history_image_size (a power of 2): 24 / 4 = 6x6 patches."""
    history_k: int = 16
    """K: number of history frames (the paper's best K = 16)."""
    history_window: str = "last"
    """Window rule: last (t-K..t-1) | uniform (K evenly spaced in t-L..t-1) | stride | current."""
    history_span: int = 16
    """L: the span the 'uniform' rule spreads its K frames over."""
    history_stride: int = 2
    """Step between frames for the 'stride' rule."""
    history_include_current: bool = False
    """Append the current frame o_t to the history window (the paper's h_t^K excludes it)."""
    history_frame_layers: int = 1
    """vggt_mini: frame-wise attention layers over [camera, registers, patches] of one frame."""
    history_mix_layers: int = 2
    """Cross-frame layers (vggt_mini: global+frame-wise pairs; cnn: temporal transformer layers)."""
    freeze_history_encoder: bool = True
    """Freeze g_phi (after pretrain_history_encoder) as the paper freezes VGGT; False trains it
    jointly from scratch. Measured (benchmarks/history_learnability.py, 200 demos, 2 seeds):
    pretrained + frozen beat frame-only's held-out loss from step 100-200 on; joint training
    tracked frame-only for 600 steps at 5-8x the wall time per step."""
    use_intent_token: bool = True
    """Append e_t to the context (False: the 'fusion only' ablation)."""
    gate_init: float = 0.0
    """Initial alpha of the fusion gate: sigma(0) = 0.5, the history path starts half open."""
    # --- raw-history baselines
    raw_k: int = 4
    """Frames fed as extra image tokens by raw_last / raw_uniform (the paper: 4)."""
    raw_span: int = 16
    """raw_uniform spreads its raw_k frames evenly over the last raw_span steps (the paper: 16)."""
    # --- memory baseline
    memory_length: int = 16
    """MemoryVLA bank length: beyond it the most similar adjacent entries are merged."""
    # --- flow-matching action head
    n_dit_layers: int = 4
    """DiT blocks; even ones cross-attend to C_t, odd ones self-attend (GR00T interleaving)."""
    head_proprio_token: bool = True
    """Prepend a proprio token to the action tokens in the DiT (GR00T's state token)."""
    flow_repeats: int = 1
    """Fresh (noise, s) draws per sample and step, sharing one context (StarVLA repeats 4-8)."""
    num_inference_steps: int = 4
    """N: Euler steps from noise to a chunk (GR00T: 4)."""
    flow_beta_alpha: float = 1.5
    """alpha of GR00T's Beta(alpha, beta) flow-time law."""
    flow_beta_beta: float = 1.0
    """beta of GR00T's Beta(alpha, beta) flow-time law."""
    flow_s_cap: float = 0.999
    """GR00T's noise_s: u is capped at it and s = (cap - u) / cap."""
    # --- where it runs (the one place device and precision are chosen)
    device: str = "cpu"
    """torch device of the weights and batches: cpu | cuda | cuda:N; the policy moves there when built."""
    autocast_dtype: str = "none"
    """Mixed precision of every forward pass: none | bf16 (torch.autocast; trained weights stay
    float32, frozen full-size backbones are loaded in bfloat16)."""

    def __post_init__(self):
        self.instructions = tuple(self.instructions)
        if self.variant not in VARIANTS:
            raise _accepted("variant", self.variant, VARIANTS)
        for field, registry in (("context_encoder", CONTEXT_ENCODER_REGISTRY),
                                ("history_encoder", HISTORY_ENCODER_REGISTRY)):
            if getattr(self, field) not in registry:
                raise _accepted(field, getattr(self, field), f"a registered name {tuple(registry)}")
            kwargs = getattr(self, field + "_kwargs")
            try:
                json.dumps(kwargs)
                ok = isinstance(kwargs, dict) and all(isinstance(k, str) for k in kwargs)
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise _accepted(field + "_kwargs", kwargs, "a JSON object (dict with str keys and JSON values)")
        if self.autocast_dtype not in AUTOCAST_DTYPES:
            raise _accepted("autocast_dtype", self.autocast_dtype, AUTOCAST_DTYPES)
        try:
            if not isinstance(self.device, str):
                raise TypeError
            torch.device(self.device)
        except (RuntimeError, TypeError):
            raise _accepted("device", self.device, "a torch device string: cpu, cuda, cuda:N") from None
        if self.history_window not in WINDOW_RULES:
            raise _accepted("history_window", self.history_window, WINDOW_RULES)
        positive = ("proprio_dim", "action_dim", "geometry_dim", "num_intents", "chunk_size",
                    "d_model", "n_heads", "n_context_layers", "mlp_ratio", "history_dim",
                    "history_k", "history_span", "history_stride", "history_frame_layers",
                    "history_mix_layers", "raw_k", "raw_span", "n_dit_layers", "flow_repeats",
                    "num_inference_steps")
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise _accepted(name, value, "an integer >= 1")
        if not isinstance(self.context_keypoints, int) or self.context_keypoints < 0:
            raise _accepted("context_keypoints", self.context_keypoints, "an integer >= 0")
        if not isinstance(self.n_action_steps, int) or not 1 <= self.n_action_steps <= self.chunk_size:
            raise _accepted("n_action_steps", self.n_action_steps,
                            f"an integer r with 1 <= r <= chunk_size H = {self.chunk_size}")
        if not isinstance(self.image_size, int) or self.image_size < 16 or self.image_size % 8:
            raise _accepted("image_size", self.image_size, "a multiple of 8, >= 16")
        hs, ps = self.history_image_size, self.history_patch_size
        if not isinstance(hs, int) or hs < 8 or hs % 4 or self.image_size % hs:
            raise _accepted("history_image_size", hs,
                            f"a multiple of 4, >= 8, dividing image_size = {self.image_size}")
        if not isinstance(ps, int) or ps < 2 or ps & (ps - 1) or hs % ps:
            raise _accepted("history_patch_size", ps, f"a power of 2 >= 2 dividing history_image_size = {hs}")
        for name in ("d_model", "history_dim"):
            if getattr(self, name) % self.n_heads:
                raise _accepted(name, getattr(self, name), f"a multiple of n_heads = {self.n_heads}")
        if self.history_window == "uniform" and self.history_k > self.history_span:
            raise _accepted("history_k", self.history_k,
                            f"<= history_span = {self.history_span} for the 'uniform' rule")
        if self.variant == "raw_uniform" and self.raw_k > self.raw_span:
            raise _accepted("raw_k", self.raw_k, f"<= raw_span = {self.raw_span}")
        if not isinstance(self.memory_length, int) or self.memory_length < 2:
            raise _accepted("memory_length", self.memory_length, "an integer >= 2")
        if self.variant == "memory" and not self.freeze_history_encoder:
            raise _accepted("freeze_history_encoder", False,
                            "True for the memory variant (its bank holds precomputed entries)")
        if not self.instructions or not all(isinstance(s, str) and s.strip() for s in self.instructions):
            raise _accepted("instructions", self.instructions, "a non-empty list of non-empty strings")
        if not 0.0 < self.flow_s_cap <= 1.0 or self.flow_beta_alpha <= 0 or self.flow_beta_beta <= 0:
            raise ValueError(f"flow_s_cap={self.flow_s_cap}, flow_beta_alpha={self.flow_beta_alpha}, "
                             f"flow_beta_beta={self.flow_beta_beta}; accepted: 0 < cap <= 1, alpha, beta > 0")

    def encoder_window(self) -> "WindowSpec":
        """The window g_phi reads (intent) and is pretrained on."""
        return WindowSpec(self.history_k, self.history_window, self.history_span,
                          self.history_stride, self.history_include_current)

    def variant_window(self) -> "WindowSpec | None":
        """The frames a variant reads besides o_t; None for frame, memory (a bank) and oracle."""
        if self.variant == "intent":
            return self.encoder_window()
        if self.variant == "raw_last":
            return WindowSpec(self.raw_k, "last")
        if self.variant == "raw_uniform":
            return WindowSpec(self.raw_k, "uniform", span=self.raw_span)
        return None

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["instructions"] = list(self.instructions)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "IntentVLAConfig":
        if not isinstance(d, dict):
            raise ValueError(f"config must be a JSON object; got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown config fields {unknown}; accepted: {sorted(known)}")
        return cls(**d)


# ============================================================================ history windows
@dataclasses.dataclass(frozen=True)
class WindowSpec:
    """Which past frames a window holds, as offsets from t (oldest first).

    last:    t-K, ..., t-1                     (the paper's h_t^K = o_{t-K:t-1})
    uniform: K steps evenly spaced over t-L .. t-1 (rounded; deterministic, so training and
             inference agree; L=16, K=4 gives t-16, t-11, t-6, t-1)
    stride:  t-1-stride*(K-1), ..., t-1-stride, t-1
    current: t only (the 'history encoder on the current frame only' ablation; K is ignored)
    include_current appends t. Steps before the episode start are clamped to 0: the window is
    padded at the start by repeating the first frame (as LeRobot pads its observation deque).
    """

    k: int
    rule: str = "last"
    span: int = 16
    stride: int = 2
    include_current: bool = False

    def offsets(self) -> np.ndarray:
        k = self.k
        if self.rule not in WINDOW_RULES:
            raise _accepted("window rule", self.rule, WINDOW_RULES)
        if k < 1:
            raise _accepted("K", k, "an integer >= 1")
        if self.rule == "last":
            off = -np.arange(k, 0, -1)
        elif self.rule == "uniform":
            if k > self.span:
                raise _accepted("K", k, f"<= span L = {self.span} for the 'uniform' rule")
            off = -np.round(np.linspace(self.span, 1, k)).astype(np.int64)
        elif self.rule == "stride":
            off = -(1 + self.stride * np.arange(k - 1, -1, -1))
        else:  # current
            return np.zeros(1, np.int64)
        if self.include_current:
            off = np.append(off, 0)
        return off.astype(np.int64)

    @property
    def n_frames(self) -> int:
        return len(self.offsets())

    @property
    def max_back(self) -> int:
        """How many steps back the oldest frame can lie."""
        return int(-self.offsets().min())

    def steps(self, t) -> np.ndarray:
        """Episode steps of the window frames for current step(s) t: (len(t), n_frames)."""
        t = np.asarray(t, np.int64).reshape(-1, 1)
        return np.maximum(t + self.offsets()[None], 0)


def _episode_bounds(episode: np.ndarray, step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the dataset index of its episode's first and last row. Rows of an episode
    must be contiguous and ordered by step 0, 1, 2, ... (as toy_env.collect_demos writes them)."""
    episode = np.asarray(episode).reshape(-1)
    step = np.asarray(step, np.int64).reshape(-1)
    if len(episode) != len(step) or len(step) == 0:
        raise ValueError(f"episode ({len(episode)}) and step ({len(step)}) must be non-empty and equally long")
    new = np.ones(len(step), bool)
    new[1:] = episode[1:] != episode[:-1]
    if np.any(step[new] != 0) or np.any(np.diff(step)[~new[1:]] != 1):
        raise ValueError("rows of each episode must be contiguous with steps 0, 1, 2, ...; "
                         "got an episode that starts above 0 or skips a step")
    starts = np.flatnonzero(new)
    ends = np.append(starts[1:], len(step)) - 1
    run = np.cumsum(new) - 1
    return starts[run], ends[run]


def history_indices(episode: np.ndarray, step: np.ndarray, spec: WindowSpec) -> np.ndarray:
    """Dataset indices (N, n_frames) of every row's history window, padded at the episode start
    with the first frame. select_action applies the same ``spec.steps`` to its frame buffer."""
    start, _ = _episode_bounds(episode, step)
    return start[:, None] + spec.steps(np.asarray(step, np.int64))


def chunk_indices(episode: np.ndarray, step: np.ndarray, horizon: int) -> np.ndarray:
    """Dataset indices (N, H) of every row's target chunk a_t..a_{t+H-1}, padded past the
    episode end by repeating its last action (as GR00T / LeRobot pad)."""
    _, end = _episode_bounds(episode, step)
    idx = np.arange(len(end))[:, None] + np.arange(horizon)[None]
    return np.minimum(idx, end[:, None])


# ============================================================================ small pieces
class WordTokenizer:
    """Word-level tokenizer built from instruction strings: ids 0 <pad>, 1 <unk>, then words."""

    PAD, UNK = 0, 1

    def __init__(self, instructions):
        words = sorted({w for s in instructions for w in self.split(s)})
        self.vocab = ["<pad>", "<unk>"] + words
        self.index = {w: i for i, w in enumerate(self.vocab)}
        self.max_len = max(len(self.split(s)) for s in instructions)

    @staticmethod
    def split(text: str) -> list[str]:
        return re.findall(r"[a-z0-9]+", text.lower())

    def unknown_words(self, text: str) -> list[str]:
        return [w for w in self.split(text) if w not in self.index]

    def encode(self, text: str) -> list[int]:
        ids = [self.index.get(w, self.UNK) for w in self.split(text)][: self.max_len]
        return ids + [self.PAD] * (self.max_len - len(ids))


def sinusoidal_embedding(x: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """phi(x) = [sin(x w_i) ; cos(x w_i)], w_i = max_period^(-i / (dim/2)); x (...,) -> (..., dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=x.device) / half)
    args = x.float()[..., None] * freqs
    emb = torch.cat([torch.sin(args), torch.cos(args)], -1)
    return F.pad(emb, (0, dim - 2 * half))


class Attention(nn.Module):
    """Multi-head attention; keys default to the queries' input (self-attention), values to the keys."""

    def __init__(self, dim: int, n_heads: int, kv_dim: int | None = None):
        super().__init__()
        kv_dim = kv_dim or dim
        self.n_heads = n_heads
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(kv_dim, dim), nn.Linear(kv_dim, dim)
        self.out = nn.Linear(dim, dim)

    def split_heads(self, x: Tensor, keys: Tensor | None = None,
                    values: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Q, K, V projected and split into heads: (B, h, N, d/h), (B, h, M, d/h), (B, h, M, d/h)."""
        keys = x if keys is None else keys
        values = keys if values is None else values
        return tuple(proj(t).view(t.shape[0], t.shape[1], self.n_heads, -1).transpose(1, 2)
                     for proj, t in ((self.q, x), (self.k, keys), (self.v, values)))

    def forward(self, x: Tensor, keys: Tensor | None = None, values: Tensor | None = None,
                key_padding_mask: Tensor | None = None) -> Tensor:
        q, k, v = self.split_heads(x, keys, values)
        # key_padding_mask: True marks padding; SDPA's boolean mask marks what may be attended.
        mask = None if key_padding_mask is None else ~key_padding_mask[:, None, None, :]
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out(o.transpose(1, 2).flatten(2))


def mlp(dim: int, ratio: int, out_dim: int | None = None) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, ratio * dim), nn.GELU(), nn.Linear(ratio * dim, out_dim or dim))


class TransformerBlock(nn.Module):
    """Pre-LN block: x += Attn(LN x); x += FF(LN x)."""

    def __init__(self, dim: int, n_heads: int, mlp_ratio: int):
        super().__init__()
        self.norm1, self.attn = nn.LayerNorm(dim), Attention(dim, n_heads)
        self.norm2, self.ff = nn.LayerNorm(dim), mlp(dim, mlp_ratio)

    def forward(self, x: Tensor, key_padding_mask: Tensor | None = None) -> Tensor:
        x = x + self.attn(self.norm1(x), key_padding_mask=key_padding_mask)
        return x + self.ff(self.norm2(x))


def conv_stem(channels: tuple[int, ...]) -> nn.Sequential:
    """Stride-2 3x3 convolutions (one per channel step), GELU between: S -> S / 2^(len-1)."""
    layers: list[nn.Module] = []
    for i, (c_in, c_out) in enumerate(zip(channels[:-1], channels[1:])):
        layers.append(nn.Conv2d(c_in, c_out, 3, stride=2, padding=1))
        if i < len(channels) - 2:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


def _param(*shape: int, std: float = 0.02) -> nn.Parameter:
    return nn.Parameter(torch.randn(*shape) * std)


def sincos_2d(side: int, dim: int) -> Tensor:
    """Fixed 2D sin-cos position embedding (1, side*side, dim), as MAE / ViT use: half the
    channels encode the row, half the column. Measured here: with only a small learned position
    embedding, vggt_mini's camera token did not learn the agent or block position in 300
    single-frame pretraining steps (R^2 ~ 0); with this added it did (R^2 0.5-0.97 by step 240)."""
    coords = torch.arange(side, dtype=torch.float32)
    rows = sinusoidal_embedding(coords, dim // 2, max_period=100.0)
    cols = sinusoidal_embedding(coords, dim - dim // 2, max_period=100.0)
    return torch.cat([rows[:, None].expand(side, side, -1), cols[None].expand(side, side, -1)], -1).reshape(1, side * side, dim)


def prepare_images(images, image_size: int, name: str = "images", lead_dims: int = 1) -> Tensor:
    """Check and convert frames: uint8 (..., S, S, 3) -> float (..., 3, S, S) in [0, 1]; float
    (..., 3, S, S) passes through, checked (finite). ``lead_dims`` leading dims, e.g. 1 for
    (N, ...), 2 for (B, K, ...). Anything else raises ValueError naming what was given."""
    S = image_size
    x = images if isinstance(images, Tensor) else torch.as_tensor(np.asarray(images))
    shape = tuple(x.shape)
    lead = "N, " * lead_dims
    accepted = f"uint8 images shaped ({lead}{S}, {S}, 3) or float images shaped ({lead}3, {S}, {S}) in [0, 1]"
    if x.dtype == torch.uint8:
        if x.dim() != lead_dims + 3 or shape[-3:] != (S, S, 3):
            raise ValueError(f"{name}: got uint8 shape {shape}; accepted: {accepted}")
        # contiguous before float: a channels-last float copy makes the small convs slower
        return x.movedim(-1, -3).contiguous().float().div_(255.0)
    if x.is_floating_point():
        if x.dim() != lead_dims + 3 or shape[-3:] != (3, S, S):
            raise ValueError(f"{name}: got float shape {shape}; accepted: {accepted}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name}: contains NaN or inf; accepted: finite values in [0, 1]")
        return x.float()
    raise ValueError(f"{name}: got dtype {x.dtype}; accepted: {accepted}")


def check_finite(x, name: str, shape: tuple) -> Tensor:
    """x as a float32 tensor of exactly ``shape`` with no NaN/inf, else ValueError."""
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, Tensor) else x, dtype=torch.float32)
    if tuple(t.shape) != tuple(shape):
        raise ValueError(f"{name}: got shape {tuple(t.shape)}; accepted: {tuple(shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: contains NaN or inf; accepted: finite values")
    return t


# ============================================================================ q_psi
class CurrentContextEncoder(nn.Module):
    """F_t = q_psi(o_t, l) in R^{N x d} (paper Sec. 3.2): the current-context encoder.

    Toy departure: the paper uses Qwen3-VL 4B's last hidden layer; here a conv stem turns the
    image into (S/8)^2 tokens, the instruction becomes word tokens, the proprio one token, and
    ``n_context_layers`` transformer layers mix them. The raw-history baselines feed extra past
    frames through the same stem as more image tokens (the paper's history-as-context
    baselines), each frame marked by a learned slot embedding.
    Each frame also gives ``context_keypoints`` keypoint tokens (robomimic / diffusion_policy's
    spatial-softmax readout): the softmax-weighted mean position of each of n feature maps at
    S/2, embedded by a small MLP plus a keypoint id. Why: a pretrained VLM localises objects
    out of the box, a small CNN from scratch does not; measured here (regressing agent and
    block position from the image, 400 steps), the 6 x 6 patch tokens alone stayed at chance
    (8 px block error), with keypoints at gain 1 the error fell to 1.3 px only after 600
    steps, at gain 10 to 0.6 px by step 400; a policy without them missed most grasps.
    Token order: [past frames' (image, keypoint) tokens (oldest first), current frame's, words,
    proprio].
    """

    KEYPOINT_GAIN = 10.0  # logit scale of the spatial softmax: sharp maps from the start

    def __init__(self, cfg: IntentVLAConfig, vocab_size: int, text_len: int, n_extra_frames: int = 0):
        super().__init__()
        d = cfg.d_model
        self.stem = conv_stem((3, 32, 48, d))  # S -> S/8: 48 px -> 6 x 6 = 36 image tokens
        self.n_keypoints = cfg.context_keypoints
        self.tokens_per_frame = (cfg.image_size // 8) ** 2 + self.n_keypoints
        if self.n_keypoints:
            self.keypoint_maps = nn.Conv2d(32, self.n_keypoints, 3, padding=1)  # at S/2
            self.keypoints = SpatialSoftmax()
            self.keypoint_mlp = nn.Sequential(nn.Linear(2, d), nn.GELU(), nn.Linear(d, d))
            self.keypoint_id = _param(1, self.n_keypoints, d)
        self.image_pos = _param(1, (cfg.image_size // 8) ** 2, d)  # learned, on top of:
        self.register_buffer("image_sincos", sincos_2d(cfg.image_size // 8, d), persistent=False)
        self.frame_slot = _param(n_extra_frames + 1, 1, d)  # last slot = the current frame
        self.word_emb = nn.Embedding(vocab_size, d)
        self.word_pos = _param(1, text_len, d)
        self.proprio = nn.Linear(cfg.proprio_dim, d)
        self.blocks = nn.ModuleList(TransformerBlock(d, cfg.n_heads, cfg.mlp_ratio)
                                    for _ in range(cfg.n_context_layers))
        self.norm = nn.LayerNorm(d)

    def forward(self, image: Tensor, text_ids: Tensor, proprio: Tensor,
                extra_images: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """image (B,3,S,S) float, text_ids (B,T) long, proprio (B,P) normalised,
        extra_images (B,K,3,S,S) or None -> F_t (B,N,d) and its padding mask (B,N) or None."""
        b = image.shape[0]
        frames = image[:, None] if extra_images is None else torch.cat([extra_images, image[:, None]], 1)
        n_frames = frames.shape[1]
        x = frames.flatten(0, 1)
        half = self.stem[1](self.stem[0](x))  # S/2 features, shared by the keypoint maps
        img = self.stem[2:](half).flatten(2).transpose(1, 2) + self.image_sincos + self.image_pos
        if self.n_keypoints:
            logits = self.KEYPOINT_GAIN * self.keypoint_maps(half)
            kp = self.keypoints(logits).view(len(x), 2, -1).transpose(1, 2)  # (B*frames, n, 2)
            img = torch.cat([img, self.keypoint_mlp(kp) + self.keypoint_id], 1)
        img = (img.view(b, n_frames, -1, img.shape[-1]) + self.frame_slot[-n_frames:]).flatten(1, 2)
        words = self.word_emb(text_ids) + self.word_pos[:, : text_ids.shape[1]]
        x = torch.cat([img, words, self.proprio(proprio)[:, None]], 1)
        pad = text_ids == WordTokenizer.PAD
        mask = None
        if bool(pad.any()):
            mask = torch.zeros(x.shape[:2], dtype=torch.bool, device=x.device)
            mask[:, img.shape[1]: img.shape[1] + pad.shape[1]] = pad
        for blk in self.blocks:
            x = blk(x, key_padding_mask=mask)
        return self.norm(x), mask


# ============================================================================ g_phi
class HistoryEncoder(nn.Module):
    """Base of g_phi: U_t = g_phi(h_t^K) in R^{5K x d_h} (paper Eq. 4).

    Split in two so that a frozen encoder is cheap to train against:
      ``encode_frames``: frames (N,3,S,S) -> per-frame tokens (N, 5, d_h), one frame at a time,
                         so it can run once per dataset frame and be cached;
      ``mix``:           per-frame tokens of a window (B, K, 5, d_h) -> U_t (B, 5K, d_h),
                         the cross-frame part, run per sample.
    Only the camera token (index 0) and the four register tokens (1..4) of each frame leave the
    encoder, as IntentVLA keeps them from VGGT. The geometry heads serve only the pretraining.
    """

    def __init__(self, cfg: IntentVLAConfig):
        super().__init__()
        self.config = cfg
        d_h = cfg.history_dim
        self.pool = cfg.image_size // cfg.history_image_size
        self.frame_pos = _param(cfg.encoder_window().n_frames, 1, d_h)  # window position, oldest = 0
        self.camera_head = nn.Linear(d_h, cfg.geometry_dim)  # camera token -> its frame's geometry
        self.register_head = nn.Linear(N_REGISTERS * d_h, cfg.geometry_dim)  # registers -> change
        # How many pretraining steps this encoder has seen (saved with the weights; 0 = never).
        self.register_buffer("pretrain_steps", torch.zeros((), dtype=torch.long))

    def downsample(self, frames: Tensor) -> Tensor:
        return F.avg_pool2d(frames, self.pool) if self.pool > 1 else frames

    def encode_frames(self, frames: Tensor) -> Tensor:
        raise NotImplementedError

    def mix(self, tokens: Tensor) -> Tensor:
        raise NotImplementedError

    def forward(self, frames: Tensor) -> Tensor:
        """frames (B, K, 3, S, S) -> U_t (B, 5K, d_h)."""
        b, k = frames.shape[:2]
        return self.mix(self.encode_frames(frames.flatten(0, 1)).view(b, k, N_SPECIAL, -1))

    def geometry_predictions(self, u: Tensor, k: int) -> tuple[Tensor, Tensor]:
        """U_t (B, 5K, d_h) -> camera-head (B,K,G) and register-head (B,K,G) predictions."""
        u = u.view(u.shape[0], k, N_SPECIAL, -1)
        return self.camera_head(u[:, :, 0]), self.register_head(u[:, :, 1:].flatten(2))


class VGGTMiniEncoder(HistoryEncoder):
    """g_phi, kind ``vggt_mini``: VGGT's aggregator in miniature.

    Per frame: patch tokens from a conv stem, plus one camera and four register tokens
    prepended ([camera | 4 registers | patches], VGGT's layout); ``history_frame_layers``
    frame-wise attention layers; the patches stop here, only the 5 special tokens leave.
    Across frames: ``history_mix_layers`` pairs of (global attention over all frames' special
    tokens, frame-wise attention within each frame's special tokens): VGGT's alternation.
    VGGT gives the first frame's camera/register tokens their own parameters (slot 0, the
    reference frame) and all others slot 1. Toy departure, for caching: the per-frame stage
    uses one set, and the two slots enter as learned embeddings added to each frame's special
    tokens at the start of the cross-frame stage (slot 0 for the oldest window frame); and the
    global attention runs over the special tokens only, not the patches, so a window costs
    O((5K)^2) rather than O((K (5 + P))^2).
    """

    def __init__(self, cfg: IntentVLAConfig):
        super().__init__(cfg)
        d_h = cfg.history_dim
        n_down = cfg.history_patch_size.bit_length() - 1
        self.stem = conv_stem((3,) + (32,) * (n_down - 1) + (d_h,))  # 24 px, patch 4 -> 6 x 6 patches
        side = cfg.history_image_size // cfg.history_patch_size
        self.patch_pos = _param(1, side * side, d_h)  # learned, on top of:
        self.register_buffer("patch_sincos", sincos_2d(side, d_h), persistent=False)
        self.special = _param(1, N_SPECIAL, d_h)  # [camera, register x4]
        self.slot = _param(2, N_SPECIAL, d_h)  # slot 0: first frame of the window; slot 1: others
        self.frame_blocks = nn.ModuleList(TransformerBlock(d_h, cfg.n_heads, cfg.mlp_ratio)
                                          for _ in range(cfg.history_frame_layers))
        self.global_mix = nn.ModuleList(TransformerBlock(d_h, cfg.n_heads, cfg.mlp_ratio)
                                        for _ in range(cfg.history_mix_layers))
        self.frame_mix = nn.ModuleList(TransformerBlock(d_h, cfg.n_heads, cfg.mlp_ratio)
                                       for _ in range(cfg.history_mix_layers))
        self.norm = nn.LayerNorm(d_h)

    def encode_frames(self, frames: Tensor) -> Tensor:
        p = self.stem(self.downsample(frames)).flatten(2).transpose(1, 2) + self.patch_sincos + self.patch_pos
        x = torch.cat([self.special.expand(p.shape[0], -1, -1), p], 1)
        for blk in self.frame_blocks:
            x = blk(x)
        return x[:, :N_SPECIAL]

    def mix(self, tokens: Tensor) -> Tensor:
        b, k, n, d = tokens.shape
        slot = self.slot[(torch.arange(k, device=tokens.device) > 0).long()]  # (k, 5, d): 0, 1, 1, ...
        x = tokens + slot + self.frame_pos[:k]
        for glob, frame in zip(self.global_mix, self.frame_mix):
            x = glob(x.reshape(b, k * n, d)).view(b * k, n, d)  # global: all frames' tokens
            x = frame(x).view(b, k, n, d)  # frame-wise: each frame's own tokens
        return self.norm(x.reshape(b, k * n, d))


class SpatialSoftmax(nn.Module):
    """Keypoints: per channel, the softmax-weighted mean pixel position (x, y) in [-1, 1]."""

    def forward(self, x: Tensor) -> Tensor:
        b, c, h, w = x.shape
        attn = x.flatten(2).softmax(-1).view(b, c, h, w)
        ys = torch.linspace(-1, 1, h, device=x.device)
        xs = torch.linspace(-1, 1, w, device=x.device)
        return torch.cat([(attn.sum(2) * xs).sum(-1), (attn.sum(3) * ys).sum(-1)], 1)  # (b, 2c)


class CNNHistoryEncoder(HistoryEncoder):
    """g_phi, kind ``cnn``: a per-frame CNN with a keypoint (spatial-softmax) readout that makes
    the 5 tokens of each frame, then a temporal mixing transformer over the 5K tokens."""

    N_KEYPOINTS = 16

    def __init__(self, cfg: IntentVLAConfig):
        super().__init__(cfg)
        d_h, c = cfg.history_dim, 32
        self.cnn = nn.Sequential(
            nn.Conv2d(3, c, 3, padding=1), nn.GELU(), nn.Conv2d(c, c, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(c, self.N_KEYPOINTS, 3, padding=1))
        self.keypoints = SpatialSoftmax()
        self.to_tokens = nn.Sequential(nn.Linear(2 * self.N_KEYPOINTS, 4 * d_h), nn.GELU(),
                                       nn.Linear(4 * d_h, N_SPECIAL * d_h))
        self.token_type = _param(1, 1, N_SPECIAL, d_h)  # camera vs register identity
        self.blocks = nn.ModuleList(TransformerBlock(d_h, cfg.n_heads, cfg.mlp_ratio)
                                    for _ in range(cfg.history_mix_layers))
        self.norm = nn.LayerNorm(d_h)

    def encode_frames(self, frames: Tensor) -> Tensor:
        kp = self.keypoints(self.cnn(self.downsample(frames)))
        return self.to_tokens(kp).view(len(frames), N_SPECIAL, -1)

    def mix(self, tokens: Tensor) -> Tensor:
        b, k, n, d = tokens.shape
        x = (tokens + self.token_type[0] + self.frame_pos[:k]).reshape(b, k * n, d)
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)


# ============================================================================ encoder hooks
# The toy q_psi and g_phi are entries of two registries (name -> factory), so that full-size
# backbones plug in by name (config.context_encoder / history_encoder, their *_kwargs) without
# touching the rest of the model. The adapters over real libraries live in
# intentvla_backbones.py and need the optional extra (pip install -r requirements-backbones.txt).
#
# Context-encoder protocol (q_psi), what IntentVLAPolicy relies on:
#     factory(cfg, n_extra_frames, **kwargs) -> nn.Module  (n_extra_frames > 0: raw_* variants)
#     forward(image (B,3,S,S) float in [0,1], text_ids (B,T) long, proprio (B,P) normalised,
#             extra_images (B,n_extra_frames,3,S,S) or None)
#         -> F_t (B, N, d) with d = config.d_model, and its padding mask (B, N) bool (True =
#            padding) or None. N is free.
#     optional tokenize(texts: list[str]) -> (len(texts), T) long and vocab_size: int, when the
#         encoder has its own tokenizer (instructions then reach it as its own token ids);
#         without them the policy's word-level tokenizer over config.instructions is used.
# History-encoder protocol (g_phi):
#     factory(cfg, **kwargs) -> nn.Module
#     forward(frames (B,K,3,S,S) float in [0,1], oldest first) -> U_t (B, 5K, d_h), per frame its
#         camera token then its 4 register tokens, d_h = config.history_dim.
#     optional per-frame split, encode_frames(frames (N,3,S,S)) -> (N, 5, d_h) and
#         mix(tokens (B,K,5,d_h)) -> U_t (see HistoryEncoder): lets a frozen encoder run once per
#         dataset frame (cached) and is needed by the memory variant and the geometry
#         pretraining. Without it (vggt: its global attention makes every frame's tokens depend
#         on the whole window) the encoder runs on the window's frames for every sample.
# IntentVLAPolicy runs both once on a dummy input when built, so that a wrong width or token
# count fails there with a message naming expected and got (``check_encoders``).
CONTEXT_ENCODER_REGISTRY: dict[str, Callable[..., nn.Module]] = {}
HISTORY_ENCODER_REGISTRY: dict[str, Callable[..., nn.Module]] = {}


def _register(registry: dict, kind: str, name: str, factory: Callable | None, replace: bool):
    def add(fn: Callable) -> Callable:
        if not isinstance(name, str) or not name:
            raise _accepted(f"{kind} name", name, "a non-empty string")
        if name in registry and not replace:
            raise ValueError(f"{kind} {name!r} is already registered (pass replace=True to override); "
                             f"registered: {tuple(registry)}")
        registry[name] = fn
        return fn
    return add if factory is None else add(factory)


def register_context_encoder(name: str, factory: Callable | None = None, replace: bool = False):
    """Add q_psi factory ``factory(cfg, n_extra_frames, **kwargs)`` under ``name`` (also a decorator)."""
    return _register(CONTEXT_ENCODER_REGISTRY, "context encoder", name, factory, replace)


def register_history_encoder(name: str, factory: Callable | None = None, replace: bool = False):
    """Add g_phi factory ``factory(cfg, **kwargs)`` under ``name`` (also a decorator)."""
    return _register(HISTORY_ENCODER_REGISTRY, "history encoder", name, factory, replace)


def _lookup(registry: dict, field: str, name: str) -> Callable:
    if name not in registry:
        raise _accepted(field, name, f"a registered name {tuple(registry)}")
    return registry[name]


def build_context_encoder(cfg: IntentVLAConfig, n_extra_frames: int = 0) -> nn.Module:
    """q_psi named by config.context_encoder, built with config.context_encoder_kwargs."""
    factory = _lookup(CONTEXT_ENCODER_REGISTRY, "context_encoder", cfg.context_encoder)
    return factory(cfg, n_extra_frames, **cfg.context_encoder_kwargs)


def build_history_encoder(cfg: IntentVLAConfig) -> nn.Module:
    """g_phi named by config.history_encoder, built with config.history_encoder_kwargs."""
    factory = _lookup(HISTORY_ENCODER_REGISTRY, "history_encoder", cfg.history_encoder)
    return factory(cfg, **cfg.history_encoder_kwargs)


def is_per_frame(encoder: nn.Module) -> bool:
    """True if g_phi has the per-frame split (encode_frames, mix) that caching relies on."""
    return callable(getattr(encoder, "encode_frames", None)) and callable(getattr(encoder, "mix", None))


def _toy(cls, field: str, with_extra: bool):
    def factory(cfg, *args, **kwargs):
        if kwargs:
            raise _accepted(field, kwargs, f"{{}} for the toy {cls.__name__} (its sizes are config fields)")
        if with_extra:
            tok = WordTokenizer(cfg.instructions)
            return cls(cfg, len(tok.vocab), tok.max_len, *args)
        return cls(cfg, *args)
    return factory


def _adapter(class_name: str):
    """A factory that imports intentvla_backbones (and through it the extra) only when called."""
    def factory(cfg, *args, **kwargs):
        import intentvla_backbones
        return getattr(intentvla_backbones, class_name)(cfg, *args, **kwargs)
    factory.__name__ = class_name
    return factory


register_context_encoder("toy", _toy(CurrentContextEncoder, "context_encoder_kwargs", True))
register_context_encoder("qwen3_vl", _adapter("Qwen3VLContextEncoder"))
register_history_encoder("vggt_mini", _toy(VGGTMiniEncoder, "history_encoder_kwargs", False))
register_history_encoder("cnn", _toy(CNNHistoryEncoder, "history_encoder_kwargs", False))
register_history_encoder("timm_vit_reg", _adapter("TimmViTRegHistoryEncoder"))
register_history_encoder("vggt", _adapter("VGGTHistoryEncoder"))


# ============================================================================ fusion
class HistoryProjection(nn.Module):
    """U~_t = LN(W_h U_t),  e_t = W_e Pool(U_t)  (paper Eq. 4-5).

    Pool is the mean over the 5K history tokens (the paper does not fix it). Returns
    U~_t (B, 5K, d) and e_t as one token (B, 1, d), the reshape of Eq. 7."""

    def __init__(self, d_h: int, d: int):
        super().__init__()
        self.W_h, self.norm, self.W_e = nn.Linear(d_h, d), nn.LayerNorm(d), nn.Linear(d_h, d)

    def forward(self, u: Tensor) -> tuple[Tensor, Tensor]:
        return self.norm(self.W_h(u)), self.W_e(u.mean(1))[:, None]


class GatedCrossAttentionFusion(nn.Module):
    """F'_t = F_t + sigma(alpha) * MHA(Q = LN(F_t), K = U~_t, V = U~_t)  (paper Eq. 6).

    alpha is one learned scalar. Its initial value is not given in the paper; we start at
    ``gate_init`` = 0, i.e. sigma(alpha) = 0.5: a closed gate (alpha << 0) would scale the
    history path's gradient by sigma'(alpha) ~ 0 and delay the moment the policy starts to
    read the history, the very thing that is hard to learn here."""

    def __init__(self, d: int, n_heads: int, gate_init: float = 0.0):
        super().__init__()
        self.norm, self.attn = nn.LayerNorm(d), Attention(d, n_heads)
        self.alpha = nn.Parameter(torch.tensor(float(gate_init)))

    def forward(self, feats: Tensor, u_tilde: Tensor) -> Tensor:
        return feats + torch.sigmoid(self.alpha) * self.attn(self.norm(feats), u_tilde)


# ============================================================================ memory baseline
def merge_most_similar_adjacent(tokens: Tensor, steps: list[int]) -> tuple[Tensor, list[int]]:
    """MemoryVLA consolidation, one merge: sim_i = mean_j cos(m_i[j], m_{i+1}[j]) over the
    tokens j; for i* = argmax_i sim_i, m_{i*} <- (m_{i*} + m_{i*+1}) / 2 keeping the earlier
    step, and m_{i*+1} is dropped. tokens (n, T, d) -> (n-1, T, d)."""
    sim = F.cosine_similarity(tokens[:-1], tokens[1:], dim=-1).mean(-1)
    i = int(sim.argmax())
    merged = (tokens[i] + tokens[i + 1]) / 2
    return torch.cat([tokens[:i], merged[None], tokens[i + 2:]]), steps[: i + 1] + steps[i + 2:]


class MemoryBank:
    """A MemoryVLA-style bank: one entry (T, d) per step; past ``length`` entries the most
    similar adjacent pair is merged. The same object serves select_action (one add per step)
    and ``build_memory_banks`` (the training-side precomputation), so both see the same bank."""

    def __init__(self, length: int):
        self.length = length
        self.tokens: Tensor | None = None
        self.steps: list[int] = []

    def add(self, entry: Tensor, step: int) -> None:
        entry = entry.detach()[None]
        self.tokens = entry if self.tokens is None else torch.cat([self.tokens, entry])
        self.steps.append(int(step))
        if len(self.steps) > self.length:
            self.tokens, self.steps = merge_most_similar_adjacent(self.tokens, self.steps)

    def read(self, t: int, pad_entry: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The bank at step t, padded to ``length``: tokens (L,T,d), age t - step (L,) long and
        mask (L,) bool (True = empty slot). An empty bank (t = 0) holds ``pad_entry`` (o_0),
        the same episode-start padding as the history window."""
        tokens = pad_entry.detach()[None] if self.tokens is None else self.tokens
        steps = [t] if self.tokens is None else self.steps
        n, L = len(steps), self.length
        out = torch.zeros((L,) + tuple(tokens.shape[1:]), dtype=tokens.dtype, device=tokens.device)
        out[:n] = tokens
        age = torch.zeros(L, dtype=torch.long)
        age[:n] = torch.tensor([t - s for s in steps])
        mask = torch.arange(L) >= n
        return out, age, mask


def build_memory_banks(entries: Tensor, episode: np.ndarray, step: np.ndarray,
                       length: int) -> tuple[Tensor, Tensor, Tensor]:
    """For every dataset row t, the bank of entries of steps 0..t-1 of its episode (t = 0: o_0),
    as select_action builds it: tokens (N,L,T,d), age (N,L) long, mask (N,L) bool."""
    start, _ = _episode_bounds(episode, step)
    n = len(start)
    tokens = torch.zeros((n, length) + tuple(entries.shape[1:]), dtype=entries.dtype)
    age = torch.zeros(n, length, dtype=torch.long)
    mask = torch.ones(n, length, dtype=torch.bool)
    bank = MemoryBank(length)
    for row in range(n):
        t = row - int(start[row])
        if t == 0:
            bank = MemoryBank(length)
        else:
            bank.add(entries[row - 1], t - 1)
        tokens[row], age[row], mask[row] = bank.read(t, entries[row])
    return tokens, age, mask


class GatedMemoryReader(nn.Module):
    """MemoryVLA's read: r = MHA(Q = LN(F_t), K = M + TE(age), V = M), g = sigmoid(W_g [F_t; r]),
    output g * F_t + (1 - g) * r. M = LN(W_m bank): the bank's (L x 5) tokens projected to d;
    TE a sinusoidal encoding of each entry's age (steps before t)."""

    def __init__(self, d_h: int, d: int, n_heads: int):
        super().__init__()
        self.proj, self.proj_norm = nn.Linear(d_h, d), nn.LayerNorm(d)
        self.time = nn.Linear(d, d)
        self.norm, self.attn = nn.LayerNorm(d), Attention(d, n_heads)
        self.gate = nn.Linear(2 * d, d)

    def forward(self, feats: Tensor, bank: Tensor, age: Tensor, mask: Tensor) -> Tensor:
        b, L, T, _ = bank.shape
        m = self.proj_norm(self.proj(bank))  # (B, L, T, d)
        keys = m + self.time(sinusoidal_embedding(age.float(), m.shape[-1]))[:, :, None]
        kpm = mask[:, :, None].expand(b, L, T).reshape(b, L * T)
        r = self.attn(self.norm(feats), keys.flatten(1, 2), m.flatten(1, 2), key_padding_mask=kpm)
        g = torch.sigmoid(self.gate(torch.cat([feats, r], -1)))
        return g * feats + (1 - g) * r


# ============================================================================ flow-matching head
class ActionEncoder(nn.Module):
    """GR00T's action encoder: W3 swish(W2 [W1 a ; phi(s)]) + P, over the H noisy action
    tokens, phi the sinusoidal embedding of the flow time, P a learned position embedding.
    Toy departure: GR00T buckets s as floor(1000 s) before phi; we feed 1000 s unrounded."""

    def __init__(self, action_dim: int, d: int, horizon: int):
        super().__init__()
        self.W1, self.W2, self.W3 = nn.Linear(action_dim, d), nn.Linear(2 * d, d), nn.Linear(d, d)
        self.pos = _param(1, horizon, d)

    def forward(self, x: Tensor, s: Tensor) -> Tensor:
        phi = sinusoidal_embedding(1000 * s, self.W3.out_features)[:, None].expand(-1, x.shape[1], -1)
        return self.W3(F.silu(self.W2(torch.cat([self.W1(x), phi], -1)))) + self.pos


class AdaLayerNorm(nn.Module):
    """AdaLN(x, c) = LN(x) (1 + scale) + shift,  [scale, shift] = Linear(SiLU(c)); zero-initialised
    so that every block starts as a plain LayerNorm (as DiT)."""

    def __init__(self, d: int):
        super().__init__()
        self.norm = nn.LayerNorm(d, elementwise_affine=False)
        self.lin = nn.Linear(d, 2 * d)
        nn.init.zeros_(self.lin.weight)
        nn.init.zeros_(self.lin.bias)

    def forward(self, x: Tensor, c: Tensor) -> Tensor:
        scale, shift = self.lin(F.silu(c))[:, None].chunk(2, -1)
        return self.norm(x) * (1 + scale) + shift


class DiTBlock(nn.Module):
    """One GR00T DiT block: h <- h + Attn(AdaLN(h, temb), ctx); h <- h + FF(LN(h)).
    ``cross``: the attention reads C_t (cross-attention); otherwise the action tokens attend to
    each other (self-attention). Without the self-attention blocks action tokens never talk."""

    def __init__(self, d: int, n_heads: int, mlp_ratio: int, cross: bool):
        super().__init__()
        self.cross = cross
        self.norm1, self.attn = AdaLayerNorm(d), Attention(d, n_heads)
        self.norm2, self.ff = nn.LayerNorm(d), mlp(d, mlp_ratio)

    def forward(self, h: Tensor, temb: Tensor, context: Tensor, context_mask: Tensor | None) -> Tensor:
        x = self.norm1(h, temb)
        h = h + (self.attn(x, context, key_padding_mask=context_mask) if self.cross else self.attn(x))
        return h + self.ff(self.norm2(h))


class FlowMatchingActionHead(nn.Module):
    """V_theta(X_s, s | C_t): the velocity field of the flow-matching action head (GR00T / StarVLA).

    Sequence: [proprio token (optional)] + ActionEncoder(X_s, s); DiT blocks with AdaLN on the
    flow-time embedding, even blocks cross-attending to C_t, odd ones self-attending; an
    adaptive output norm and a linear decoder to d_a on the last H tokens."""

    def __init__(self, cfg: IntentVLAConfig):
        super().__init__()
        d = cfg.d_model
        self.horizon = cfg.chunk_size
        self.action_encoder = ActionEncoder(cfg.action_dim, d, cfg.chunk_size)
        self.state_encoder = (nn.Sequential(nn.Linear(cfg.proprio_dim, d), nn.SiLU(), nn.Linear(d, d))
                              if cfg.head_proprio_token else None)
        self.time_embed = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.blocks = nn.ModuleList(DiTBlock(d, cfg.n_heads, cfg.mlp_ratio, cross=i % 2 == 0)
                                    for i in range(cfg.n_dit_layers))
        self.norm_out, self.decoder = AdaLayerNorm(d), nn.Linear(d, cfg.action_dim)

    def forward(self, x: Tensor, s: Tensor, context: Tensor, context_mask: Tensor | None,
                proprio: Tensor) -> Tensor:
        """x (B,H,d_a) = X_s, s (B,), context (B,N,d), proprio (B,P) normalised -> v (B,H,d_a)."""
        temb = self.time_embed(sinusoidal_embedding(1000 * s, context.shape[-1]))
        h = self.action_encoder(x, s)
        if self.state_encoder is not None:
            h = torch.cat([self.state_encoder(proprio)[:, None], h], 1)
        for blk in self.blocks:
            h = blk(h, temb, context, context_mask)
        return self.decoder(self.norm_out(h, temb))[:, -self.horizon:]


def sample_flow_time(n: int, alpha: float = 1.5, beta: float = 1.0, cap: float = 0.999,
                     device=None) -> Tensor:
    """GR00T's flow-time law: u ~ Beta(alpha, beta), u <- min(u, cap), s = (cap - u) / cap.

    With s = 1 the data end, Beta(1.5, 1) puts more weight on u near 1, i.e. on s near the
    noise end: P(s <= x) = 1 - (cap (1 - x))^alpha for beta = 1. Uses torch's global RNG."""
    u = torch.distributions.Beta(torch.tensor(float(alpha)), torch.tensor(float(beta))).sample((n,))
    return ((cap - u.clamp(max=cap)) / cap).to(device)


def flow_interpolate(noise: Tensor, actions: Tensor, s: Tensor) -> Tensor:
    """X_s = (1 - s) eps + s tau  (paper Sec. 3.3); s (B,) broadcasts over the chunk."""
    s = s.view(-1, *([1] * (actions.dim() - 1)))
    return (1 - s) * noise + s * actions


def flow_matching_loss(velocity: Tensor, actions: Tensor, noise: Tensor) -> Tensor:
    """L_flow = E || V_theta(X_s, s | C_t) - (tau - eps) ||^2  (paper Eq. 8).
    Taken as the mean over the B x H x d_a entries (GR00T's F.mse_loss), i.e. the paper's
    squared norm divided by H d_a."""
    return F.mse_loss(velocity, actions - noise)


def euler_sample(velocity_fn: Callable[[Tensor, Tensor], Tensor], x0: Tensor, n_steps: int) -> Tensor:
    """Euler integration from x_0 ~ N(0, I) (noise end, s = 0) to the data end (s = 1), as GR00T:
    for k = 0..N-1:  x <- x + (1/N) v(x, s = k/N)."""
    x = x0
    for k in range(n_steps):
        s = torch.full((x.shape[0],), k / n_steps, device=x.device)
        x = x + velocity_fn(x, s) / n_steps
    return x


# ============================================================================ the policy
def _autocast(method: Callable) -> Callable:
    """Run a policy method inside ``self.autocast()`` (config.autocast_dtype)."""
    @functools.wraps(method)
    def wrapped(self, *args, **kwargs):
        with self.autocast():
            return method(self, *args, **kwargs)
    return wrapped


class IntentVLAPolicy(nn.Module):
    """IntentVLA-mini and its baselines behind one LeRobot-style API.

    Training batch (``compute_loss``; all tensors share the batch size B):
      image            (B,S,S,3) uint8 or (B,3,S,S) float in [0,1]   current frame o_t
      proprio          (B,P) float, env units                        current proprio
      actions          (B,H,d_a) float, env units                    target chunk tau_t
      instruction_ids  (B,T) long, optional (default: config.instructions[0])
      history_tokens   (B,K',5,d_h) float: cached ``encode_history_frames`` of the window
                       frames (intent, frozen encoder with the per-frame split); or
      history_images   (B,K',S,S,3) uint8 / (B,K',3,S,S) float: the window frames themselves
                       (raw_last, raw_uniform; intent with either encoder mode)
      memory_tokens    (B,L,5,d_h), memory_age (B,L) long, memory_mask (B,L) bool (True =
                       empty slot): the bank from ``build_memory_banks`` (memory)
      intent           (B,) long: the true intent id (oracle)
    K' = config.variant_window().n_frames, in the order of ``history_indices``. ``DemoData``
    builds exactly these batches from toy_env demos.
    """

    def __init__(self, config: IntentVLAConfig):
        super().__init__()
        if not isinstance(config, IntentVLAConfig):
            raise TypeError(f"config must be an IntentVLAConfig; got {type(config).__name__}")
        cfg = self.config = config
        self.tokenizer = WordTokenizer(cfg.instructions)
        window = cfg.variant_window()
        n_extra = window.n_frames if cfg.variant in RAW_VARIANTS else 0
        device = torch.device(cfg.device)
        if device.type == "cuda" and not torch.cuda.is_available():
            raise _accepted("device", cfg.device, "cpu (torch.cuda.is_available() is False here)")
        self.context_encoder = build_context_encoder(cfg, n_extra)
        self.history_encoder = build_history_encoder(cfg) if cfg.variant in ("intent", "memory") else None
        if cfg.variant == "memory" and not is_per_frame(self.history_encoder):
            raise _accepted("history_encoder", cfg.history_encoder, "one with per-frame tokens "
                            "(encode_frames, mix) for the memory variant, whose bank holds them")
        if cfg.variant == "intent":
            self.history_projection = HistoryProjection(cfg.history_dim, cfg.d_model)
            self.fusion = GatedCrossAttentionFusion(cfg.d_model, cfg.n_heads, cfg.gate_init)
        if cfg.variant == "memory":
            self.memory_reader = GatedMemoryReader(cfg.history_dim, cfg.d_model, cfg.n_heads)
        if cfg.variant == "oracle":
            self.intent_embedding = nn.Embedding(cfg.num_intents, cfg.d_model)
        self.action_head = FlowMatchingActionHead(cfg)
        # Normalisation statistics: saved as JSON beside the weights, so not in the state dict.
        for name, dim, value in (("proprio_mean", cfg.proprio_dim, 0.0), ("proprio_std", cfg.proprio_dim, 1.0),
                                 ("action_min", cfg.action_dim, -1.0), ("action_max", cfg.action_dim, 1.0)):
            self.register_buffer(name, torch.full((dim,), value), persistent=False)
        self.instruction = cfg.instructions[0]
        self.history_ablation = "none"
        self.apply_history_freeze()
        self.to(device)
        self.check_encoders()
        self.reset()

    # ------------------------------------------------------------------ helpers
    @property
    def device(self) -> torch.device:
        return self.proprio_mean.device

    def apply_history_freeze(self) -> None:
        """Apply the config's freeze flags (requires_grad off): g_phi (freeze_history_encoder)
        and q_psi (freeze_context_encoder)."""
        if self.history_encoder is not None:
            self.history_encoder.requires_grad_(not self.config.freeze_history_encoder)
        self.context_encoder.requires_grad_(not self.config.freeze_context_encoder)

    def train(self, mode: bool = True) -> "IntentVLAPolicy":
        """As nn.Module.train, but frozen encoders stay in eval mode (no dropout or norm-statistic
        updates inside a frozen backbone)."""
        super().train(mode)
        for enc, frozen in ((self.context_encoder, self.config.freeze_context_encoder),
                            (self.history_encoder, self.config.freeze_history_encoder)):
            if enc is not None and frozen:
                enc.eval()
        return self

    def autocast(self):
        """The mixed-precision context of every forward pass (config.autocast_dtype: none | bf16)."""
        if self.config.autocast_dtype == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    @torch.no_grad()
    def check_encoders(self) -> None:
        """Run q_psi and g_phi once on a dummy input of batch 1 and check what they give against
        what the rest of the model was built for (d_model, 5 tokens of width history_dim per
        frame), so that a plugged encoder of the wrong size fails here, naming expected and got."""
        cfg, dev = self.config, self.device
        s, k_raw = cfg.image_size, cfg.variant_window().n_frames if cfg.variant in RAW_VARIANTS else 0
        modes = {m: m.training for m in self.modules()}
        self.eval()
        try:
            with self.autocast():
                image = torch.zeros(1, 3, s, s, device=dev)
                extra = torch.zeros(1, k_raw, 3, s, s, device=dev) if k_raw else None
                out = self.context_encoder(image, self.tokenize([self.instruction]),
                                           torch.zeros(1, cfg.proprio_dim, device=dev), extra)
                feats, mask = out if isinstance(out, tuple) and len(out) == 2 else (out, None)
                got = tuple(feats.shape) if isinstance(feats, Tensor) else type(out).__name__
                if not isinstance(feats, Tensor) or feats.dim() != 3 or got[0] != 1 or got[2] != cfg.d_model:
                    raise ValueError(f"context encoder {cfg.context_encoder!r}: F_t has shape {got}; "
                                     f"expected (1, N, d_model = {cfg.d_model}) and a padding mask or None "
                                     "(set d_model to its width, or make it project to d_model)")
                if mask is not None and (not isinstance(mask, Tensor) or mask.dtype != torch.bool
                                         or tuple(mask.shape) != got[:2]):
                    raise ValueError(f"context encoder {cfg.context_encoder!r}: its padding mask is "
                                     f"{tuple(mask.shape) if isinstance(mask, Tensor) else type(mask).__name__}"
                                     f"{' ' + str(mask.dtype) if isinstance(mask, Tensor) else ''}; "
                                     f"expected a bool tensor {got[:2]} (True = padding) or None")
                enc = self.history_encoder
                if enc is not None:
                    k = cfg.encoder_window().n_frames
                    want = (1, N_SPECIAL * k, cfg.history_dim)
                    u = enc(torch.zeros(1, k, 3, s, s, device=dev))
                    got = tuple(u.shape) if isinstance(u, Tensor) else type(u).__name__
                    if got != want:
                        raise ValueError(f"history encoder {cfg.history_encoder!r}: U_t has shape {got} for "
                                         f"K = {k} frames; expected (1, 5K, history_dim) = {want} "
                                         "(1 camera + 4 register tokens per frame)")
                    if is_per_frame(enc):
                        got = tuple(enc.encode_frames(torch.zeros(k, 3, s, s, device=dev)).shape)
                        if got != (k, N_SPECIAL, cfg.history_dim):
                            raise ValueError(f"history encoder {cfg.history_encoder!r}: encode_frames gives "
                                             f"{got} for {k} frames; expected {(k, N_SPECIAL, cfg.history_dim)}")
        finally:
            for m, mode in modes.items():
                m.training = mode

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per top-level part and in total (frozen ones included)."""
        counts = {name: sum(p.numel() for p in m.parameters()) for name, m in self.named_children()}
        counts["total"] = sum(p.numel() for p in self.parameters())
        counts["trainable"] = sum(p.numel() for p in self.parameters() if p.requires_grad)
        return counts

    def tokenize(self, texts: list[str]) -> Tensor:
        """Instruction strings -> ids (len(texts), T): the context encoder's own tokenizer if it
        has one, else the word-level tokenizer over config.instructions."""
        if callable(getattr(self.context_encoder, "tokenize", None)):
            return torch.as_tensor(self.context_encoder.tokenize(list(texts)), dtype=torch.long).to(self.device)
        return torch.tensor([self.tokenizer.encode(t) for t in texts], dtype=torch.long, device=self.device)

    def vocab_size(self) -> int:
        """Number of instruction token ids the context encoder accepts."""
        return int(getattr(self.context_encoder, "vocab_size", len(self.tokenizer.vocab)))

    def unknown_words(self, text: str) -> list[str]:
        """Words of ``text`` the word-level tokenizer would map to <unk> ([] with an own tokenizer)."""
        if callable(getattr(self.context_encoder, "tokenize", None)):
            return []
        return self.tokenizer.unknown_words(text)

    def prepare_images(self, images, name: str = "images", lead_dims: int = 1) -> Tensor:
        """uint8 (..., S, S, 3) -> float (..., 3, S, S) in [0, 1] on the policy's device (see
        ``prepare_images``). Call once on a dataset, not per batch."""
        return prepare_images(images, self.config.image_size, name, lead_dims).to(self.device)

    def _vector(self, x, name: str, shape: tuple) -> Tensor:
        return check_finite(x, name, shape).to(self.device)

    # ------------------------------------------------------------------ normalisation
    @staticmethod
    def compute_normalization(demos) -> dict[str, list[float]]:
        """Statistics from demo arrays: proprio mean/std, action min/max per dimension.
        Proprio is standardised; actions are mapped min..max -> -1..1 (GR00T's min-max)."""
        proprio = np.asarray(_field(demos, "proprio"), np.float64)
        actions = np.asarray(_field(demos, "actions"), np.float64)
        for name, arr in (("proprio", proprio), ("actions", actions)):
            if arr.ndim != 2 or len(arr) == 0 or not np.isfinite(arr).all():
                raise ValueError(f"demos[{name!r}]: got shape {arr.shape} (or NaN/inf); accepted: "
                                 "a non-empty finite (N, dim) array")
        std = proprio.std(0)
        lo, hi = actions.min(0), actions.max(0)
        flat = hi - lo < 1e-6  # a constant action dimension: widen so the map stays defined
        lo, hi = np.where(flat, lo - 1, lo), np.where(flat, hi + 1, hi)
        return {"proprio_mean": proprio.mean(0).tolist(), "proprio_std": np.maximum(std, 1e-3).tolist(),
                "action_min": lo.tolist(), "action_max": hi.tolist()}

    def set_normalization(self, stats: dict) -> None:
        dims = {"proprio_mean": self.config.proprio_dim, "proprio_std": self.config.proprio_dim,
                "action_min": self.config.action_dim, "action_max": self.config.action_dim}
        if not isinstance(stats, dict) or set(stats) != set(dims):
            got = sorted(stats) if isinstance(stats, dict) else type(stats).__name__
            raise ValueError(f"normalisation stats: got keys {got}; accepted: {sorted(dims)}")
        values = {k: self._vector(stats[k], f"normalisation stats[{k!r}]", (n,)) for k, n in dims.items()}
        if bool((values["proprio_std"] <= 0).any()) or bool((values["action_max"] <= values["action_min"]).any()):
            raise ValueError("normalisation stats: accepted: proprio_std > 0 and action_max > action_min")
        for k, v in values.items():
            getattr(self, k).copy_(v)

    def normalization_stats(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in ("proprio_mean", "proprio_std", "action_min", "action_max")}

    def normalize_proprio(self, p: Tensor) -> Tensor:
        return (p - self.proprio_mean) / self.proprio_std

    def normalize_actions(self, a: Tensor) -> Tensor:
        return 2 * (a - self.action_min) / (self.action_max - self.action_min) - 1

    def unnormalize_actions(self, a: Tensor) -> Tensor:
        return (a + 1) / 2 * (self.action_max - self.action_min) + self.action_min

    # ------------------------------------------------------------------ history
    @torch.no_grad()
    def encode_history_frames(self, frames, batch_size: int = 512) -> Tensor:
        """Per-frame tokens (N, 5, d_h) of g_phi's per-frame stage, for caching: with a frozen
        encoder, compute them once per dataset frame and pass windows of them as
        batch['history_tokens']. frames: uint8 (N,S,S,3) or float (N,3,S,S)."""
        if self.history_encoder is None:
            raise ValueError(f"variant={self.config.variant!r} has no history encoder; accepted: 'intent', 'memory'")
        if not is_per_frame(self.history_encoder):
            raise _accepted("history_encoder", self.config.history_encoder,
                            "one with per-frame tokens (encode_frames, mix) to cache them")
        frames = self.prepare_images(frames, "frames")
        with self.autocast():
            return torch.cat([self.history_encoder.encode_frames(frames[i: i + batch_size]).float()
                              for i in range(0, len(frames), batch_size)])

    def _history_u(self, batch: dict, b: int) -> Tensor:
        """U_t (B, 5K', d_h) from cached per-frame tokens or from the window frames."""
        cfg, enc = self.config, self.history_encoder
        k = cfg.variant_window().n_frames
        train_encoder = not cfg.freeze_history_encoder and torch.is_grad_enabled()
        if not is_per_frame(enc):  # a whole-window encoder (vggt): runs on the frames themselves
            if "history_images" not in batch:
                raise ValueError(f"history_encoder={cfg.history_encoder!r} encodes whole windows; "
                                 "accepted: batch['history_images'] (not cached history_tokens)")
            frames = self._window_images(batch, b)
            with torch.set_grad_enabled(train_encoder):
                return enc(frames)
        if "history_tokens" in batch:
            if train_encoder:
                raise ValueError("batch['history_tokens'] skips the per-frame stage, which "
                                 "freeze_history_encoder=False trains; accepted: batch['history_images']")
            tokens = self._vector(batch["history_tokens"], "history_tokens", (b, k, N_SPECIAL, cfg.history_dim))
        elif "history_images" in batch:
            frames = self._window_images(batch, b)
            with torch.set_grad_enabled(train_encoder):
                tokens = enc.encode_frames(frames.flatten(0, 1)).view(b, k, N_SPECIAL, -1)
        else:
            raise ValueError("the intent variant needs batch['history_tokens'] (cached) or batch['history_images']")
        with torch.set_grad_enabled(train_encoder):
            return enc.mix(tokens)

    def _window_images(self, batch: dict, b: int) -> Tensor:
        """batch['history_images'] as float (B, K', 3, S, S), checked."""
        if "history_images" not in batch:
            raise ValueError(f"variant={self.config.variant!r} needs batch['history_images']")
        frames = self.prepare_images(batch["history_images"], "history_images", lead_dims=2)
        k = self.config.variant_window().n_frames
        if frames.shape[:2] != (b, k):
            raise ValueError(f"history_images: got {tuple(frames.shape[:2])} frames; accepted: ({b}, {k})")
        return frames

    def _memory_inputs(self, batch: dict, b: int) -> tuple[Tensor, Tensor, Tensor]:
        """The bank (B, L, 5, d_h), its ages (B, L) and empty-slot mask (B, L), checked."""
        cfg, shape = self.config, (b, self.config.memory_length)
        if "memory_tokens" not in batch:
            raise ValueError("the memory variant needs batch['memory_tokens'], ['memory_age'], ['memory_mask']")
        bank = self._vector(batch["memory_tokens"], "memory_tokens", shape + (N_SPECIAL, cfg.history_dim))
        age = torch.as_tensor(batch["memory_age"], dtype=torch.long, device=self.device)
        empty = torch.as_tensor(batch["memory_mask"], dtype=torch.bool, device=self.device)
        if tuple(age.shape) != shape or tuple(empty.shape) != shape:
            raise ValueError(f"memory_age / memory_mask: got {tuple(age.shape)} / {tuple(empty.shape)}; accepted: {shape}")
        return bank, age, empty

    def _intent_ids(self, batch: dict, b: int) -> Tensor:
        """batch['intent'] as (B,) long in [0, num_intents), checked (oracle)."""
        if "intent" not in batch:
            raise ValueError("the oracle variant needs batch['intent'] (the true intent ids)")
        intent = torch.as_tensor(batch["intent"], dtype=torch.long, device=self.device).reshape(-1)
        n = self.config.num_intents
        if intent.shape != (b,) or not 0 <= int(intent.min()) <= int(intent.max()) < n:
            raise ValueError(f"intent: got {intent.tolist()}; accepted: {b} ids in [0, {n})")
        return intent

    # ------------------------------------------------------------------ forward
    def encode_context(self, batch: dict) -> tuple[Tensor, Tensor | None, Tensor]:
        """C_t (B, N_c, d), its padding mask (B, N_c) or None, and the normalised proprio (B, P).

        frame/raw: C_t = F_t;  intent: C_t = [F'_t ; e_t] (Eq. 7; F'_t only without the
        intent token);  memory: C_t = gated memory read of F_t;  oracle: [F_t ; embed(intent)]."""
        cfg = self.config
        image = self.prepare_images(batch["image"], "image")
        b = image.shape[0]
        proprio = self.normalize_proprio(self._vector(batch["proprio"], "proprio", (b, cfg.proprio_dim)))
        if "instruction_ids" in batch:
            text = torch.as_tensor(batch["instruction_ids"], dtype=torch.long, device=self.device)
            if text.dim() != 2 or text.shape[0] != b or not 0 <= int(text.min()) <= int(text.max()) < self.vocab_size():
                raise ValueError(f"instruction_ids: got shape {tuple(text.shape)}; accepted: ({b}, T) "
                                 f"ids in [0, {self.vocab_size()})")
        else:
            text = self.tokenize([self.instruction]).expand(b, -1)
        extra = self._window_images(batch, b) if cfg.variant in RAW_VARIANTS else None
        feats, mask = self.context_encoder(image, text, proprio, extra)
        extra_token = None
        if cfg.variant == "intent":
            u_tilde, e = self.history_projection(self._history_u(batch, b))
            feats = self.fusion(feats, u_tilde)
            extra_token = e if cfg.use_intent_token else None
        elif cfg.variant == "memory":
            feats = self.memory_reader(feats, *self._memory_inputs(batch, b))
        elif cfg.variant == "oracle":
            extra_token = self.intent_embedding(self._intent_ids(batch, b))[:, None]
        if extra_token is not None:
            feats = torch.cat([feats, extra_token], 1)
            if mask is not None:
                mask = F.pad(mask, (0, 1), value=False)
        return feats, mask, proprio

    def draw_flow(self, n_rows: int) -> dict:
        """The random part of L_flow for n_rows samples: noise eps ~ N(0, I) and flow times s
        (flow_repeats of each per row), from the global torch RNG in compute_loss's order."""
        cfg = self.config
        n = n_rows * cfg.flow_repeats
        noise = torch.randn(n, cfg.chunk_size, cfg.action_dim, device=self.device)
        s = sample_flow_time(n, cfg.flow_beta_alpha, cfg.flow_beta_beta, cfg.flow_s_cap, self.device)
        return {"flow_noise": noise, "flow_time": s}

    def forward(self, batch: dict) -> Tensor:
        """The module's forward is the training loss, so that DistributedDataParallel, which
        synchronises gradients through forward, can wrap the policy (train_toy under torchrun)."""
        return self.compute_loss(batch)

    @_autocast
    def compute_loss(self, batch: dict) -> Tensor:
        """L_flow on one batch (keys in the class docstring): X_s = (1 - s) eps + s tau with
        s from ``sample_flow_time``, target tau - eps, in normalised action units."""
        cfg = self.config
        context, mask, proprio = self.encode_context(batch)
        b = context.shape[0]
        actions = self.normalize_actions(self._vector(batch["actions"], "actions", (b, cfg.chunk_size, cfg.action_dim)))
        if cfg.flow_repeats > 1:  # StarVLA's repeated diffusion steps: more (eps, s) per context
            context, proprio, actions = (x.repeat_interleave(cfg.flow_repeats, 0) for x in (context, proprio, actions))
            mask = None if mask is None else mask.repeat_interleave(cfg.flow_repeats, 0)
        if "flow_noise" in batch:  # drawn by the caller (draw_flow), e.g. once for all DDP ranks
            noise, s = batch["flow_noise"].to(actions), batch["flow_time"].to(actions)
            if noise.shape != actions.shape or s.shape != actions.shape[:1]:
                raise ValueError(f"flow_noise {tuple(noise.shape)}, flow_time {tuple(s.shape)}; accepted: "
                                 f"{tuple(actions.shape)} and ({len(actions)},) (rows x flow_repeats)")
        else:
            noise, s = self.draw_flow(b).values()
        velocity = self.action_head(flow_interpolate(noise, actions, s), s, context, mask, proprio)
        return flow_matching_loss(velocity.float(), actions, noise)

    @torch.no_grad()
    @_autocast
    def generate_chunks(self, batch: dict, n: int = 1) -> Tensor:
        """n independent chunks per batch row: (B, n, H, d_a) in env units, clipped to the
        action bounds [-1, 1]. The context is computed once and shared by the n samples."""
        if not isinstance(n, int) or n < 1:
            raise _accepted("n", n, "an integer >= 1")
        cfg = self.config
        context, mask, proprio = self.encode_context(batch)
        b = context.shape[0]
        context, proprio = context.repeat_interleave(n, 0), proprio.repeat_interleave(n, 0)
        mask = None if mask is None else mask.repeat_interleave(n, 0)
        x0 = torch.randn(b * n, cfg.chunk_size, cfg.action_dim, device=self.device)
        x = euler_sample(lambda x, s: self.action_head(x, s, context, mask, proprio).float(), x0, cfg.num_inference_steps)
        return self.unnormalize_actions(x).clamp(-1, 1).view(b, n, cfg.chunk_size, cfg.action_dim)

    # ------------------------------------------------------------------ rollout API
    def reset(self) -> None:
        """Start an episode: empty the frame buffer, the memory bank and the action queue."""
        self._frames: dict[int, dict] = {}  # step -> {"image", "tokens"} of past frames
        self._t = 0  # the step of the next observation
        self._queue: deque = deque()
        self._bank = MemoryBank(self.config.memory_length) if self.config.variant == "memory" else None
        self.last_chunk: np.ndarray | None = None  # the whole (H, d_a) chunk last planned by select_action

    def queue_empty(self) -> bool:
        """True if the next select_action plans a new chunk."""
        return not self._queue

    @property
    def history_ablation(self) -> str:
        """Evaluation-time damage to the history the rollout API feeds the model: 'none';
        'shuffle' permutes the window frames (memory: the bank entries); 'blank' replaces them
        with the current frame. Training batches are never affected."""
        return self._history_ablation

    @history_ablation.setter
    def history_ablation(self, mode: str) -> None:
        if mode not in HISTORY_ABLATIONS:
            raise _accepted("history_ablation", mode, HISTORY_ABLATIONS)
        self._history_ablation = mode

    def _observe(self, obs: dict) -> dict:
        if not isinstance(obs, dict) or "image" not in obs or "proprio" not in obs:
            raise ValueError(f"obs: got {type(obs).__name__} with keys "
                             f"{sorted(obs) if isinstance(obs, dict) else '-'}; accepted: a dict with 'image' and 'proprio'")
        image = obs["image"] if isinstance(obs["image"], Tensor) else np.asarray(obs["image"])
        frame = {"image": self.prepare_images(image[None], "obs['image']")[0],
                 "proprio": self._vector(obs["proprio"], "obs['proprio']", (self.config.proprio_dim,)),
                 "instruction": obs.get("instruction", self.instruction), "intent": obs.get("intent")}
        if self.config.variant == "oracle" and frame["intent"] is None:
            raise ValueError("the oracle variant needs obs['intent'] (the true intent id)")
        if self.history_encoder is not None and is_per_frame(self.history_encoder):
            with self.autocast():  # once per frame, reused by every later window
                frame["tokens"] = self.history_encoder.encode_frames(frame["image"][None])[0].float()
        return frame

    def _inference_batch(self, frame: dict) -> dict:
        """A batch of one for the current step t = self._t from the buffer plus ``frame``."""
        t, cfg = self._t, self.config
        batch = {"image": frame["image"][None], "proprio": frame["proprio"][None],
                 "instruction_ids": self.tokenize([frame["instruction"]])}
        window, ablation = cfg.variant_window(), self.history_ablation
        if window is not None:
            frames = [self._frames[s] if s < t else frame for s in window.steps(t)[0]]
            if ablation == "shuffle":
                frames = [frames[i] for i in torch.randperm(len(frames)).tolist()]
            elif ablation == "blank":
                frames = [frame] * len(frames)
            if cfg.variant == "intent" and "tokens" in frame:
                batch["history_tokens"] = torch.stack([f["tokens"] for f in frames])[None]
            else:
                batch["history_images"] = torch.stack([f["image"] for f in frames])[None]
        if cfg.variant == "memory":
            tokens, age, empty = self._bank.read(t, frame["tokens"])
            n = int((~empty).sum())
            if ablation == "shuffle":
                tokens = torch.cat([tokens[:n][torch.randperm(n)], tokens[n:]])
            elif ablation == "blank":
                tokens = torch.cat([frame["tokens"][None].expand(n, -1, -1), tokens[n:]])
            batch.update(memory_tokens=tokens[None], memory_age=age[None], memory_mask=empty[None])
        if cfg.variant == "oracle":
            batch["intent"] = torch.tensor([int(frame["intent"])])
        return batch

    def _remember(self, frame: dict) -> None:
        self._frames[self._t] = frame
        if self._bank is not None:
            self._bank.add(frame["tokens"], self._t)
        self._t += 1
        window = self.config.variant_window()
        oldest = self._t - (window.max_back if window is not None else 0)
        for s in [s for s in self._frames if s < oldest]:  # no window reaches back further
            del self._frames[s]

    @torch.no_grad()
    def select_action(self, obs: dict) -> np.ndarray:
        """One env observation -> one action (d_a,). Predicts a chunk of H when the queue is
        empty (kept whole in ``last_chunk``) and executes its first r = n_action_steps actions
        before replanning."""
        frame = self._observe(obs)
        if not self._queue:
            self.last_chunk = self.generate_chunks(self._inference_batch(frame), 1)[0, 0].cpu().numpy()
            self._queue.extend(self.last_chunk[: self.config.n_action_steps])
        self._remember(frame)
        return self._queue.popleft().astype(np.float32)

    @torch.no_grad()
    def sample_chunks(self, obs: dict, n: int) -> np.ndarray:
        """n independent chunks (n, H, d_a) for the current buffer plus ``obs``, leaving the
        buffer, the bank and the queue unchanged; reproducible under torch.manual_seed."""
        frame = self._observe(obs)
        return self.generate_chunks(self._inference_batch(frame), n)[0].cpu().numpy().astype(np.float32)

    # ------------------------------------------------------------------ checkpoints
    def save_pretrained(self, directory) -> None:
        """Write config.json, normalization.json and model.pt (a plain state dict), each
        atomically (a temporary file in the same folder, then os.replace)."""
        directory = os.fspath(directory)
        os.makedirs(directory, exist_ok=True)
        atomic_write(os.path.join(directory, CONFIG_FILE),
                      lambda f: f.write(json.dumps(self.config.to_dict(), indent=2).encode()))
        atomic_write(os.path.join(directory, NORM_FILE),
                      lambda f: f.write(json.dumps(self.normalization_stats(), indent=2).encode()))
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        atomic_write(os.path.join(directory, WEIGHTS_FILE), lambda f: torch.save(state, f))

    @classmethod
    def from_pretrained(cls, directory, device: str | None = None) -> "IntentVLAPolicy":
        """Load what save_pretrained wrote (on ``device`` if given, else config.device). Never
        unpickles code (weights_only=True); an unreadable, truncated or mismatched file raises
        ValueError naming the file."""
        directory = os.fspath(directory)
        paths = {name: os.path.join(directory, name) for name in (CONFIG_FILE, NORM_FILE, WEIGHTS_FILE)}
        for path in paths.values():
            if not os.path.isfile(path):
                raise FileNotFoundError(f"{path}: missing; save_pretrained writes "
                                        f"{CONFIG_FILE}, {NORM_FILE} and {WEIGHTS_FILE}")
        try:
            config = IntentVLAConfig.from_dict(_read_json(paths[CONFIG_FILE]))
        except (ValueError, TypeError) as err:
            raise ValueError(f"{paths[CONFIG_FILE]}: not a valid config ({err})") from err
        if device is not None:
            config = dataclasses.replace(config, device=device)
        policy = cls(config)
        try:
            policy.set_normalization(_read_json(paths[NORM_FILE]))
        except ValueError as err:
            raise ValueError(f"{paths[NORM_FILE]}: {err}") from err
        try:
            state = torch.load(paths[WEIGHTS_FILE], map_location="cpu", weights_only=True)
        except Exception as err:  # truncated zip, foreign pickle, ...: all mean "not our weights"
            raise ValueError(f"{paths[WEIGHTS_FILE]}: not a readable weights file "
                             f"({type(err).__name__}: {err})") from err
        if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
            raise ValueError(f"{paths[WEIGHTS_FILE]}: not a state dict of tensors")
        try:
            policy.load_state_dict(state, strict=True)
        except RuntimeError as err:
            raise ValueError(f"{paths[WEIGHTS_FILE]}: weights do not match {paths[CONFIG_FILE]}: {err}") from err
        policy.apply_history_freeze()
        return policy


def atomic_write(path: str, write: Callable) -> None:
    """Call ``write(f)`` on a temporary file in the folder of ``path``, then rename it over
    ``path``: a crash or Ctrl-C never leaves a half-written file."""
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=os.path.dirname(os.path.abspath(path)))
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _read_json(path: str):
    try:
        with open(path, "rb") as f:
            return json.loads(f.read().decode())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not a readable JSON file ({err})") from err


def _field(demos, key: str):
    """demos[key] for dicts, npz files and toy_env.Demos alike."""
    try:
        return demos[key]
    except (KeyError, TypeError, IndexError):
        if hasattr(demos, key):
            return getattr(demos, key)
        raise ValueError(f"demos lack the field {key!r}") from None


# ============================================================================ training-side data
class DemoData:
    """Demo arrays (toy_env.collect_demos) held as tensors, converted once, plus the index tables
    that turn dataset rows into ``compute_loss`` batches for ``policy``'s variant.

    data = DemoData(policy, demos)         # after policy.set_normalization(...)
    batch = data.batch(rows)               # rows: LongTensor of dataset indices
    data.rows(episodes)                    # dataset rows of some episodes (train / held-out split)
    data.refresh_history_cache()           # after pretrain_history_encoder (frozen encoders)
    """

    def __init__(self, policy: IntentVLAPolicy, demos):
        cfg = self.config = policy.config
        self.policy = policy
        self.images = policy.prepare_images(_field(demos, "images"), "demos['images']")
        n = len(self.images)
        self.proprio = check_finite(_field(demos, "proprio"), "demos['proprio']", (n, cfg.proprio_dim))
        self.actions = check_finite(_field(demos, "actions"), "demos['actions']", (n, cfg.action_dim))
        self.episode = np.asarray(_field(demos, "episode")).reshape(-1)
        self.step = np.asarray(_field(demos, "step")).reshape(-1)
        self.intent = torch.as_tensor(np.asarray(_field(demos, "intent")), dtype=torch.long)
        instruction = str(_field(demos, "instruction"))
        unknown = policy.unknown_words(instruction)
        if unknown:
            raise ValueError(f"demos['instruction']={instruction!r} has words {unknown} outside the "
                             f"vocabulary; accepted: words of config.instructions {list(cfg.instructions)}")
        self.instruction_ids = policy.tokenize([instruction])
        self.chunk_idx = torch.from_numpy(chunk_indices(self.episode, self.step, cfg.chunk_size))
        window = cfg.variant_window()
        self.hist_idx = None if window is None else torch.from_numpy(history_indices(self.episode, self.step, window))
        self.frame_tokens = self.memory = None
        self.refresh_history_cache()

    def refresh_history_cache(self) -> None:
        """(Re)compute the cached per-frame history tokens and memory banks (frozen encoders)."""
        enc = self.policy.history_encoder
        if enc is None or not self.config.freeze_history_encoder or not is_per_frame(enc):
            return
        if int(enc.pretrain_steps) == 0:
            warnings.warn("the history encoder is frozen but was never pretrained; "
                          "call pretrain_history_encoder first")
        self.frame_tokens = self.policy.encode_history_frames(self.images)
        if self.config.variant == "memory":
            self.memory = build_memory_banks(self.frame_tokens, self.episode, self.step, self.config.memory_length)

    def __len__(self) -> int:
        return len(self.images)

    def rows(self, episodes=None) -> Tensor:
        """Dataset rows (long) of the given episode ids (all rows if None)."""
        keep = np.ones(len(self), bool) if episodes is None else np.isin(self.episode, np.asarray(episodes))
        return torch.from_numpy(np.flatnonzero(keep))

    def batch(self, rows: Tensor) -> dict:
        rows = torch.as_tensor(rows, dtype=torch.long)
        cfg = self.config
        batch = {"image": self.images[rows], "proprio": self.proprio[rows],
                 "actions": self.actions[self.chunk_idx[rows]],
                 "instruction_ids": self.instruction_ids.expand(len(rows), -1), "intent": self.intent[rows]}
        if self.hist_idx is not None:
            window = self.hist_idx[rows]
            if cfg.variant == "intent" and self.frame_tokens is not None:
                batch["history_tokens"] = self.frame_tokens[window]
            else:
                batch["history_images"] = self.images[window]
        if self.memory is not None:
            tokens, age, empty = self.memory
            batch.update(memory_tokens=tokens[rows], memory_age=age[rows], memory_mask=empty[rows])
        return batch


def make_optimizer(params, lr: float, weight_decay: float = 0.0) -> torch.optim.Optimizer:
    """AdamW, fused where torch supports it (about 4x faster optimiser steps on CPU here)."""
    params = [p for p in params if p.requires_grad]
    try:
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)


def _pretraining_inputs(frames, geometry, cfg: IntentVLAConfig, device) -> tuple[Tensor, Tensor]:
    """Both geometry pretrainings' inputs: frames as float (N,3,S,S) and the (N, G) geometry
    checked and standardised per column."""
    frames = prepare_images(frames, cfg.image_size, "frames").to(device)
    geo = torch.as_tensor(np.asarray(geometry), dtype=torch.float32, device=device)
    if geo.shape != (len(frames), cfg.geometry_dim) or not bool(torch.isfinite(geo).all()):
        raise ValueError(f"geometry: got shape {tuple(geo.shape)}; accepted: finite ({len(frames)}, {cfg.geometry_dim})")
    return frames, (geo - geo.mean(0)) / geo.std(0).clamp_min(1e-3)


def pretrain_context_encoder(policy: "IntentVLAPolicy", frames, geometry, steps: int = 300,
                             batch: int = 64, lr: float = 1e-3, seed: int = 0) -> dict:
    """Teach q_psi where things are before the policy is trained (any variant).

    Toy stand-in for the VLM's own pretraining: the paper fine-tunes Qwen3-VL, which already
    localises objects; a small CNN from scratch does not, and a policy that cannot place the
    block within two pixels fails at the grasp whatever its history tells it. So the context
    encoder first regresses each single frame's geometry vector (agent, object, place centres,
    gripper state; no intent, no phase) from the mean of its image and keypoint tokens
    through a throw-away linear head, for ``steps`` AdamW steps. Text is the default instruction, proprio is zero
    (the image must carry the positions). Targets are standardised; the loss is MSE.
    train_toy.py runs it once per run and starts every variant from the same weights.

    Returns {"loss": [...], "seconds": wall time}."""
    enc, cfg = policy.context_encoder, policy.config
    device = policy.device
    frames, geo_n = _pretraining_inputs(frames, geometry, cfg, device)
    head = nn.Linear(cfg.d_model, cfg.geometry_dim).to(device)
    n_image = enc.tokens_per_frame
    gen = torch.Generator().manual_seed(seed)
    trainable = [p.requires_grad for p in enc.parameters()]
    enc.requires_grad_(True)  # also when q_psi is to stay frozen afterwards
    opt = make_optimizer(list(enc.parameters()) + list(head.parameters()), lr)
    text = policy.tokenize([policy.instruction]).expand(batch, -1)
    proprio = torch.zeros(batch, cfg.proprio_dim, device=device)
    out, t0 = {"loss": []}, time.time()
    for _ in range(steps):
        rows = torch.randint(len(frames), (batch,), generator=gen).to(device)
        feats, _ = enc(frames[rows], text, proprio)
        loss = F.mse_loss(head(feats[:, :n_image].mean(1)), geo_n[rows])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        out["loss"].append(loss.item())
    for p, flag in zip(enc.parameters(), trainable):
        p.requires_grad_(flag)
    out["seconds"] = time.time() - t0
    return out


def pretrain_history_encoder(policy_or_encoder, frames, geometry, episode, step, frame_steps: int = 400,
                             window_steps: int = 300, frame_batch: int = 128, window_batch: int = 64,
                             lr: float = 1e-3, seed: int = 0, log_every: int = 0) -> dict:
    """Teach g_phi geometry from frames alone, then leave it frozen (if the config says so).

    The paper's VGGT is pretrained on multi-view geometry and frozen; in miniature, without
    intent labels, in two phases so that it costs seconds on a CPU:
      1. per-frame stage on single frames: the camera token of a frame regresses its geometry
         vector (``geometry`` (N, G): agent, object, place centres, gripper state), through
         the camera head;
      2. cross-frame stage on windows drawn with the encoder's window rule, the per-frame
         tokens computed once for all frames (as training will cache them): each frame's
         camera token again regresses its geometry, its four registers the change from the
         previous window frame (zero for the first).
    Targets are standardised; losses are MSE (phase 2: camera + registers).

    frames: uint8 (N,S,S,3) or float (N,3,S,S); episode, step: (N,) as in the demos.
    Returns {"frame_loss": [...], "window_loss": [...], "seconds": wall time}.
    """
    enc = policy_or_encoder
    if isinstance(enc, IntentVLAPolicy):
        enc = enc.history_encoder
    if not isinstance(enc, HistoryEncoder):
        raise ValueError(f"pretrain_history_encoder: got {type(policy_or_encoder).__name__}; accepted: "
                         "an IntentVLAPolicy with a history encoder (intent, memory) or a HistoryEncoder")
    cfg = enc.config
    device = next(enc.parameters()).device
    frames, geo_n = _pretraining_inputs(frames, geometry, cfg, device)
    window = torch.from_numpy(history_indices(episode, step, cfg.encoder_window())).to(device)
    k = window.shape[1]
    prev = torch.cat([window[:, :1], window[:, :-1]], 1)  # the previous window frame (itself first)
    delta = geo_n[window] - geo_n[prev]
    delta = delta / delta.flatten(0, 1).std(0).clamp_min(1e-3)
    gen = torch.Generator().manual_seed(seed)
    out, t0 = {"frame_loss": [], "window_loss": []}, time.time()

    def fit(n_steps, batch, loss_fn, name):
        opt = make_optimizer(enc.parameters(), lr)
        for it in range(n_steps):
            loss = loss_fn(torch.randint(len(frames), (batch,), generator=gen).to(device))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            out[name].append(loss.item())
            if log_every and (it + 1) % log_every == 0:
                print(f"  pretrain {name} step {it + 1}/{n_steps}: loss {np.mean(out[name][-log_every:]):.4f}")

    enc.requires_grad_(True)
    try:
        fit(frame_steps, frame_batch, lambda rows: F.mse_loss(
            enc.camera_head(enc.encode_frames(frames[rows])[:, 0]), geo_n[rows]), "frame_loss")
        with torch.no_grad():
            tokens = torch.cat([enc.encode_frames(frames[i: i + 512]) for i in range(0, len(frames), 512)])

        def window_loss(rows):
            cam, reg = enc.geometry_predictions(enc.mix(tokens[window[rows]]), k)
            return F.mse_loss(cam, geo_n[window[rows]]) + F.mse_loss(reg, delta[rows])

        fit(window_steps, window_batch, window_loss, "window_loss")
    finally:
        enc.requires_grad_(not cfg.freeze_history_encoder)
    enc.pretrain_steps += frame_steps + window_steps
    out["seconds"] = time.time() - t0
    return out


# ============================================================================ analysis helpers for the notebooks
# Used by notebooks/ (and tests/test_notebooks.py); nothing above depends on them.
@contextlib.contextmanager
def capture_fusion_attention(policy: IntentVLAPolicy):
    """Record what the gated cross-attention of Eq. 6 looks at.

        F'_t = F_t + sigma(alpha) MHA(Q = LN(F_t), K = U~_t, V = U~_t)

    Inside the ``with`` block every forward pass through ``policy.fusion`` appends its
    attention weights to the yielded list: one float tensor (B, n_heads, N, 5K') per call,
    where N is the number of current-context tokens F_t (the queries) and 5K' the history
    tokens U~_t (the keys: per window frame, oldest first, its camera token and then its 4
    register tokens, as g_phi emits them). Each row sums to 1 over the keys.

    ``Attention.forward`` uses torch's fused scaled_dot_product_attention, which never
    materialises the weights; here the same projections are applied and
    softmax(Q K^T / sqrt(d_head)) is formed explicitly, so the fusion's output is unchanged
    (up to float rounding). Only the intent variant has this fusion.

        with capture_fusion_attention(policy) as weights:
            policy.sample_chunks(obs, 1)
        w = weights[-1][0].mean(dim=(0, 1)).view(K, 5)   # per (frame, token), all heads / queries
    """
    if getattr(policy, "fusion", None) is None:
        raise _accepted("policy.config.variant", policy.config.variant, "'intent' (the variant with the gated fusion)")
    attn = policy.fusion.attn
    weights: list[Tensor] = []

    def forward(x: Tensor, keys: Tensor | None = None, values: Tensor | None = None,
                key_padding_mask: Tensor | None = None) -> Tensor:
        q, k, v = attn.split_heads(x, keys, values)
        logits = q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])
        if key_padding_mask is not None:
            logits = logits.masked_fill(key_padding_mask[:, None, None, :], float("-inf"))
        w = logits.softmax(-1)
        weights.append(w.detach().float().cpu())
        return attn.out((w @ v).transpose(1, 2).flatten(2))

    attn.forward = forward  # an instance attribute shadows the class's forward
    try:
        yield weights
    finally:
        del attn.forward


@torch.no_grad()
def context_embeddings(policy: IntentVLAPolicy, images, proprio=None, batch_size: int = 256) -> Tensor:
    """One vector per frame from q_psi: the mean of the frame's image and keypoint tokens of
    F_t (the readout ``pretrain_context_encoder`` trains), (N, d).

    This is what a frame-only policy knows about the current frame. The instruction is the
    default one and proprio is zero unless given (N, P), as in the geometry pretraining, so
    the image alone decides. images: uint8 (N,S,S,3) or float (N,3,S,S)."""
    enc = policy.context_encoder
    if not isinstance(enc, CurrentContextEncoder):
        raise _accepted("context_encoder", policy.config.context_encoder, "'toy' (CurrentContextEncoder)")
    frames = policy.prepare_images(images, "images")
    n, cfg = len(frames), policy.config
    p = torch.zeros(n, cfg.proprio_dim, device=policy.device) if proprio is None else \
        policy.normalize_proprio(policy._vector(proprio, "proprio", (n, cfg.proprio_dim)))
    out = []
    for i in range(0, n, batch_size):
        rows = slice(i, i + batch_size)
        text = policy.tokenize([policy.instruction]).expand(len(frames[rows]), -1)
        feats, _ = enc(frames[rows], text, p[rows])
        out.append(feats[:, : enc.tokens_per_frame].mean(1).float().cpu())
    return torch.cat(out) if out else torch.zeros(0, cfg.d_model)


@torch.no_grad()
def history_embeddings(policy: IntentVLAPolicy, images, episode, step, rows=None,
                       batch_size: int = 256) -> Tensor:
    """One vector per dataset row from g_phi: Pool(U_t) = the mean of the 5K history tokens of
    the row's window h_t^K (the quantity e_t = W_e Pool(U_t) projects), (len(rows), d_h).

    Where ``context_embeddings`` sees one frame, this sees the K frames before it (the window
    rule of the config, padded at the episode start), so it can tell the way out from the way
    back. images, episode, step: the whole demo arrays (windows index into them); rows: the
    rows to embed (default all). Needs a per-frame history encoder (the toys)."""
    enc = policy.history_encoder
    if enc is None or not is_per_frame(enc):
        raise _accepted("policy", policy.config.variant, "an intent / memory policy with a per-frame history encoder")
    tokens = policy.encode_history_frames(images)  # (N, 5, d_h), once per frame
    window = torch.from_numpy(history_indices(episode, step, policy.config.encoder_window()))
    rows = torch.arange(len(window)) if rows is None else torch.as_tensor(np.asarray(rows), dtype=torch.long)
    out = []
    with policy.autocast():
        for i in range(0, len(rows), batch_size):
            u = enc.mix(tokens[window[rows[i: i + batch_size]]].to(policy.device))
            out.append(u.mean(1).float().cpu())
    return torch.cat(out) if out else torch.zeros(0, policy.config.history_dim)

"""IntentVLA-mini: the network of the paper (Sec. 3), scaled down to train on a CPU.

A newcomer's path through one training batch, from the demos to L_flow, is README.md's
"Following one batch"; each of its steps names a function here or in the policy.

What lives here, in the paper's order
    ``IntentVLAConfig``    every size and switch (plain fields, JSON round-trip)
    windows                ``WindowSpec``, ``history_indices``, ``chunk_indices``: which frames
                           h_t^K holds, shared by training and inference
    layers                 attention, transformer block, tokenizer, embeddings
    q_psi(o_t, l) -> F_t   ``CurrentContextEncoder`` (the Qwen3-VL 4B stand-in)
    g_phi(h_t^K) -> U_t    ``VGGTMiniEncoder`` / ``CNNHistoryEncoder`` (the VGGT-1B stand-in)
    encoder hooks          ``CONTEXT_ENCODER_REGISTRY``, ``HISTORY_ENCODER_REGISTRY``: q_psi and
                           g_phi by name, so full-size backbones plug in (protocols beside them;
                           ``check_encoders`` holds a plugged one to them)
    U~_t, e_t              ``HistoryProjection``  (Eqs. 4-5)
    F'_t                   ``GatedCrossAttentionFusion``  (Eq. 6)
    memory baseline        ``MemoryBank``, ``GatedMemoryReader`` (MemoryVLA-style)
    flow head              ``FlowMatchingActionHead`` (GR00T's DiT), ``sample_flow_time``,
                           ``flow_interpolate``, ``flow_matching_loss``, ``euler_sample``
    ``IntentVLA``          the network: ``encode_context`` (Eq. 7), ``forward`` -> L_flow,
                           ``sample`` (Euler); every variant on one code path

What does not live here
    The LeRobot-style policy a user calls (input checks, normalisation, the rollout API,
    checkpoints): ``intentvla_policy.py``. Demos, batches, geometry pretraining, the training
    loop: ``train_toy.py``. Closed-loop evaluation, the metrics and the history ablations:
    ``evaluation.py``. The tasks and their instructions: ``toy_env.py``. Adapters over real
    backbones: their own module, an optional extra that registers them in the encoder
    registries when it is imported (docs/backbones.md). Why each default is what
    it is: ``docs/design_notes.md``. This file imports nothing of the project.

Where the toy departs from the paper: no pretrained VLM or VGGT (q_psi and g_phi are small
stand-ins pretrained on toy geometry, g_phi frozen and split into a per-frame and a cross-frame
stage); each departure is said beside its code and in docs/model.md.

Conventions
    Flow time s follows GR00T: s = 1 is the data end, s = 0 the noise end. The network sees
    images as float (B, 3, S, S) in [0, 1] and proprio and actions normalised; the policy
    converts what users pass (uint8 frames, env units) at its boundary.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import re
from typing import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

Tensor = torch.Tensor

VARIANTS = ("frame", "raw_last", "raw_uniform", "memory", "intent", "oracle")
RAW_VARIANTS = ("raw_last", "raw_uniform")
HISTORY_VARIANTS = ("intent", "oracle")  # read h_t^K through g_phi and the gated fusion
TOY_HISTORY_ENCODERS = ("vggt_mini", "cnn")  # every registered name: HISTORY_ENCODER_REGISTRY
AUTOCAST_DTYPES = ("none", "bf16")
WINDOW_RULES = ("last", "uniform", "stride", "current")
INTENT_POOLS = ("mean", "attention")  # Pool of e_t = W_e Pool(U_t) (Eq. 5)
MEMORY_ENTRIES = ("context", "history")  # what a memory bank entry is: q_psi's tokens / frozen g_phi's
N_SPECIAL = 5  # tokens kept per history frame: 1 camera + 4 registers (as IntentVLA keeps from VGGT)
N_REGISTERS = N_SPECIAL - 1
CUE_TARGET_DIM = 3  # a frame's cue marker as g_phi's optional pretraining target: [shows, x, y]
INSTRUCTIONS_ACCEPTED = "a non-empty list of non-empty strings (the tasks' instructions)"
# Config fields added after runs, checkpoints and records were made, with the value every earlier
# one had (today's default may differ: history_cue_target): a stored config without the field
# reads as that value (``from_dict``), and while a run holds it the field is left out of its
# settings and keys (``train_toy.model_settings``).
FIELDS_ADDED_LATER = {"intent_pool": "mean", "history_frame_age": False, "history_cue_target": False}


def bad_value(name: str, value, accepted) -> ValueError:
    """A ValueError that names the bad value and what is accepted."""
    return ValueError(f"{name}={value!r}; accepted: {accepted}")


# ============================================================================ configuration
@dataclasses.dataclass
class IntentVLAConfig:
    """Every size and switch of IntentVLA-mini; ``variant`` picks the model (see ``VARIANTS``).
    The measurements behind the defaults: docs/design_notes.md."""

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
    """G: width of the geometry target of the two pretrainings (agent, object, places, gripper)."""
    instructions: tuple = ()
    """The instructions of the tasks the policy serves (a run sets its tasks'): the word-level
    tokenizer is built from them, and the first is select_action's default."""
    num_intents: int = 4
    """Number of intent ids the oracle variant can embed (the toys: destination place ids)."""
    # --- chunking
    chunk_size: int = 8
    """H: actions per predicted chunk (GR00T's LIBERO setting)."""
    n_action_steps: int = 4
    """r: actions executed from each chunk before replanning (1 <= r <= H)."""
    # --- current-context encoder q_psi and the shared width d
    context_encoder: str = "toy"
    """q_psi by its name in CONTEXT_ENCODER_REGISTRY (toy: CurrentContextEncoder)."""
    context_encoder_kwargs: dict = dataclasses.field(default_factory=dict)
    """Keyword arguments of the context encoder's factory (JSON; none for toy)."""
    freeze_context_encoder: bool = False
    """Freeze q_psi; the paper trains its Qwen3-VL jointly with the policy (StarVLA's recipe)."""
    d_model: int = 64
    """d: width of the current-context tokens, the fused context and the DiT."""
    n_heads: int = 4
    """Attention heads everywhere (d_model and history_dim must be multiples)."""
    context_keypoints: int = 16
    """Spatial-softmax keypoint tokens per frame in q_psi (0: patch tokens only)."""
    n_context_layers: int = 2
    """Transformer layers of the current-context encoder."""
    mlp_ratio: int = 2
    """Hidden width of every feed-forward block, as a multiple of its input width."""
    # --- history encoder g_phi and its window h_t^K
    history_encoder: str = "vggt_mini"
    """g_phi by its name in HISTORY_ENCODER_REGISTRY (toys: vggt_mini, cnn)."""
    history_encoder_kwargs: dict = dataclasses.field(default_factory=dict)
    """Keyword arguments of the history encoder's factory (JSON; none for the toys)."""
    history_dim: int = 64
    """d_h: width of the history tokens U_t."""
    history_image_size: int = 24
    """The history encoder sees frames average-pooled to this size (a divisor of image_size)."""
    history_patch_size: int = 4
    """vggt_mini: pixels per patch side at history_image_size (a power of 2)."""
    history_k: int = 16
    """K: number of history frames (the paper's best K = 16)."""
    history_window: str = "last"
    """Window rule: last (t-K..t-1) | uniform (K evenly spaced in t-L..t-1) | stride | current."""
    history_span: int = 16
    """L: the span the 'uniform' rule spreads its K frames over (K <= L)."""
    history_stride: int = 2
    """Step between frames for the 'stride' rule."""
    history_include_current: bool = False
    """Append the current frame o_t to the history window (the paper's h_t^K excludes it)."""
    history_frame_layers: int = 1
    """vggt_mini: frame-wise attention layers over [camera, registers, patches] of one frame."""
    history_mix_layers: int = 2
    """Cross-frame layers (vggt_mini: global + frame-wise pairs; cnn: temporal layers)."""
    freeze_history_encoder: bool = True
    """Freeze g_phi after its geometry pretraining, as the paper freezes VGGT."""
    history_cue_target: bool = True
    """g_phi's pretraining also regresses what each frame shows of a transient cue: whether a
    cue marker shows and where (read from the pixels: frame content, never the intent label).
    A departure: VGGT's targets are geometry only. False: geometry targets only. On by default,
    decided on development seeds (docs/history_reader.md); on a task without a cue it changes
    no number. Only a toy g_phi is pretrained here (a full-size one comes pretrained and
    ignores it)."""
    use_intent_token: bool = True
    """Append e_t to the context (False: the 'fusion only' ablation)."""
    intent_pool: str = "mean"
    """Pool of e_t = W_e Pool(U_t), which the paper does not fix: mean over the 5K tokens, or
    attention (a learned score per token, softmax over the window), which can keep one
    frame's transient cue that a mean over 5K tokens dilutes."""
    history_frame_age: bool = False
    """Add each window frame's age (steps before t) to its tokens of U~_t, so that the fusion's
    keys say how far back a frame lies (a departure: Eq. 4 has no such term; the memory
    baseline's keys carry TE(age)). False: U~_t as in Eq. 4."""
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
    memory_entries: str = "context"
    """What one bank entry is: context = 5 pooled tokens of q_psi's own output for that frame
    (MemoryVLA's bank holds the VLM's tokens); history = the frozen, geometry-pretrained g_phi's
    5 per-frame tokens (IntentVLA-mini's encoder read by MemoryVLA's reader)."""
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
    """torch device of the weights and batches: cpu | cuda | cuda:N."""
    autocast_dtype: str = "none"
    """Mixed precision of every forward pass: none | bf16 (trained weights stay float32)."""

    # smallest accepted value of each integer field (1 where not listed)
    _INT_MINIMUM = {"context_keypoints": 0, "memory_length": 2, "image_size": 16,
                    "history_image_size": 8, "history_patch_size": 2}

    def __post_init__(self):
        self.instructions = tuple(self.instructions)
        for f in dataclasses.fields(self):  # each field on its own: type and range
            value, low = getattr(self, f.name), self._INT_MINIMUM.get(f.name, 1)
            if f.type == "int" and (not isinstance(value, int) or isinstance(value, bool) or value < low):
                raise bad_value(f.name, value, f"an integer >= {low}")
            if f.type == "float" and not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise bad_value(f.name, value, "a finite number")
            if f.type == "bool" and not isinstance(value, bool):
                raise bad_value(f.name, value, "True or False")
        choices = {"variant": VARIANTS, "history_window": WINDOW_RULES, "autocast_dtype": AUTOCAST_DTYPES,
                   "memory_entries": MEMORY_ENTRIES, "intent_pool": INTENT_POOLS,
                   "context_encoder": CONTEXT_ENCODER_REGISTRY, "history_encoder": HISTORY_ENCODER_REGISTRY}
        for name, accepted in choices.items():
            if getattr(self, name) not in accepted:
                what = f"a registered name {tuple(accepted)}" if isinstance(accepted, dict) else accepted
                raise bad_value(name, getattr(self, name), what)
        for name in ("context_encoder_kwargs", "history_encoder_kwargs"):
            if not _is_json_object(getattr(self, name)):
                raise bad_value(name, getattr(self, name), "a JSON object (dict with str keys and JSON values)")
        if not isinstance(self.device, str) or not re.fullmatch(r"cpu|cuda(:\d+)?", self.device):
            raise bad_value("device", self.device, "a torch device string: cpu, cuda, cuda:N")
        if not all(isinstance(s, str) and s.strip() for s in self.instructions):
            raise bad_value("instructions", self.instructions, INSTRUCTIONS_ACCEPTED)
        self._check_across_fields()

    def _check_across_fields(self) -> None:
        """The rules that tie one field to another."""
        if self.n_action_steps > self.chunk_size:
            raise bad_value("n_action_steps", self.n_action_steps,
                            f"an integer r with 1 <= r <= chunk_size H = {self.chunk_size}")
        if self.image_size % 8:
            raise bad_value("image_size", self.image_size, "a multiple of 8, >= 16")
        hs, ps = self.history_image_size, self.history_patch_size
        if hs % 4 or self.image_size % hs:
            raise bad_value("history_image_size", hs, f"a multiple of 4, >= 8, dividing image_size = {self.image_size}")
        if ps & (ps - 1) or hs % ps:
            raise bad_value("history_patch_size", ps, f"a power of 2 >= 2 dividing history_image_size = {hs}")
        for name in ("d_model", "history_dim"):
            if getattr(self, name) % self.n_heads:
                raise bad_value(name, getattr(self, name), f"a multiple of n_heads = {self.n_heads}")
        if self.history_window == "uniform" and self.history_k > self.history_span:
            raise bad_value("history_k", self.history_k, f"<= history_span = {self.history_span} for the 'uniform' rule")
        if self.variant == "raw_uniform" and self.raw_k > self.raw_span:
            raise bad_value("raw_k", self.raw_k, f"<= raw_span = {self.raw_span}")
        if self.variant == "memory" and self.memory_entries == "history" and not self.freeze_history_encoder:
            raise bad_value("freeze_history_encoder", False,
                            "True for the memory variant (its bank holds precomputed entries)")
        if not 0.0 < self.flow_s_cap <= 1.0 or self.flow_beta_alpha <= 0 or self.flow_beta_beta <= 0:
            raise ValueError(f"flow_s_cap={self.flow_s_cap}, flow_beta_alpha={self.flow_beta_alpha}, "
                             f"flow_beta_beta={self.flow_beta_beta}; accepted: 0 < cap <= 1, alpha, beta > 0")

    def encoder_window(self) -> "WindowSpec":
        """The window g_phi reads (intent) and is pretrained on."""
        return WindowSpec(self.history_k, self.history_window, self.history_span,
                          self.history_stride, self.history_include_current)

    def reads_history_encoder(self) -> bool:
        """Whether this variant builds g_phi: intent, oracle, and a memory bank of g_phi's tokens."""
        return self.variant in HISTORY_VARIANTS or (self.variant == "memory" and self.memory_entries == "history")

    def memory_entry_dim(self) -> int:
        """Width of one memory bank token: d (q_psi's) or d_h (g_phi's)."""
        return self.d_model if self.memory_entries == "context" else self.history_dim

    def variant_window(self) -> "WindowSpec | None":
        """The frames a variant reads besides o_t; None for frame and memory (a bank)."""
        if self.variant in HISTORY_VARIANTS:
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
        """The config a stored ``to_dict`` describes; a field added later that ``d`` lacks
        takes the value earlier configs had (FIELDS_ADDED_LATER), not today's default."""
        if not isinstance(d, dict):
            raise ValueError(f"config must be a JSON object; got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown config fields {unknown}; accepted: {sorted(known)}")
        return cls(**{**FIELDS_ADDED_LATER, **d})


def _is_json_object(value) -> bool:
    try:
        json.dumps(value)
    except (TypeError, ValueError):
        return False
    return isinstance(value, dict) and all(isinstance(k, str) for k in value)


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
            raise bad_value("window rule", self.rule, WINDOW_RULES)
        if k < 1:
            raise bad_value("K", k, "an integer >= 1")
        if self.rule == "last":
            off = -np.arange(k, 0, -1)
        elif self.rule == "uniform":
            if k > self.span:
                raise bad_value("K", k, f"<= span L = {self.span} for the 'uniform' rule")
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


# ============================================================================ layers
class WordTokenizer:
    """Word-level tokenizer built from instruction strings: ids 0 <pad>, 1 <unk>, then words."""

    PAD, UNK = 0, 1

    def __init__(self, instructions):
        if not instructions:
            raise bad_value("instructions", tuple(instructions), INSTRUCTIONS_ACCEPTED)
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


@contextlib.contextmanager
def own_rng_stream():
    """Build an optional module (one a switch adds) on a stream of its own, drawn from the
    outer RNG's state without advancing it: every other weight starts the same with and without
    the switch (a paired comparison on one seed), and its weights are not a copy of the next
    module's (which a plain fork of the outer state would give)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(torch.randint(2 ** 62, ())) + 1)
        yield


def learned_embedding(*shape: int, std: float = 0.02) -> nn.Parameter:
    """A learned table (position, slot or token-type embedding), initialised N(0, std^2)."""
    return nn.Parameter(torch.randn(*shape) * std)


def sincos_2d(side: int, dim: int) -> Tensor:
    """Fixed 2D sin-cos position embedding (1, side*side, dim), as MAE / ViT use: half the
    channels encode the row, half the column (why: docs/design_notes.md, "Position embeddings")."""
    coords = torch.arange(side, dtype=torch.float32)
    rows = sinusoidal_embedding(coords, dim // 2, max_period=100.0)
    cols = sinusoidal_embedding(coords, dim - dim // 2, max_period=100.0)
    return torch.cat([rows[:, None].expand(side, side, -1), cols[None].expand(side, side, -1)], -1).reshape(1, side * side, dim)


class SpatialSoftmax(nn.Module):
    """Keypoints: per channel, the softmax-weighted mean pixel position (x, y) in [-1, 1]."""

    def forward(self, x: Tensor) -> Tensor:
        b, c, h, w = x.shape
        attn = x.flatten(2).softmax(-1).view(b, c, h, w)
        ys = torch.linspace(-1, 1, h, device=x.device)
        xs = torch.linspace(-1, 1, w, device=x.device)
        return torch.cat([(attn.sum(2) * xs).sum(-1), (attn.sum(3) * ys).sum(-1)], 1)  # (b, 2c)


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
    S/2, embedded by a small MLP plus a keypoint id. Why: a small CNN from scratch does not
    localise objects as a pretrained VLM does (docs/design_notes.md, "Keypoint tokens").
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
            self.keypoint_id = learned_embedding(1, self.n_keypoints, d)
        self.image_pos = learned_embedding(1, (cfg.image_size // 8) ** 2, d)  # learned, on top of:
        self.register_buffer("image_sincos", sincos_2d(cfg.image_size // 8, d), persistent=False)
        self.frame_slot = learned_embedding(n_extra_frames + 1, 1, d)  # last slot = the current frame
        self.word_emb = nn.Embedding(vocab_size, d)
        self.word_pos = learned_embedding(1, text_len, d)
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
        self.frame_pos = learned_embedding(cfg.encoder_window().n_frames, 1, d_h)  # window position, oldest = 0
        self.camera_head = nn.Linear(d_h, cfg.geometry_dim)  # camera token -> its frame's geometry
        self.register_head = nn.Linear(N_REGISTERS * d_h, cfg.geometry_dim)  # registers -> change
        # camera token -> [shows, x, y] of the frame's cue marker (config.history_cue_target).
        with own_rng_stream():  # built only when switched on
            self.cue_head = nn.Linear(d_h, CUE_TARGET_DIM) if cfg.history_cue_target else None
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
        self.patch_pos = learned_embedding(1, side * side, d_h)  # learned, on top of:
        self.register_buffer("patch_sincos", sincos_2d(side, d_h), persistent=False)
        self.special = learned_embedding(1, N_SPECIAL, d_h)  # [camera, register x4]
        self.slot = learned_embedding(2, N_SPECIAL, d_h)  # slot 0: first frame of the window; slot 1: others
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
        self.token_type = learned_embedding(1, 1, N_SPECIAL, d_h)  # camera vs register identity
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
# touching the rest of the model. Adapters over real libraries register themselves here with
# register_context_encoder / register_history_encoder when their module is imported.
#
# Context-encoder protocol (q_psi), what IntentVLA relies on:
#     factory(cfg, n_extra_frames, **kwargs) -> nn.Module  (n_extra_frames > 0: raw_* variants)
#     forward(image (B,3,S,S) float in [0,1], text_ids (B,T) long, proprio (B,P) normalised,
#             extra_images (B,n_extra_frames,3,S,S) or None)
#         -> F_t (B, N, d) with d = config.d_model, and its padding mask (B, N) bool (True =
#            padding) or None. N is free.
#     optional tokenize(texts: list[str]) -> (len(texts), T) long and vocab_size: int, when the
#         encoder has its own tokenizer; without them the policy's word-level tokenizer over
#         config.instructions is used.
# History-encoder protocol (g_phi):
#     factory(cfg, **kwargs) -> nn.Module
#     forward(frames (B,K,3,S,S) float in [0,1], oldest first) -> U_t (B, 5K, d_h), per frame its
#         camera token then its 4 register tokens, d_h = config.history_dim.
#     optional per-frame split, encode_frames(frames (N,3,S,S)) -> (N, 5, d_h) and
#         mix(tokens (B,K,5,d_h)) -> U_t (see HistoryEncoder): lets a frozen encoder run once per
#         dataset frame (cached); needed by the memory variant and the geometry pretraining.
#         Without it (e.g. VGGT, whose global attention makes every frame's tokens depend on the
#         whole window) the encoder runs on the window's frames for every sample.
# A policy runs both once on a dummy input when it is built (``check_encoders``, after the
# registries), so that a wrong width or token count fails there naming expected and got.
CONTEXT_ENCODER_REGISTRY: dict[str, Callable[..., nn.Module]] = {}
HISTORY_ENCODER_REGISTRY: dict[str, Callable[..., nn.Module]] = {}


def _register(registry: dict, kind: str, name: str, factory: Callable | None, replace: bool):
    def add(fn: Callable) -> Callable:
        if not isinstance(name, str) or not name:
            raise bad_value(f"{kind} name", name, "a non-empty string")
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


def build_context_encoder(cfg: IntentVLAConfig, n_extra_frames: int = 0) -> nn.Module:
    """q_psi named by config.context_encoder, built with config.context_encoder_kwargs."""
    return CONTEXT_ENCODER_REGISTRY[cfg.context_encoder](cfg, n_extra_frames, **cfg.context_encoder_kwargs)


def build_history_encoder(cfg: IntentVLAConfig) -> nn.Module:
    """g_phi named by config.history_encoder, built with config.history_encoder_kwargs."""
    return HISTORY_ENCODER_REGISTRY[cfg.history_encoder](cfg, **cfg.history_encoder_kwargs)


def is_per_frame(encoder: nn.Module) -> bool:
    """True if g_phi has the per-frame split (encode_frames, mix) that caching relies on."""
    return callable(getattr(encoder, "encode_frames", None)) and callable(getattr(encoder, "mix", None))


@torch.no_grad()
def check_encoders(net: nn.Module, text_ids: Tensor) -> None:
    """Run q_psi and g_phi once on a dummy input of batch 1 and check what they give against what
    the rest of the network was built for (d_model; 5 tokens of width history_dim per frame), so
    that a plugged encoder of the wrong size fails when the policy is built, naming expected and
    got. ``text_ids`` (1, T): the default instruction, tokenised."""
    cfg, dev = net.config, text_ids.device
    s, k_raw = cfg.image_size, cfg.variant_window().n_frames if cfg.variant in RAW_VARIANTS else 0
    extra = torch.zeros(1, k_raw, 3, s, s, device=dev) if k_raw else None
    out = net.context_encoder(torch.zeros(1, 3, s, s, device=dev), text_ids,
                              torch.zeros(1, cfg.proprio_dim, device=dev), extra)
    feats, mask = out if isinstance(out, tuple) and len(out) == 2 else (out, None)
    got = tuple(feats.shape) if isinstance(feats, Tensor) else type(out).__name__
    if not isinstance(feats, Tensor) or feats.dim() != 3 or got[0] != 1 or got[2] != cfg.d_model:
        raise ValueError(f"context encoder {cfg.context_encoder!r}: F_t has shape {got}; "
                         f"expected (1, N, d_model = {cfg.d_model}) and a padding mask or None "
                         "(set d_model to its width, or make it project to d_model)")
    if mask is not None and (not isinstance(mask, Tensor) or mask.dtype != torch.bool
                             or tuple(mask.shape) != got[:2]):
        shown = f"{tuple(mask.shape)} {mask.dtype}" if isinstance(mask, Tensor) else type(mask).__name__
        raise ValueError(f"context encoder {cfg.context_encoder!r}: its padding mask is {shown}; "
                         f"expected a bool tensor {got[:2]} (True = padding) or None")
    enc = net.history_encoder
    if enc is None:
        return
    k = cfg.encoder_window().n_frames
    want = (1, N_SPECIAL * k, cfg.history_dim)
    u = enc(torch.zeros(1, k, 3, s, s, device=dev))
    got = tuple(u.shape) if isinstance(u, Tensor) else type(u).__name__
    if got != want:
        raise ValueError(f"history encoder {cfg.history_encoder!r}: U_t has shape {got} for K = {k} "
                         f"frames; expected (1, 5K, history_dim) = {want} (1 camera + 4 register "
                         "tokens per frame)")
    if is_per_frame(enc):
        got = tuple(enc.encode_frames(torch.zeros(k, 3, s, s, device=dev)).shape)
        if got != (k, N_SPECIAL, cfg.history_dim):
            raise ValueError(f"history encoder {cfg.history_encoder!r}: encode_frames gives {got} for "
                             f"{k} frames; expected {(k, N_SPECIAL, cfg.history_dim)}")


def _toy(cls, field: str, with_tokenizer: bool):
    def factory(cfg, *args, **kwargs):
        if kwargs:
            raise bad_value(field, kwargs, f"{{}} for the toy {cls.__name__} (its sizes are config fields)")
        if with_tokenizer:
            tok = WordTokenizer(cfg.instructions)
            return cls(cfg, len(tok.vocab), tok.max_len, *args)
        return cls(cfg, *args)
    return factory


register_context_encoder("toy", _toy(CurrentContextEncoder, "context_encoder_kwargs", True))
register_history_encoder("vggt_mini", _toy(VGGTMiniEncoder, "history_encoder_kwargs", False))
register_history_encoder("cnn", _toy(CNNHistoryEncoder, "history_encoder_kwargs", False))


# ============================================================================ fusion
class HistoryProjection(nn.Module):
    """U~_t = LN(W_h U_t),  e_t = W_e Pool(U_t)  (paper Eq. 4-5).

    Pool (config.intent_pool; the paper does not fix it): the mean over the 5K history tokens,
    or attention pooling, Pool(U) = sum_i softmax_i(w . U_i) U_i. With ``ages`` (K,), the steps
    before t of the window's frames (config.history_frame_age, a departure from Eq. 4), each
    frame's 5 tokens get W_a TE(age) added: U~_t = LN(W_h U_t) + W_a TE(age). The ages are the
    window's nominal offsets, also for the copies of the first frame that pad a window at the
    episode start (the memory bank's ages are each entry's true one). Returns U~_t
    (B, 5K, d) and e_t as one token (B, 1, d), the reshape of Eq. 7."""

    def __init__(self, d_h: int, d: int, pool: str = "mean", ages: Tensor | None = None):
        super().__init__()
        self.W_h, self.norm, self.W_e = nn.Linear(d_h, d), nn.LayerNorm(d), nn.Linear(d_h, d)
        if pool not in INTENT_POOLS:
            raise bad_value("pool", pool, INTENT_POOLS)
        with own_rng_stream():  # built only when switched on
            self.score = nn.Linear(d_h, 1) if pool == "attention" else None
            self.W_a = nn.Linear(d, d) if ages is not None else None
        if ages is not None:
            age_code = sinusoidal_embedding(ages.float(), d).repeat_interleave(N_SPECIAL, 0)
            self.register_buffer("age_code", age_code, persistent=False)  # (5K, d), fixed by the window

    def forward(self, u: Tensor) -> tuple[Tensor, Tensor]:
        u_tilde = self.norm(self.W_h(u))
        if self.W_a is not None:
            u_tilde = u_tilde + self.W_a(self.age_code)
        pooled = u.mean(1) if self.score is None else (torch.softmax(self.score(u), 1) * u).sum(1)
        return u_tilde, self.W_e(pooled)[:, None]


class GatedCrossAttentionFusion(nn.Module):
    """F'_t = F_t + sigma(alpha) * MHA(Q = LN(F_t), K = U~_t, V = U~_t)  (paper Eq. 6).

    alpha is one learned scalar. Its initial value is not given in the paper; we start at
    ``gate_init`` = 0, i.e. sigma(alpha) = 0.5, half open (why: docs/design_notes.md, "The gate
    starts half open")."""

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
        self.pos = learned_embedding(1, horizon, d)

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
                proprio: Tensor, condition: Tensor | None = None) -> Tensor:
        """x (B,H,d_a) = X_s, s (B,), context (B,N,d), proprio (B,P) normalised -> v (B,H,d_a).
        ``condition`` (B, d), if given, is added to the flow-time embedding that drives every
        block's adaptive norm (the oracle's true intent)."""
        temb = self.time_embed(sinusoidal_embedding(1000 * s, context.shape[-1]))
        if condition is not None:
            temb = temb + condition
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


# ============================================================================ the network
def append_token(feats: Tensor, mask: Tensor | None, token: Tensor | None) -> tuple[Tensor, Tensor | None]:
    """[feats ; token] along the token axis, and the padding mask grown by one (not padding)."""
    if token is None:
        return feats, mask
    return torch.cat([feats, token], 1), None if mask is None else F.pad(mask, (0, 1), value=False)


class IntentVLA(nn.Module):
    """IntentVLA-mini and its baselines as one network; ``config.variant`` picks the context.

    ``forward(batch)`` returns L_flow and ``sample(batch, n)`` draws chunks. The batch is the
    network's own: checked and normalised by ``intentvla_policy.IntentVLAPolicy`` (the boundary),
    all tensors on the network's device and sharing the batch size B:
      image            (B,3,S,S) float in [0,1]      the current frame o_t
      instruction_ids  (B,T) long                    the instruction l, tokenised
      proprio          (B,P) float, normalised
      actions          (B,H,d_a) normalised to [-1,1] the target chunk tau_t (forward only)
      flow_noise       (B*repeats,H,d_a), flow_time (B*repeats,)   eps and s (forward only)
      history_tokens   (B,K',5,d_h): cached per-frame tokens of the window (intent, frozen
                       per-frame g_phi), or
      history_images   (B,K',3,S,S): the window frames (raw_last / raw_uniform; intent)
      memory_tokens    (B,L,5,d or d_h), memory_age (B,L) long, memory_mask (B,L) bool (memory)
      intent           (B,) long, the true intent (oracle)
    """

    def __init__(self, cfg: IntentVLAConfig):
        super().__init__()
        self.config = cfg
        window = cfg.variant_window()
        self.context_encoder = build_context_encoder(cfg, window.n_frames if cfg.variant in RAW_VARIANTS else 0)
        self.history_encoder = build_history_encoder(cfg) if cfg.reads_history_encoder() else None
        if cfg.variant == "memory" and self.history_encoder is not None and not is_per_frame(self.history_encoder):
            raise bad_value("history_encoder", cfg.history_encoder, "one with per-frame tokens "
                            "(encode_frames, mix) for the memory variant, whose bank holds them")
        if cfg.variant in HISTORY_VARIANTS:
            ages = torch.as_tensor(-window.offsets()) if cfg.history_frame_age else None
            self.history_projection = HistoryProjection(cfg.history_dim, cfg.d_model, cfg.intent_pool, ages)
            self.fusion = GatedCrossAttentionFusion(cfg.d_model, cfg.n_heads, cfg.gate_init)
        if cfg.variant == "memory":
            self.memory_reader = GatedMemoryReader(cfg.memory_entry_dim(), cfg.d_model, cfg.n_heads)
        if cfg.variant == "oracle":
            self.intent_embedding = nn.Embedding(cfg.num_intents, cfg.d_model)
        self.action_head = FlowMatchingActionHead(cfg)
        self.apply_freeze()

    def apply_freeze(self) -> None:
        """requires_grad off for the encoders the config freezes (g_phi by default, as the paper)."""
        if self.history_encoder is not None:
            self.history_encoder.requires_grad_(not self.config.freeze_history_encoder)
        self.context_encoder.requires_grad_(not self.config.freeze_context_encoder)

    def train(self, mode: bool = True) -> "IntentVLA":
        """As nn.Module.train, but frozen encoders stay in eval mode (no dropout or norm-statistic
        updates inside a frozen backbone)."""
        super().train(mode)
        for enc, frozen in ((self.context_encoder, self.config.freeze_context_encoder),
                            (self.history_encoder, self.config.freeze_history_encoder)):
            if enc is not None and frozen:
                enc.eval()
        return self

    def encode_history(self, batch: dict) -> Tensor:
        """U_t = g_phi(h_t^K) (B, 5K', d_h): from cached per-frame tokens (only ``mix`` runs) or
        from the window frames."""
        enc = self.history_encoder
        with torch.set_grad_enabled(not self.config.freeze_history_encoder and torch.is_grad_enabled()):
            if "history_tokens" in batch:
                return enc.mix(batch["history_tokens"])
            frames = batch["history_images"]
            if not is_per_frame(enc):
                return enc(frames)
            b, k = frames.shape[:2]
            return enc.mix(enc.encode_frames(frames.flatten(0, 1)).view(b, k, N_SPECIAL, -1))

    def encode_context(self, batch: dict) -> tuple[Tensor, Tensor | None]:
        """The context C_t (B, N_c, d) the action head attends to, and its padding mask or None.

            frame, raw_*:  C_t = F_t = q_psi(o_t, l)          (raw_*: past frames as image tokens)
            intent:        C_t = [F'_t ; e_t]                 (Eq. 7; F'_t alone without e_t)
            memory:        C_t = gated read of a memory bank by F_t
            oracle:        C_t = [F'_t ; e_t ; embed(true intent)]: IntentVLA-mini's context plus
                           the true intent, whose embedding also conditions the DiT's adaptive
                           norms (``condition``): the ceiling of what a better history code
                           could add
        """
        cfg = self.config
        raw = batch["history_images"] if cfg.variant in RAW_VARIANTS else None
        feats, mask = self.context_encoder(batch["image"], batch["instruction_ids"], batch["proprio"], raw)
        if cfg.variant in HISTORY_VARIANTS:
            u_tilde, e = self.history_projection(self.encode_history(batch))  # Eqs. 4-5
            feats = self.fusion(feats, u_tilde)  # Eq. 6: F'_t
            feats, mask = append_token(feats, mask, e if cfg.use_intent_token else None)  # Eq. 7
            if cfg.variant == "intent":
                return feats, mask
        if cfg.variant == "memory":
            bank = (batch["memory_tokens"], batch["memory_age"], batch["memory_mask"])
            return self.memory_reader(feats, *bank), mask
        if cfg.variant == "oracle":
            return append_token(feats, mask, self.intent_embedding(batch["intent"])[:, None])
        return feats, mask

    @torch.no_grad()
    def memory_entry(self, image: Tensor, instruction_ids: Tensor, proprio: Tensor) -> Tensor:
        """One MemoryVLA bank entry per frame from q_psi's own output F = q_psi(o, l) (B, N, d):

            m = [ mean_n F_n ; mean of F over each of 4 consecutive quarters of its N tokens ]

        (B, 5, d): one pooled 'cognitive' token and four pooled 'perceptual' tokens, the same
        5 tokens per frame that g_phi keeps. Toy departure: MemoryVLA's perceptual stream is
        256 compressed vision tokens and its cognitive token the LLM's output; here both are
        pools of the small q_psi's tokens (images, keypoints, words and proprio in that order).
        Entries carry no gradient, as a bank written during the rollout carries none."""
        feats, _ = self.context_encoder(image, instruction_ids, proprio)
        quarters = torch.tensor_split(feats, N_REGISTERS, dim=1)
        return torch.stack([feats.mean(1)] + [q.mean(1) for q in quarters], 1).float()

    def condition(self, batch: dict) -> Tensor | None:
        """The oracle's true intent as a conditioning of every DiT block's adaptive norm (None for
        the other variants). Why not a context token alone: the oracle is meant as a ceiling, and
        a lone extra context token was ignored in training (its held-out loss stayed at
        frame-only's); a conditioning of every block's norms cannot be skipped."""
        return self.intent_embedding(batch["intent"]) if self.config.variant == "oracle" else None

    def forward(self, batch: dict) -> Tensor:
        """L_flow on one batch: X_s = (1 - s) eps + s tau, V_theta(X_s, s | C_t) against tau - eps."""
        context, mask = self.encode_context(batch)
        proprio, actions, cond = batch["proprio"], batch["actions"], self.condition(batch)
        repeats = self.config.flow_repeats
        if repeats > 1:  # StarVLA's repeated diffusion steps: more (eps, s) per context
            context, proprio, actions = (x.repeat_interleave(repeats, 0) for x in (context, proprio, actions))
            mask = None if mask is None else mask.repeat_interleave(repeats, 0)
            cond = None if cond is None else cond.repeat_interleave(repeats, 0)
        noise, s = batch["flow_noise"], batch["flow_time"]
        velocity = self.action_head(flow_interpolate(noise, actions, s), s, context, mask, proprio, cond)
        return flow_matching_loss(velocity.float(), actions, noise)

    @torch.no_grad()
    def sample(self, batch: dict, n: int) -> Tensor:
        """n chunks per row, (B, n, H, d_a) in normalised units: Euler steps from eps ~ N(0, I),
        the context computed once and shared by the n samples."""
        cfg = self.config
        context, mask = self.encode_context(batch)
        b = context.shape[0]
        context, proprio = context.repeat_interleave(n, 0), batch["proprio"].repeat_interleave(n, 0)
        mask = None if mask is None else mask.repeat_interleave(n, 0)
        cond = self.condition(batch)
        cond = None if cond is None else cond.repeat_interleave(n, 0)
        x0 = torch.randn(b * n, cfg.chunk_size, cfg.action_dim, device=context.device)
        velocity = lambda x, s: self.action_head(x, s, context, mask, proprio, cond).float()  # noqa: E731
        return euler_sample(velocity, x0, cfg.num_inference_steps).view(b, n, cfg.chunk_size, cfg.action_dim)

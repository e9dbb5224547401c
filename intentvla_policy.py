"""IntentVLA-mini's policy: the LeRobot-style wrapper a user calls over the network of
``intentvla_mini.py`` (as LeRobot's ``ACTPolicy`` wraps ``ACT``).

What lives here: the boundary (``prepare_images``, ``check_finite``, and the network's
``check_encoders`` when a policy is built: each input checked once, with an error naming the
value and what is accepted); ``IntentVLAPolicy`` (tokenizer, normalisation, ``compute_loss``
/ ``generate_chunks``, the rollout API ``reset`` / ``select_action`` / ``sample_chunks``,
``save_pretrained`` / ``from_pretrained``: JSON files and a plain state dict, written
atomically, loaded without unpickling code); ``Rollout``, one closed-loop episode's state, so
that ``select_actions`` steps many episodes in one pass.
What does not: the network and its config (``intentvla_mini.py``), the tasks' instructions
(``toy_env.py``), what training computes once from demos (``train_toy.py``), the history
ablations (``evaluation.py``, through a rollout's ``history_transform``).
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
from collections import deque
from typing import Callable

import numpy as np
import torch
import torch.nn as nn

from intentvla_mini import (HISTORY_VARIANTS, N_SPECIAL, IntentVLA, IntentVLAConfig, MemoryBank, WordTokenizer,
                            bad_value, check_encoders, is_per_frame, sample_flow_time)
from run_utils import atomic_write, load_tensors, read_json

Tensor = torch.Tensor

CONFIG_FILE, NORM_FILE, WEIGHTS_FILE = "config.json", "normalization.json", "model.pt"
PROPRIO_BOUND = 1e3  # |proprio| beyond this (env units) is a units mistake, not a state


def prepare_images(images, image_size: int, name: str = "images", lead_dims: int = 1) -> Tensor:
    """Check and convert frames: uint8 (..., S, S, 3) -> float (..., 3, S, S) in [0, 1]; float
    (..., 3, S, S) passes through, checked (finite, in [0, 1]). ``lead_dims`` leading dims, e.g.
    1 for (N, ...), 2 for (B, K, ...). Anything else raises ValueError naming what was given."""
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
        if x.numel() and (float(x.min()) < 0.0 or float(x.max()) > 1.0):
            raise ValueError(f"{name}: float values in [{float(x.min()):.4g}, {float(x.max()):.4g}]; accepted: "
                             "[0, 1] (for 0..255 values divide by 255, or pass the uint8 frame as it is)")
        return x.float()
    raise ValueError(f"{name}: got dtype {x.dtype}; accepted: {accepted}")


def check_finite(x, name: str, shape: tuple, bound: float | None = None) -> Tensor:
    """x as a float32 tensor of exactly ``shape`` with no NaN/inf (and |x| <= bound), else ValueError."""
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, Tensor) else x, dtype=torch.float32)
    if tuple(t.shape) != tuple(shape):
        raise ValueError(f"{name}: got shape {tuple(t.shape)}; accepted: {tuple(shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: contains NaN or inf; accepted: finite values")
    if bound is not None and t.numel() and float(t.abs().max()) > bound:
        raise ValueError(f"{name}: values up to {float(t.abs().max()):.4g}; accepted: finite values within "
                         f"+-{bound:g} (env units: check the units)")
    return t


@dataclasses.dataclass
class Rollout:
    """The state of one closed-loop episode: past frames by step, the memory bank (memory
    variant), the queue of actions still to execute, and the chunk last planned.

    ``history_transform(entries, current) -> entries``, if set, is applied to the history the
    model reads at every decision: entries (n, ...) are the window's frames (or their tokens;
    memory: the bank's filled entries), oldest first, and current (...) is o_t's. Evaluation's
    history ablations are such transforms (``evaluation.history_transform``)."""

    bank: "MemoryBank | None" = None
    history_transform: Callable[[Tensor, Tensor], Tensor] | None = None
    frames: dict = dataclasses.field(default_factory=dict)  # step -> checked frame (+ tokens)
    t: int = 0  # the step of the next observation
    queue: deque = dataclasses.field(default_factory=deque)
    last_chunk: np.ndarray | None = None


class IntentVLAPolicy(nn.Module):
    """The LeRobot-style wrapper over ``IntentVLA`` (``self.model``): what a user calls.

    It checks every input once, here; tokenises instructions; normalises proprio and actions
    with statistics from the demos; keeps the rollout state (frame buffer, action queue, memory
    bank); saves and loads. Batches for ``compute_loss`` / ``generate_chunks`` carry the keys of
    ``IntentVLA`` in user units: image uint8 (B,S,S,3) or float (B,3,S,S) in [0, 1]; proprio
    (B,P) and actions (B,H,d_a) in env units; history_images uint8 or float (B,K',...);
    instruction_ids optional (default: config.instructions[0]). ``train_toy.DemoBatches``
    builds them from demos.
    """

    def __init__(self, config: IntentVLAConfig):
        super().__init__()
        if not isinstance(config, IntentVLAConfig):
            raise TypeError(f"config must be an IntentVLAConfig; got {type(config).__name__}")
        cfg = self.config = config
        if torch.device(cfg.device).type == "cuda" and not torch.cuda.is_available():
            raise bad_value("device", cfg.device, "cpu (torch.cuda.is_available() is False here)")
        self.tokenizer = WordTokenizer(cfg.instructions)
        self.model = IntentVLA(cfg)
        # Normalisation statistics: saved as JSON beside the weights, so not in the state dict.
        for name, dim, value in (("proprio_mean", cfg.proprio_dim, 0.0), ("proprio_std", cfg.proprio_dim, 1.0),
                                 ("action_min", cfg.action_dim, -1.0), ("action_max", cfg.action_dim, 1.0)):
            self.register_buffer(name, torch.full((dim,), value), persistent=False)
        self.instruction = cfg.instructions[0]
        self.to(cfg.device)
        modes = {m: m.training for m in self.modules()}
        self.eval()
        with self.autocast():
            check_encoders(self.model, self.tokenize([self.instruction]))
        for m, mode in modes.items():
            m.training = mode
        self.reset()

    @property
    def device(self) -> torch.device:
        return self.proprio_mean.device

    def autocast(self):
        """The mixed-precision context of every forward pass (config.autocast_dtype: none | bf16)."""
        if self.config.autocast_dtype == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per part of the network and in total (frozen ones included)."""
        counts = {name: sum(p.numel() for p in m.parameters()) for name, m in self.model.named_children()}
        counts["total"] = sum(p.numel() for p in self.parameters())
        counts["trainable"] = sum(p.numel() for p in self.parameters() if p.requires_grad)
        return counts

    # ------------------------------------------------------------------ instructions
    def _own_tokenizer(self) -> bool:
        return callable(getattr(self.model.context_encoder, "tokenize", None))

    def tokenize(self, texts: list[str]) -> Tensor:
        """Instruction strings -> ids (len(texts), T): the context encoder's own tokenizer if it
        has one, else the word-level tokenizer over config.instructions."""
        if self._own_tokenizer():
            return torch.as_tensor(self.model.context_encoder.tokenize(list(texts)), dtype=torch.long).to(self.device)
        return torch.tensor([self.tokenizer.encode(t) for t in texts], dtype=torch.long, device=self.device)

    def vocab_size(self) -> int:
        """Number of instruction token ids the context encoder accepts."""
        return int(getattr(self.model.context_encoder, "vocab_size", len(self.tokenizer.vocab)))

    def unknown_words(self, text: str) -> list[str]:
        """Words of ``text`` the word-level tokenizer would map to <unk> ([] with an own tokenizer)."""
        return [] if self._own_tokenizer() else self.tokenizer.unknown_words(text)

    # ------------------------------------------------------------------ normalisation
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

    # ------------------------------------------------------------------ the boundary
    def prepare_images(self, images, name: str = "images", lead_dims: int = 1) -> Tensor:
        """``prepare_images`` on the policy's device. Call once on a dataset, not per batch."""
        return prepare_images(images, self.config.image_size, name, lead_dims).to(self.device)

    def _vector(self, x, name: str, shape: tuple, bound: float | None = None) -> Tensor:
        return check_finite(x, name, shape, bound).to(self.device)

    def _ids(self, x, name: str, shape: tuple, high: int | None = None) -> Tensor:
        """x as a long tensor of ``shape`` (None: any size) with ids in [0, high), else ValueError."""
        ids = torch.as_tensor(x, dtype=torch.long, device=self.device)
        fits = ids.dim() == len(shape) and all(w is None or g == w for g, w in zip(ids.shape, shape))
        in_range = not ids.numel() or (int(ids.min()) >= 0 and (high is None or int(ids.max()) < high))
        if not fits or not in_range:
            raise ValueError(f"{name}: got shape {tuple(ids.shape)}; accepted: {shape} ids in [0, {high or 'inf'})")
        return ids

    def model_batch(self, batch: dict) -> dict:
        """A user batch checked and turned into the network's (see ``IntentVLA``): images to
        float, proprio and actions normalised, the variant's history inputs checked."""
        if not isinstance(batch, dict) or "image" not in batch or "proprio" not in batch:
            raise ValueError("batch: accepted: a dict with at least 'image' and 'proprio'")
        cfg = self.config
        image = self.prepare_images(batch["image"], "image")
        b = len(image)
        proprio = self._vector(batch["proprio"], "proprio", (b, cfg.proprio_dim), PROPRIO_BOUND)
        out = {"image": image, "proprio": self.normalize_proprio(proprio)}
        if "instruction_ids" in batch:
            out["instruction_ids"] = self._ids(batch["instruction_ids"], "instruction_ids", (b, None), self.vocab_size())
        else:
            out["instruction_ids"] = self.tokenize([self.instruction]).expand(b, -1)
        if "actions" in batch:
            out["actions"] = self.normalize_actions(self._vector(batch["actions"], "actions", (b, cfg.chunk_size, cfg.action_dim)))
        window = cfg.variant_window()
        k = window.n_frames if window is not None else 0
        if cfg.variant in HISTORY_VARIANTS and "history_tokens" in batch:
            trains_encoder = not cfg.freeze_history_encoder and torch.is_grad_enabled()
            if is_per_frame(self.model.history_encoder) and not trains_encoder:
                out["history_tokens"] = self._vector(batch["history_tokens"], "history_tokens", (b, k, N_SPECIAL, cfg.history_dim))
            else:
                raise ValueError(f"batch['history_tokens'] skips g_phi's per-frame stage, which {cfg.history_encoder!r} "
                                 "lacks or a training step with freeze_history_encoder=False trains; accepted: batch['history_images']")
        elif window is not None:
            if "history_images" not in batch:
                raise ValueError(f"variant={cfg.variant!r} needs batch['history_images']"
                                 + (" or batch['history_tokens'] (cached)" if cfg.variant in HISTORY_VARIANTS else ""))
            frames = self.prepare_images(batch["history_images"], "history_images", lead_dims=2)
            if frames.shape[:2] != (b, k):
                raise ValueError(f"history_images: got {tuple(frames.shape[:2])} frames; accepted: ({b}, {k})")
            out["history_images"] = frames
        if cfg.variant == "memory":
            if "memory_tokens" not in batch:
                raise ValueError("the memory variant needs batch['memory_tokens'], ['memory_age'], ['memory_mask']")
            shape = (b, cfg.memory_length)
            out["memory_tokens"] = self._vector(batch["memory_tokens"], "memory_tokens",
                                                shape + (N_SPECIAL, cfg.memory_entry_dim()))
            out["memory_age"] = self._ids(batch["memory_age"], "memory_age", shape)
            out["memory_mask"] = torch.as_tensor(batch["memory_mask"], dtype=torch.bool, device=self.device)
            if tuple(out["memory_mask"].shape) != shape:
                raise ValueError(f"memory_mask: got {tuple(out['memory_mask'].shape)}; accepted: {shape}")
        if cfg.variant == "oracle":
            if "intent" not in batch:
                raise ValueError("the oracle variant needs batch['intent'] (the true intent ids)")
            out["intent"] = self._ids(torch.as_tensor(batch["intent"]).reshape(-1), "intent", (b,), cfg.num_intents)
        return out

    # ------------------------------------------------------------------ loss and sampling
    def draw_flow(self, n_rows: int) -> dict:
        """The random part of L_flow for n_rows samples: noise eps ~ N(0, I) and flow times s
        (flow_repeats of each per row), from the global torch RNG."""
        cfg = self.config
        n = n_rows * cfg.flow_repeats
        noise = torch.randn(n, cfg.chunk_size, cfg.action_dim, device=self.device)
        s = sample_flow_time(n, cfg.flow_beta_alpha, cfg.flow_beta_beta, cfg.flow_s_cap, self.device)
        return {"flow_noise": noise, "flow_time": s}

    def forward(self, batch: dict) -> Tensor:
        """The training loss, so that DistributedDataParallel (which synchronises gradients
        through forward) can wrap the policy."""
        return self.compute_loss(batch)

    def compute_loss(self, batch: dict) -> Tensor:
        """L_flow on one user batch; flow_noise / flow_time are drawn here unless the caller
        drew them (``draw_flow``, e.g. once for all data-parallel ranks)."""
        with self.autocast():
            inputs = self.model_batch(batch)
            if "actions" not in inputs:
                raise ValueError("compute_loss needs batch['actions'] (B, H, d_a), the target chunks")
            rows = len(inputs["actions"]) * self.config.flow_repeats
            flow = ({k: batch[k] for k in ("flow_noise", "flow_time") if k in batch}
                    or self.draw_flow(len(inputs["actions"])))
            noise, s = flow["flow_noise"].to(inputs["actions"]), flow["flow_time"].to(inputs["actions"])
            if tuple(noise.shape) != (rows,) + tuple(inputs["actions"].shape[1:]) or tuple(s.shape) != (rows,):
                raise ValueError(f"flow_noise {tuple(noise.shape)}, flow_time {tuple(s.shape)}; accepted: "
                                 f"({rows}, H, d_a) and ({rows},) (rows x flow_repeats)")
            return self.model({**inputs, "flow_noise": noise, "flow_time": s})

    @torch.no_grad()
    def generate_chunks(self, batch: dict, n: int = 1) -> Tensor:
        """n independent chunks per batch row: (B, n, H, d_a) in env units, clipped to [-1, 1]."""
        if not isinstance(n, int) or n < 1:
            raise bad_value("n", n, "an integer >= 1")
        with self.autocast():
            return self.unnormalize_actions(self.model.sample(self.model_batch(batch), n)).clamp(-1, 1)

    # ------------------------------------------------------------------ rollout API
    def reset(self) -> None:
        """Start an episode: a fresh ``Rollout`` (frame buffer, memory bank, action queue)."""
        self.rollout = self.new_rollout()

    def new_rollout(self, history_transform: Callable[[Tensor, Tensor], Tensor] | None = None) -> "Rollout":
        """The empty state of one episode (its history read through ``history_transform``, if
        given: see ``Rollout``); ``select_actions`` steps many of them at once."""
        bank = MemoryBank(self.config.memory_length) if self.config.variant == "memory" else None
        return Rollout(bank, history_transform)

    @property
    def last_chunk(self) -> np.ndarray | None:
        """The whole (H, d_a) chunk last planned by ``select_action``."""
        return self.rollout.last_chunk

    def queue_empty(self) -> bool:
        """True if the next select_action plans a new chunk."""
        return not self.rollout.queue

    def _observe(self, observations: list) -> list[dict]:
        """Checked frames of env observations; the per-frame history tokens of all of them come
        from one encoder call (each frame is encoded once and reused by every later window)."""
        frames = []
        for obs in observations:
            if not isinstance(obs, dict) or "image" not in obs or "proprio" not in obs:
                raise ValueError(f"obs: got {type(obs).__name__} with keys "
                                 f"{sorted(obs) if isinstance(obs, dict) else '-'}; accepted: a dict with 'image' and 'proprio'")
            image = obs["image"] if isinstance(obs["image"], Tensor) else np.asarray(obs["image"])
            instruction = obs.get("instruction", self.instruction)
            if not isinstance(instruction, str):
                raise bad_value("obs['instruction']", instruction, f"a string (or no key: {self.instruction!r})")
            frame = {"image": self.prepare_images(image[None], "obs['image']")[0],
                     "proprio": self._vector(obs["proprio"], "obs['proprio']", (self.config.proprio_dim,), PROPRIO_BOUND),
                     "instruction": instruction, "intent": obs.get("intent")}
            if self.config.variant == "oracle" and frame["intent"] is None:
                raise ValueError("the oracle variant needs obs['intent'] (the true intent id)")
            frames.append(frame)
        enc, images = self.model.history_encoder, torch.stack([f["image"] for f in frames])
        tokens = None
        if enc is not None and is_per_frame(enc):
            with self.autocast():
                tokens = enc.encode_frames(images).float()
        elif self.config.variant == "memory":  # memory_entries = 'context': q_psi's own tokens
            ids = self.tokenize([f["instruction"] for f in frames])
            proprio = self.normalize_proprio(torch.stack([f["proprio"] for f in frames]))
            with self.autocast():
                tokens = self.model.memory_entry(images, ids, proprio)
        for i, frame in enumerate(frames if tokens is not None else []):
            frame["tokens"] = tokens[i]
        return frames

    def _inference_batches(self, frames: list[dict], rollouts: list["Rollout"]) -> dict:
        """One batch, a row per rollout (``_inference_batch``), for one forward pass."""
        parts = [self._inference_batch(f, r) for f, r in zip(frames, rollouts)]
        return {k: torch.cat([b[k] for b in parts]) for k in parts[0]}

    def _inference_batch(self, frame: dict, rollout: "Rollout") -> dict:
        """A batch of one for the rollout's current step t from its buffer plus ``frame``."""
        t, cfg = rollout.t, self.config
        batch = {"image": frame["image"][None], "proprio": frame["proprio"][None],
                 "instruction_ids": self.tokenize([frame["instruction"]])}
        window, transform = cfg.variant_window(), rollout.history_transform
        if window is not None:
            key = "history_tokens" if cfg.variant in HISTORY_VARIANTS and "tokens" in frame else "history_images"
            part = "tokens" if key == "history_tokens" else "image"
            frames = torch.stack([(rollout.frames[s] if s < t else frame)[part] for s in window.steps(t)[0]])
            batch[key] = (frames if transform is None else transform(frames, frame[part]))[None]
        if cfg.variant == "memory":
            tokens, age, empty = rollout.bank.read(t, frame["tokens"])
            if transform is not None:
                n = int((~empty).sum())
                tokens = torch.cat([transform(tokens[:n], frame["tokens"]), tokens[n:]])
            batch.update(memory_tokens=tokens[None], memory_age=age[None], memory_mask=empty[None])
        if cfg.variant == "oracle":
            batch["intent"] = torch.tensor([int(frame["intent"])])
        return batch

    def _remember(self, frame: dict, rollout: "Rollout") -> None:
        rollout.frames[rollout.t] = frame
        if rollout.bank is not None:
            rollout.bank.add(frame["tokens"], rollout.t)
        rollout.t += 1
        window = self.config.variant_window()
        oldest = rollout.t - (window.max_back if window is not None else 0)
        for s in [s for s in rollout.frames if s < oldest]:  # no window reaches back further
            del rollout.frames[s]

    @torch.no_grad()
    def select_action(self, obs: dict) -> np.ndarray:
        """One env observation -> one action (d_a,). Predicts a chunk of H when the queue is
        empty (kept whole in ``last_chunk``) and executes its first r = n_action_steps actions
        before replanning."""
        return self.select_actions([obs], [self.rollout])[0]

    @torch.no_grad()
    def select_actions(self, observations: list, rollouts: list) -> list[np.ndarray]:
        """``select_action`` for several episodes at once, each with its own ``Rollout``
        (``new_rollout``): the episodes that replan now share one ``generate_chunks`` call, so
        closed-loop evaluation runs all its episodes in one forward pass per step. For one
        episode it draws the same random numbers as ``select_action``."""
        if len(observations) != len(rollouts):
            raise ValueError(f"{len(observations)} observations and {len(rollouts)} rollouts; accepted: one each")
        frames = self._observe(observations)
        planning = [i for i, r in enumerate(rollouts) if not r.queue]
        if planning:
            chunks = self.generate_chunks(self._inference_batches([frames[i] for i in planning],
                                                                  [rollouts[i] for i in planning]), 1)[:, 0].cpu().numpy()
            for i, chunk in zip(planning, chunks):
                rollouts[i].last_chunk = chunk
                rollouts[i].queue.extend(chunk[: self.config.n_action_steps])
        actions = []
        for frame, rollout in zip(frames, rollouts):
            self._remember(frame, rollout)
            actions.append(rollout.queue.popleft().astype(np.float32))
        return actions

    @torch.no_grad()
    def sample_chunks(self, obs: dict, n: int) -> np.ndarray:
        """n independent chunks (n, H, d_a) for the current buffer plus ``obs``, leaving the
        buffer, the bank and the queue unchanged; reproducible under torch.manual_seed."""
        return self.sample_chunks_batch([obs], [self.rollout], n)[0]

    @torch.no_grad()
    def sample_chunks_batch(self, observations: list, rollouts: list, n: int) -> np.ndarray:
        """``sample_chunks`` for several episodes in one call: (episodes, n, H, d_a)."""
        batch = self._inference_batches(self._observe(observations), rollouts)
        return self.generate_chunks(batch, n).cpu().numpy().astype(np.float32)

    # ------------------------------------------------------------------ checkpoints
    def save_pretrained(self, directory) -> None:
        """Write config.json, normalization.json and model.pt (a plain state dict), each atomically."""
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
            config = IntentVLAConfig.from_dict(read_json(paths[CONFIG_FILE]))
        except (ValueError, TypeError) as err:
            raise ValueError(f"{paths[CONFIG_FILE]}: not a valid config ({err})") from err
        policy = cls(config if device is None else dataclasses.replace(config, device=device))
        try:
            policy.set_normalization(read_json(paths[NORM_FILE]))
        except ValueError as err:
            raise ValueError(f"{paths[NORM_FILE]}: {err}") from err
        state = load_tensors(paths[WEIGHTS_FILE], "weights file")
        if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
            raise ValueError(f"{paths[WEIGHTS_FILE]}: not a state dict of tensors; accepted: what save_pretrained writes")
        broken = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
        if broken:
            raise ValueError(f"{paths[WEIGHTS_FILE]}: weights hold NaN or inf ({', '.join(broken[:3])}); "
                             "accepted: finite weights (a diverged training saved them: retrain)")
        try:
            policy.load_state_dict(state, strict=True)
        except RuntimeError as err:
            raise ValueError(f"{paths[WEIGHTS_FILE]}: weights do not match {paths[CONFIG_FILE]}: {err}") from err
        policy.model.apply_freeze()
        return policy

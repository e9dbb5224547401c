"""Training, closed-loop evaluation and the mode-switching analysis of IntentVLA-mini.

    python train_toy.py                      # the main job: train frame-only and IntentVLA-mini
                                             # on the default toys, evaluate, compare
    python train_toy.py --help               # every flag

What lives here, top to bottom
    * ``TrainConfig``: every setting of a run, one field each, with its help text (the
      command line is built from it).
    * The consistency metrics of the paper's appendix: ``icc_l2`` (Eq. icc_l2), ``p_switch``
      (P_switch = 1 - sum_z p_t(z) p_{t+r}(z)), ``wilson_interval``.
    * ``train_policy``: geometry pretraining of the history encoder (frozen afterwards, as the
      paper freezes VGGT), then AdamW with warm-up, a late cosine decay and gradient clipping,
      atomic checkpoints, ``--resume``, Ctrl-C safety, a progress bar.
    * ``evaluate``: closed-loop success with a Wilson interval, ICC-L2 and P_switch inside the
      ambiguity windows, measured in the executed rollouts and from the model's own samples.
    * ``main``: the results table, ``results.json`` and the figures of a run folder.

What does not live here: the model (intentvla_mini.py) and the tasks (toy_env.py).
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import random
import signal
import sys
import threading
import time
from typing import Iterable

import numpy as np
import torch
import torch.distributed as dist

import intentvla_mini as ivm
import toy_env

DEFAULT_TASKS = ("IntentVLAMini/MoveBlockOutAndBack-v0", "IntentVLAMini/MoveBlockToOtherGrid-v0")
HISTORY_ABLATIONS = ("none", "shuffle", "blank")
RESULTS_FILE = "results.json"


# ----------------------------------------------------------------------------- config
def _field(default, help_text):
    return dataclasses.field(default=default, metadata={"help": help_text})


@dataclasses.dataclass
class TrainConfig:
    """Every setting of one run; each field is a command-line flag (``--n-demos`` etc.)."""

    tasks: str = _field("default", "task ids or bare names, comma-separated; a family "
                                   "(back_and_forth, crossing_path); 'all'; or 'default' = "
                                   "MoveBlockOutAndBack + MoveBlockToOtherGrid (one per family)")
    policies: str = _field("frame,intent", "model variants to train, comma-separated: "
                                           + ", ".join(ivm.VARIANTS))
    steps: int = _field(1000, "optimiser steps per policy (one multi-task policy per variant)")
    minutes: float = _field(0.0, "wall-time budget per policy in minutes; training stops at "
                                 "whichever of --steps and --minutes comes first (0: no budget)")
    batch_size: int = _field(64, "samples per step, split evenly over the tasks")
    lr: float = _field(1e-3, "peak AdamW learning rate")
    warmup_steps: int = _field(100, "linear warm-up steps")
    decay_start: float = _field(0.7, "fraction of training after which the learning rate "
                                     "decays (cosine, to 10%%); an early decay starves the "
                                     "history pathway (see the model issue's pitfall)")
    grad_clip: float = _field(1.0, "gradient-norm clip (the paper: 1.0)")
    seed: int = _field(0, "seed of torch, numpy, the demos and the evaluation episodes")
    n_demos: int = _field(200, "expert episodes per task (10%% of them are held out)")
    demo_perturb: float = _field(0.05, "probability per demo step of executing a mistake "
                                       "instead of the expert's action (toy_env."
                                       "perturbed_action; the label stays the expert's), so "
                                       "that the policies see how to recover from a missed "
                                       "grasp (0: clean demos)")
    context_pretrain_steps: int = _field(300, "steps of the context encoder's geometry "
                                              "pretraining, run once and shared by every "
                                              "variant (0: none; see ivm.pretrain_context_encoder)")
    history_pretrain_frame_steps: int = _field(400, "steps of the history encoder's geometry "
                                                    "pretraining on single frames (frame_steps of "
                                                    "ivm.pretrain_history_encoder)")
    history_pretrain_window_steps: int = _field(300, "steps of its pretraining on windows "
                                                     "(window_steps); the notebooks' FAST mode "
                                                     "shrinks both")
    eval_every: int = _field(250, "steps between held-out loss measurements and checkpoints")
    eval_episodes: int = _field(50, "closed-loop evaluation episodes per task and policy")
    history_window: str = _field("last", "history window rule: " + ", ".join(ivm.WINDOW_RULES))
    history_k: int = _field(16, "K, frames in the history window")
    chunk_size: int = _field(8, "H, actions per predicted chunk")
    replan: int = _field(4, "r, actions executed per chunk before replanning (1 <= r <= H)")
    history_ablation: str = _field("none", "at evaluation, destroy the history: 'shuffle' "
                                           "permutes the window frames, 'blank' replaces them "
                                           "with the current frame (none: keep it)")
    model_samples: int = _field(16, "chunks drawn per decision for the model's P_switch")
    out: str = _field("runs/default", "run folder (results, checkpoints, figures)")
    resume: bool = _field(False, "continue from the checkpoints in --out")
    eval_only: bool = _field(False, "skip training; evaluate the policies saved in --out")
    threads: int = _field(0, "torch threads (0: all cores)")
    context_encoder: str = _field("toy", "current-context encoder q_psi by registry name: "
                                         + ", ".join(ivm.CONTEXT_ENCODER_REGISTRY))
    context_encoder_kwargs: str = _field("{}", "keyword arguments of the context encoder, as a "
                                               "JSON object, e.g. '{\"model_name_or_path\": "
                                               "\"Qwen/Qwen3-VL-4B-Instruct\"}'")
    freeze_context_encoder: bool = _field(False, "freeze q_psi (the paper trains it jointly)")
    history_encoder: str = _field("vggt_mini", "history encoder g_phi by registry name: "
                                               + ", ".join(ivm.HISTORY_ENCODER_REGISTRY))
    history_encoder_kwargs: str = _field("{}", "keyword arguments of the history encoder, as a "
                                               "JSON object")
    history_dim: int = _field(64, "d_h, width of the history tokens: the plugged history "
                                  "encoder's (384 for timm's ViT-S/14, 2048 for VGGT-1B)")
    device: str = _field("cpu", "torch device of the policies: cpu, cuda, cuda:N")
    autocast_dtype: str = _field("none", "mixed precision of the forward passes: "
                                         + ", ".join(ivm.AUTOCAST_DTYPES))
    figures: bool = _field(True, "write figures (success bars, loss curves, rollout strips)")

    def task_ids(self) -> list[str]:
        names = [s.strip() for s in self.tasks.split(",") if s.strip()]
        if names == ["default"]:
            return list(DEFAULT_TASKS)
        if names == ["all"]:
            return list(toy_env.TASKS)
        out: list[str] = []
        for name in names:
            if name in toy_env.FAMILIES:
                out += [k for k, s in toy_env.TASKS.items() if s.family == name]
            else:
                out.append(toy_env.resolve_task(name))
        return list(dict.fromkeys(out))

    def variants(self) -> list[str]:
        names = [s.strip() for s in self.policies.split(",") if s.strip()]
        for name in names:
            if name not in ivm.VARIANTS:
                raise ValueError(f"policy {name!r}; accepted: {', '.join(ivm.VARIANTS)}")
        if not names:
            raise ValueError("--policies is empty; accepted: " + ", ".join(ivm.VARIANTS))
        return names

    def encoder_kwargs(self, name: str) -> dict:
        """--context-encoder-kwargs / --history-encoder-kwargs parsed (a JSON object)."""
        try:
            value = json.loads(getattr(self, name))
        except json.JSONDecodeError as err:
            raise ValueError(f"{name}={getattr(self, name)!r}: not JSON ({err}); accepted: a JSON object") from None
        if not isinstance(value, dict):
            raise ValueError(f"{name}={getattr(self, name)!r}; accepted: a JSON object")
        return value

    def validate(self) -> None:
        self.task_ids()
        self.variants()
        if self.history_ablation not in HISTORY_ABLATIONS:
            raise ValueError(f"history_ablation={self.history_ablation!r}; accepted: "
                             f"{', '.join(HISTORY_ABLATIONS)}")
        for name in ("steps", "batch_size", "n_demos", "eval_every", "model_samples",
                     "history_k", "chunk_size", "replan"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}; accepted: an integer >= 1")
        if self.replan >= self.chunk_size:
            raise ValueError(f"replan={self.replan}; accepted: 1 <= replan < chunk_size = "
                             f"{self.chunk_size} (ICC-L2 and P_switch need overlapping chunks)")
        if self.minutes < 0 or self.lr <= 0 or not 0.0 <= self.decay_start <= 1.0:
            raise ValueError(f"minutes={self.minutes}, lr={self.lr}, decay_start="
                             f"{self.decay_start}; accepted: minutes >= 0, lr > 0, "
                             "0 <= decay_start <= 1")
        if not 0.0 <= self.demo_perturb < 1.0:
            raise ValueError(f"demo_perturb={self.demo_perturb}; accepted: 0 <= p < 1")
        if self.context_pretrain_steps < 0:
            raise ValueError(f"context_pretrain_steps={self.context_pretrain_steps}; "
                             "accepted: an integer >= 0")
        if min(self.history_pretrain_frame_steps, self.history_pretrain_window_steps) < 0:
            raise ValueError(f"history_pretrain_frame_steps={self.history_pretrain_frame_steps}, "
                             f"history_pretrain_window_steps={self.history_pretrain_window_steps}; "
                             "accepted: integers >= 0")
        for variant in self.variants():  # the model settings (encoder names, kwargs, device)
            model_config(variant, self)
        if self.eval_episodes < 0 or self.n_demos < 10:
            raise ValueError(f"eval_episodes={self.eval_episodes}, n_demos={self.n_demos}; "
                             "accepted: eval_episodes >= 0, n_demos >= 10")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description="Train frame-only and IntentVLA-mini policies on the aliased toy tasks, "
                    "evaluate them in closed loop and compare success, ICC-L2 and P_switch.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        if f.type in (bool, "bool"):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default,
                                help=f.metadata["help"])
        else:
            kind = {"int": int, "float": float, "str": str}[f.type if isinstance(f.type, str)
                                                           else f.type.__name__]
            parser.add_argument(flag, type=kind, default=f.default, help=f.metadata["help"])
    return parser


# ----------------------------------------------------------------------------- metrics
def icc_l2(chunk_t: np.ndarray, chunk_next: np.ndarray, r: int) -> float:
    """Inter-chunk consistency error of two chunks planned r steps apart (paper Eq. icc_l2):

        ICC_t = 1 / (H - r) * sum_{j=r}^{H-1} || a_{t+j}^{(t)} - a_{t+j}^{(t+r)} ||_2^2

    ``chunk_t[j]`` is the action for time t + j planned at t, and ``chunk_next[j - r]`` the
    action for the same time planned at t + r. Lower is more consistent."""
    chunk_t = np.asarray(chunk_t, dtype=np.float64)
    chunk_next = np.asarray(chunk_next, dtype=np.float64)
    if chunk_t.shape != chunk_next.shape or chunk_t.ndim != 2:
        raise ValueError(f"chunks have shapes {chunk_t.shape} and {chunk_next.shape}; "
                         "accepted: two arrays of the same shape (H, d_a)")
    h = chunk_t.shape[0]
    if not 1 <= r < h:
        raise ValueError(f"r={r}; accepted: 1 <= r < H = {h}")
    diff = chunk_t[r:] - chunk_next[: h - r]
    return float((diff ** 2).sum(axis=1).mean())


def p_switch(p_t: Iterable[float], p_next: Iterable[float]) -> float:
    """Probability that two independently sampled chunks head for different intents
    (appendix, mode switching):  P_switch(t, r) = 1 - sum_z p_t(z) p_{t+r}(z)."""
    p_t = np.asarray(p_t, dtype=np.float64)
    p_next = np.asarray(p_next, dtype=np.float64)
    return float(1.0 - (p_t * p_next).sum())


def p_switch_theory(m: int) -> float:
    """P_switch when p_t = p_{t+r} is uniform over M plausible intents: 1 - 1/M."""
    return 1.0 - 1.0 / m


def intent_distribution(chunk_intents: Iterable[int], num_intents: int) -> np.ndarray:
    """Empirical p(z) over ``num_intents`` ids from the intents of sampled chunks.

    Chunks that head nowhere (``chunk_intent`` -1) are left out; all NaN if none is left."""
    ids = np.asarray(list(chunk_intents), dtype=np.int64)
    ids = ids[ids >= 0]
    if ids.size == 0:
        return np.full(num_intents, np.nan)
    return np.bincount(ids, minlength=num_intents)[:num_intents] / ids.size


def switch_rate(pairs: Iterable[tuple[int, int]]) -> float:
    """Fraction of consecutive decisions (intent at t, intent at t + r) whose chunks head for
    different intents; pairs with an undecided chunk (-1) are skipped. NaN if none is left."""
    kept = [(a, b) for a, b in pairs if a >= 0 and b >= 0]
    if not kept:
        return float("nan")
    return float(np.mean([a != b for a, b in kept]))


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for z = 1.96)."""
    if n <= 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


# ----------------------------------------------------------------------------- small utilities
def distributed() -> tuple[int, int]:
    """(rank, world size). Under ``torchrun --nproc-per-node N train_toy.py ...`` this joins
    the process group (gloo: CPU processes; the backend PyTorch picks for cuda otherwise) once;
    a plain run is (0, 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1
    if not dist.is_initialized():
        cuda = torch.cuda.is_available()
        if cuda:  # one GPU per process: cuda means this rank's own
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group(None if cuda else "gloo")
    return dist.get_rank(), world


def code_version() -> str:
    """Short hash of the task and model code (toy_env.py, intentvla_mini.py), stored in every
    results record: which code made a number, and whether a stored run is still this code's."""
    digest = hashlib.sha256()
    for module in (toy_env, ivm):
        with open(module.__file__, "rb") as f:
            digest.update(f.read())
    return digest.hexdigest()[:16]


def seed_everything(seed: int) -> None:
    """One seeding block for python, numpy and torch (envs are seeded per episode)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def atomic_torch_save(obj, path: str) -> None:
    """torch.save to a temporary file in the same folder, then rename: a crash or Ctrl-C
    never leaves a half-written checkpoint."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    ivm.atomic_write(path, lambda f: torch.save(obj, f))


def load_checkpoint(path: str) -> dict:
    """Read a training checkpoint without unpickling code (weights_only=True)."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, foreign pickle: all mean "not our checkpoint"
        raise ValueError(f"{path}: not a readable checkpoint ({type(err).__name__}: {err})") \
            from err
    if not isinstance(ckpt, dict) or not {"model", "optim", "step"} <= set(ckpt):
        raise ValueError(f"{path}: not a train_toy checkpoint (keys model, optim, step)")
    return ckpt


def _nan_to_null(obj):
    """NaN (a metric with no samples, e.g. no in-window decision) becomes JSON null: strict
    JSON has no NaN."""
    if isinstance(obj, float) and math.isnan(obj):
        return None
    if isinstance(obj, dict):
        return {k: _nan_to_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_nan_to_null(v) for v in obj]
    return obj


def write_json(path: str, obj) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    text = json.dumps(_nan_to_null(obj), indent=2, allow_nan=False)
    ivm.atomic_write(path, lambda f: f.write(text.encode()))


class ProgressBar:
    """A one-line progress bar on stderr (a line per 10% when stderr is not a terminal)."""

    def __init__(self, total: int, label: str):
        self.total, self.label, self.t0 = total, label, time.time()
        self.tty = sys.stderr.isatty()
        self.last_decile = -1

    def update(self, done: int, **fields) -> None:
        elapsed = time.time() - self.t0
        rate = done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        filled = int(20 * done / self.total)
        text = " ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}"
                        for k, v in fields.items())
        line = (f"{self.label} [{'#' * filled}{'.' * (20 - filled)}] {done}/{self.total} "
                f"{text} {rate:.1f} it/s, {elapsed:.0f}s elapsed, ~{eta:.0f}s left")
        decile = 10 * done // self.total
        if self.tty:
            sys.stderr.write("\r" + line[:160].ljust(160))
            if done >= self.total:
                sys.stderr.write("\n")
        elif decile != self.last_decile:
            sys.stderr.write(line + "\n")
        self.last_decile = decile
        sys.stderr.flush()


# ----------------------------------------------------------------------------- data
def load_demos(task_ids: list[str], cfg: TrainConfig, image_size: int) -> dict[str, toy_env.Demos]:
    """Expert demos per task, cached under demos_cache/ (re-made when toy_env.py changes)."""
    out = {}
    for task_id in task_ids:
        name = toy_env.TASKS[task_id].name
        path = os.path.join("demos_cache", f"{name}-n{cfg.n_demos}-s{cfg.seed}-{image_size}px"
                                           f"-p{cfg.demo_perturb}.npz")
        out[task_id] = toy_env.collect_demos(task_id, cfg.n_demos, cfg.seed, image_size,
                                             path=path, perturb=cfg.demo_perturb)
    return out


def concat_demos(demos: dict[str, toy_env.Demos]) -> dict[str, np.ndarray]:
    """All tasks' frames in one table (episode ids made unique) for statistics and the
    history encoder's geometry pretraining."""
    parts, offset = [], 0
    for d in demos.values():
        parts.append(dict(images=d.images, geometry=d.geometry, proprio=d.proprio,
                          actions=d.actions, step=d.step, episode=d.episode + offset))
        offset += d.n_episodes
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def model_config(variant: str, cfg: TrainConfig) -> ivm.IntentVLAConfig:
    """The model's config for one variant of this run."""
    return ivm.IntentVLAConfig(
        variant=variant, chunk_size=cfg.chunk_size, n_action_steps=cfg.replan,
        history_k=cfg.history_k, history_window=cfg.history_window,
        history_span=max(16, cfg.history_k),
        instructions=tuple(s.instruction for s in toy_env.TASKS.values()),
        num_intents=max(s.num_intents for s in toy_env.TASKS.values()),
        context_encoder=cfg.context_encoder, history_encoder=cfg.history_encoder, history_dim=cfg.history_dim,
        context_encoder_kwargs=cfg.encoder_kwargs("context_encoder_kwargs"),
        history_encoder_kwargs=cfg.encoder_kwargs("history_encoder_kwargs"),
        freeze_context_encoder=cfg.freeze_context_encoder, device=cfg.device,
        autocast_dtype=cfg.autocast_dtype)


_PRETRAINED_CONTEXT: dict[str, tuple[dict, float]] = {}


def pretrained_context_encoder(cfg: TrainConfig, table: dict) -> tuple[dict, float]:
    """q_psi's weights after geometry pretraining and its seconds, computed once per process
    and run settings and then shared, so frame-only and IntentVLA-mini start from the same
    perception. Runs on a forked RNG: it does not shift the training's random streams."""
    geometry = np.asarray(table["geometry"], np.float64)
    key = json.dumps([training_fields(cfg), geometry.shape, float(geometry.sum())], sort_keys=True)
    if key not in _PRETRAINED_CONTEXT:
        with torch.random.fork_rng():
            torch.manual_seed(cfg.seed)
            donor = ivm.IntentVLAPolicy(model_config("frame", cfg))
            out = ivm.pretrain_context_encoder(donor, table["images"], table["geometry"],
                                               steps=cfg.context_pretrain_steps, seed=cfg.seed)
        _PRETRAINED_CONTEXT[key] = (donor.context_encoder.state_dict(), out["seconds"])
        print(f"context encoder pretrained on geometry in {out['seconds']:.1f}s "
              f"({cfg.context_pretrain_steps} steps, loss {out['loss'][0]:.3f} -> "
              f"{np.mean(out['loss'][-20:]):.3f}); every variant starts from it")
    return _PRETRAINED_CONTEXT[key]


class MultiTaskBatches:
    """Balanced batches over the tasks: every batch holds batch_size / n_tasks rows of each
    task's training episodes (the last 10% of each task's episodes are held out)."""

    def __init__(self, policy: ivm.IntentVLAPolicy, demos: dict[str, toy_env.Demos],
                 batch_size: int):
        self.data, self.train_rows, self.held_rows = [], [], []
        for d in demos.values():
            data = ivm.DemoData(policy, d)
            n_held = max(1, d.n_episodes // 10)
            held = data.rows(np.arange(d.n_episodes - n_held, d.n_episodes))
            self.data.append(data)
            self.train_rows.append(data.rows(np.arange(d.n_episodes - n_held)))
            self.held_rows.append(held[:: max(1, len(held) // 256)])
        self.per_task = max(1, batch_size // len(self.data))

    def sample(self, gen: torch.Generator) -> dict:
        parts = []
        for data, rows in zip(self.data, self.train_rows):
            pick = rows[torch.randint(len(rows), (self.per_task,), generator=gen)]
            parts.append(data.batch(pick))
        return _cat_batches(parts)

    def held_out(self) -> dict:
        return _cat_batches([d.batch(r) for d, r in zip(self.data, self.held_rows)])


def _cat_batches(parts: list[dict]) -> dict:
    return {key: torch.cat([p[key] for p in parts]) for key in parts[0]}


# ----------------------------------------------------------------------------- training
def training_fields(cfg: TrainConfig) -> dict:
    """The settings a checkpoint depends on (a resume must use the same ones)."""
    skip = {"resume", "eval_only", "out", "threads", "figures", "eval_episodes",
            "history_ablation", "model_samples", "device"}
    return {k: v for k, v in dataclasses.asdict(cfg).items() if k not in skip}


def lr_factor(progress: float, step: int, cfg: TrainConfig) -> float:
    """Warm-up, constant, then a cosine decay to 10% over the last (1 - decay_start)."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    if progress <= cfg.decay_start:
        return 1.0
    x = min(1.0, (progress - cfg.decay_start) / max(1e-9, 1.0 - cfg.decay_start))
    return 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * x))


@torch.no_grad()
def held_out_loss(policy: ivm.IntentVLAPolicy, batch: dict, seed: int = 1234) -> float:
    """Flow loss on the held-out rows with fixed noise and flow times (comparable over time)."""
    policy.eval()
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        loss = float(policy.compute_loss(batch))
    policy.train()
    return loss


def train_policy(variant: str, cfg: TrainConfig, demos: dict[str, toy_env.Demos],
                 interrupt_at: int | None = None) -> tuple[ivm.IntentVLAPolicy, dict]:
    """Train one multi-task policy of ``variant`` on ``demos``; returns it and its log.

    Checkpoints (``<out>/<variant>/checkpoint.pt``: weights, optimiser, step, RNG states, log)
    are written atomically every ``eval_every`` steps, at the end, and on Ctrl-C; with
    ``cfg.resume`` training continues from one and ends where an uninterrupted run ends.
    ``interrupt_at`` simulates a Ctrl-C at that step (for the resume test)."""
    run_dir = os.path.join(cfg.out, variant)
    ckpt_path = os.path.join(run_dir, "checkpoint.pt")
    rank, world = distributed()
    seed_everything(cfg.seed)
    table = concat_demos(demos)
    policy = ivm.IntentVLAPolicy(model_config(variant, cfg))
    policy.set_normalization(ivm.IntentVLAPolicy.compute_normalization(table))
    opt = ivm.make_optimizer(policy.parameters(), cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    log = {"step": [], "loss": [], "held_out_loss": [], "gate": [], "lr": [],
           "pretrain_seconds": 0.0, "context_pretrain_seconds": 0.0, "train_seconds": 0.0}
    step = 0
    ckpt = load_checkpoint(ckpt_path) if cfg.resume and os.path.exists(ckpt_path) else None
    if ckpt is not None:
        saved = json.loads(ckpt.get("train_config", "{}"))
        changed = {k: (saved.get(k), v) for k, v in training_fields(cfg).items()
                   if saved.get(k) != v}
        if changed:
            raise ValueError(f"{ckpt_path}: --resume with other training settings "
                             f"(saved, now): {changed}; accepted: the settings it was made with")
        policy.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optim"])
        gen.set_state(ckpt["generator"])
        torch.set_rng_state(ckpt["torch_rng"])
        log, step = ckpt["log"], int(ckpt["step"])
        print(f"[{variant}] resumed from {ckpt_path} at step {step}")
    else:
        if cfg.context_pretrain_steps and isinstance(policy.context_encoder, ivm.CurrentContextEncoder):
            weights, log["context_pretrain_seconds"] = pretrained_context_encoder(cfg, table)
            own = policy.context_encoder.state_dict()  # raw variants: more frame slots
            policy.context_encoder.load_state_dict(
                {k: v for k, v in weights.items() if own[k].shape == v.shape}, strict=False)
        if isinstance(policy.history_encoder, ivm.HistoryEncoder):  # vggt comes pretrained
            t0 = time.time()
            ivm.pretrain_history_encoder(policy, table["images"], table["geometry"],
                                         table["episode"], table["step"], seed=cfg.seed,
                                         frame_steps=cfg.history_pretrain_frame_steps,
                                         window_steps=cfg.history_pretrain_window_steps)
            log["pretrain_seconds"] = time.time() - t0
            print(f"[{variant}] history encoder pretrained on geometry in "
                  f"{log['pretrain_seconds']:.1f}s (no intent labels), then frozen")
    batches = MultiTaskBatches(policy, demos, cfg.batch_size)
    held = batches.held_out()
    counts = policy.parameter_counts()
    print(f"[{variant}] {counts['trainable']:,} trainable / {counts['total']:,} parameters; "
          f"{sum(len(r) for r in batches.train_rows):,} training samples of {len(demos)} tasks")

    # Data-parallel under torchrun: every rank builds the same policy (same seed, same
    # pretraining), draws the same global batch and trains on its strided share; DDP averages
    # the gradients, so a step is one step on the global batch. Rank 0 alone writes and logs.
    model = policy
    if world > 1:
        if (batches.per_task * len(demos)) % world:
            raise ValueError(f"batch_size={cfg.batch_size}: {batches.per_task * len(demos)} rows "
                             f"per step; accepted: a multiple of the {world} processes")
        if policy.config.flow_repeats != 1:
            raise ValueError(f"flow_repeats={policy.config.flow_repeats}; accepted: 1 under torchrun")
        model = torch.nn.parallel.DistributedDataParallel(policy)

    def save():
        if rank:
            return
        state = {"model": policy.state_dict(), "optim": opt.state_dict(), "step": step,
                 "generator": gen.get_state(), "torch_rng": torch.get_rng_state(), "log": log,
                 "train_config": json.dumps(training_fields(cfg))}
        atomic_torch_save(state, ckpt_path)

    bar = ProgressBar(cfg.steps, f"[{variant}]") if rank == 0 else None
    t_start = time.time() - log["train_seconds"]
    budget = cfg.minutes * 60.0
    policy.train()
    # Ctrl-C only raises a flag, read at the top of the next step, so a checkpoint never holds
    # weights one update ahead of its step counter; a second Ctrl-C interrupts at once.
    stop: list[bool] = []

    def on_sigint(*_):
        if stop:
            stop.append(False)  # forced: the state may be mid-update, so nothing is saved
            raise KeyboardInterrupt
        stop.append(True)

    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, on_sigint) if in_main else None
    try:
        while step < cfg.steps:
            elapsed, halt = time.time() - t_start, bool(stop)
            if world > 1:  # one decision for all ranks: the slowest clock, anyone's Ctrl-C
                shared = torch.tensor([elapsed, float(halt)], dtype=torch.float64)
                dist.all_reduce(shared, op=dist.ReduceOp.MAX)
                elapsed, halt = shared[0].item(), bool(shared[1].item())
            if budget and elapsed >= budget:
                print(f"\n[{variant}] time budget of {cfg.minutes} min reached at step {step}")
                break
            if halt or (interrupt_at is not None and step == interrupt_at):
                raise KeyboardInterrupt
            progress = max(step / cfg.steps, elapsed / budget if budget else 0.0)
            for group in opt.param_groups:
                group["lr"] = cfg.lr * lr_factor(progress, step, cfg)
            batch = batches.sample(gen)
            if world > 1:  # one global batch and one draw of flow noise, a strided share each
                batch.update(policy.draw_flow(len(batch["actions"])))
                batch = {k: v[rank::world] for k, v in batch.items()}
            loss = model(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if world > 1:  # log the global batch's loss, not this rank's share
                loss = loss.detach().clone()
                dist.all_reduce(loss)
                loss /= world
            torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            log["train_seconds"] = time.time() - t_start
            if step % cfg.eval_every == 0 or step == cfg.steps:
                log["step"].append(step)
                log["loss"].append(loss.item())
                log["held_out_loss"].append(held_out_loss(policy, held) if rank == 0 else float("nan"))
                log["lr"].append(opt.param_groups[0]["lr"])
                if variant == "intent":
                    log["gate"].append(torch.sigmoid(policy.fusion.alpha).item())
                save()
            if bar is not None and (step % 10 == 0 or step == cfg.steps):
                shown = {"loss": loss.item()}
                if log["held_out_loss"]:
                    shown["held-out"] = log["held_out_loss"][-1]
                bar.update(step, **shown)
    except KeyboardInterrupt:
        if False in stop:
            print(f"\n[{variant}] interrupted twice: the last checkpoint is the one written at a "
                  f"multiple of --eval-every")
            raise
        save()
        print(f"\n[{variant}] interrupted at step {step}; checkpoint saved to {ckpt_path} "
              "(continue with --resume)")
        raise
    finally:
        if in_main:
            signal.signal(signal.SIGINT, previous if previous is not None else signal.SIG_DFL)
    save()
    if world > 1:  # the ranks must hold the same weights, or the gradients were not shared
        sums = torch.stack([p.detach().double().sum() for p in policy.parameters()])
        spread = torch.stack([sums, -sums])
        dist.all_reduce(spread, op=dist.ReduceOp.MAX)  # max and -min of every checksum
        if not torch.equal(spread[0], -spread[1]):
            raise RuntimeError(f"[{variant}] the {world} processes ended with different weights")
    if rank == 0:
        policy.save_pretrained(run_dir)
        write_json(os.path.join(run_dir, "train_log.json"), log)
    return policy, log


# ----------------------------------------------------------------------------- evaluation
def _policy_obs(obs: dict, info: dict, instruction: str) -> dict:
    """The env observation plus what the policy API reads besides it: the task's instruction
    and (for the oracle variant only) the true intent."""
    return {**obs, "instruction": instruction, "intent": info["intent"]}


@torch.no_grad()
def run_episode(policy: ivm.IntentVLAPolicy, task_id: str, seed: int, model_samples: int = 0,
                frames: bool = False) -> dict:
    """One closed-loop episode. At every decision (a new chunk) it records the chunk and,
    inside ambiguity windows, the pieces of ICC-L2 and of both P_switch estimates:

    * rollout: at decision t + r, is the rest of the chunk planned at t heading for another
      intent than the new chunk? (both judged by ``chunk_intent`` from the state at t + r, so
      a planned, committed change of leg is not a switch);
    * model: ``model_samples`` chunks drawn at t (their rest judged at t + r) and at t + r
      give p_t(z) and p_{t+r}(z), and P_switch = 1 - sum_z p_t(z) p_{t+r}(z)."""
    env = toy_env.make_env(task_id, render_mode="rgb_array" if frames else None, render_size=96)
    spec = toy_env.TASKS[toy_env.resolve_task(task_id)]
    obs, info = env.reset(seed=seed)
    u = env.unwrapped
    policy.reset()
    r = policy.config.n_action_steps
    prev = None  # (chunk, samples) of the previous decision, if it was in a window
    icc, switches, p_model, theory, pictures = [], [], [], [], []
    t = 0
    while True:
        pobs = _policy_obs(obs, info, spec.instruction)
        decision = policy.queue_empty()
        samples = None
        if decision and info["ambiguous"] and model_samples:
            # On a forked RNG, so that measuring does not change the episode being measured.
            with torch.random.fork_rng():
                torch.manual_seed(seed * 1000 + t)
                samples = policy.sample_chunks(pobs, model_samples)
        action = policy.select_action(pobs)
        if frames:
            pictures.append((env.render(), bool(info["ambiguous"]), t))
        if decision:
            chunk = policy.last_chunk
            if info["ambiguous"] and prev is not None and prev[2] == t - r:
                old_chunk, old_samples, _ = prev
                icc.append(icc_l2(old_chunk, chunk, r))
                switches.append((u.chunk_intent(old_chunk[r:]), u.chunk_intent(chunk)))
                m = info["num_intents"]
                theory.append(p_switch_theory(m))
                if samples is not None and old_samples is not None:
                    n_z = spec.num_intents
                    p_old = intent_distribution([u.chunk_intent(c[r:]) for c in old_samples], n_z)
                    p_new = intent_distribution([u.chunk_intent(c) for c in samples], n_z)
                    if not (np.isnan(p_old).any() or np.isnan(p_new).any()):
                        p_model.append(p_switch(p_old, p_new))
            prev = (chunk, samples, t) if info["ambiguous"] else None
        obs, _, terminated, truncated, info = env.step(action)
        t += 1
        if terminated or truncated:
            break
    env.close()
    return {"success": bool(info["is_success"]), "steps": t, "icc": icc, "switches": switches,
            "p_model": p_model, "theory": theory, "frames": pictures}


def evaluate(policy: ivm.IntentVLAPolicy, task_id: str, cfg: TrainConfig) -> dict:
    """Closed-loop evaluation on ``eval_episodes`` held-out seeds (disjoint from the demos')."""
    policy.eval()
    policy.history_ablation = cfg.history_ablation
    t0 = time.time()
    seeds = toy_env.episode_seeds(cfg.seed, cfg.eval_episodes, split="eval")
    eps = []
    bar = ProgressBar(max(1, len(seeds)), f"  eval {toy_env.TASKS[task_id].name}")
    for i, s in enumerate(seeds):
        torch.manual_seed(s)
        eps.append(run_episode(policy, task_id, s, cfg.model_samples))
        bar.update(i + 1, success=float(np.mean([e["success"] for e in eps])))
    policy.history_ablation = "none"
    wins = sum(e["success"] for e in eps)
    icc = np.array([x for e in eps for x in e["icc"]])
    pm = [x for e in eps for x in e["p_model"]]
    th = [x for e in eps for x in e["theory"]]

    def stat(values, fn):
        return float(fn(values)) if len(values) else float("nan")

    return {
        "task": task_id, "n_episodes": len(eps),
        "success_rate": wins / max(1, len(eps)), "success_ci": list(wilson_interval(wins, len(eps))),
        "icc_l2_mean": stat(icc, np.mean), "icc_l2_p90": stat(icc, lambda v: np.percentile(v, 90)),
        "icc_l2_std": stat(icc, np.std), "n_icc_pairs": int(len(icc)),
        "p_switch_rollout": switch_rate([p for e in eps for p in e["switches"]]),
        "p_switch_model": stat(pm, np.mean), "p_switch_theory": stat(th, np.mean),
        "mean_steps": float(np.mean([e["steps"] for e in eps])) if eps else float("nan"),
        "eval_seconds": time.time() - t0,
    }


# ----------------------------------------------------------------------------- figures
def plot_results(records: list[dict], logs: dict[str, dict], out: str,
                 suffix: str = "") -> list[str]:
    """Success bars with 95% intervals, and held-out loss curves. Returns the files written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    tasks = list(dict.fromkeys(r["task"] for r in records))
    policies = list(dict.fromkeys(r["policy"] for r in records))
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * len(tasks), 3))
    width = 0.8 / len(policies)
    for j, pol in enumerate(policies):
        rows = [next(r for r in records if r["task"] == t and r["policy"] == pol) for t in tasks]
        x = np.arange(len(tasks)) + (j - (len(policies) - 1) / 2) * width
        y = [r["success_rate"] for r in rows]
        err = [[r["success_rate"] - r["success_ci"][0] for r in rows],
               [r["success_ci"][1] - r["success_rate"] for r in rows]]
        ax.bar(x, y, width, yerr=err, capsize=3, label=pol)
    ax.set_xticks(np.arange(len(tasks)), [toy_env.TASKS[t].name for t in tasks], fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("closed-loop success")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = os.path.join(out, f"success{suffix}.png")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(path)
    if logs:
        fig, ax = plt.subplots(figsize=(4.5, 3))
        for pol, log in logs.items():
            if log["step"]:
                ax.plot(log["step"], log["held_out_loss"], marker="o", ms=3, label=pol)
        ax.set_xlabel("training step")
        ax.set_ylabel("held-out flow loss")
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = os.path.join(out, "held_out_loss.png")
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written


def plot_rollouts(policies: dict[str, ivm.IntentVLAPolicy], task_id: str, seed: int, out: str,
                  model_samples: int = 0, history_ablation: str = "none", suffix: str = "",
                  every: int = 4, max_frames: int = 14) -> str:
    """One episode of each policy from the same seed (the episode ``evaluate`` counts for
    that seed), side by side; frames inside an ambiguity window have red borders."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    for name, policy in policies.items():
        policy.history_ablation = history_ablation
        torch.manual_seed(seed)
        ep = run_episode(policy, task_id, seed, model_samples, frames=True)
        policy.history_ablation = "none"
        rows.append((name, ep))
    ncols = min(max_frames, max(len(range(0, len(ep["frames"]), every)) for _, ep in rows))
    fig, axes = plt.subplots(len(rows), ncols, figsize=(1.1 * ncols, 1.35 * len(rows)),
                             squeeze=False)
    for i, (name, ep) in enumerate(rows):
        picks = list(range(0, len(ep["frames"]), every))[:ncols]
        for j in range(ncols):
            ax = axes[i][j]
            ax.set_xticks([])
            ax.set_yticks([])
            if j >= len(picks):
                ax.axis("off")
                continue
            img, amb, t = ep["frames"][picks[j]]
            toy_env.draw_strip_cell(ax, img, amb, f"t={t}")
        axes[i][0].set_ylabel(f"{name}\n{'success' if ep['success'] else 'failure'}", fontsize=7)
    fig.suptitle(f"{toy_env.TASKS[task_id].name}, seed {seed}: every {every}th step "
                 "(red: ambiguity window)", fontsize=7)
    fig.tight_layout()
    path = os.path.join(out, f"rollouts_{toy_env.TASKS[task_id].name}{suffix}.png")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- main
def format_table(records: list[dict]) -> str:
    head = (f"{'task':<26}{'policy':<9}{'success':>8}{'95% CI':>14}{'ICC mean':>10}{'ICC p90':>9}"
            f"{'Psw roll':>9}{'Psw model':>10}{'1-1/M':>7}")
    lines = [head, "-" * len(head)]
    for r in records:
        ci = f"[{r['success_ci'][0]:.2f},{r['success_ci'][1]:.2f}]"
        lines.append(f"{toy_env.TASKS[r['task']].name:<26}{r['policy']:<9}"
                     f"{r['success_rate']:>8.2f}{ci:>14}{r['icc_l2_mean']:>10.3f}"
                     f"{r['icc_l2_p90']:>9.3f}{r['p_switch_rollout']:>9.2f}"
                     f"{r['p_switch_model']:>10.2f}{r['p_switch_theory']:>7.2f}")
    return "\n".join(lines)


def run(cfg: TrainConfig) -> list[dict]:
    """The whole job for one config: demos, training, evaluation, results and figures."""
    cfg.validate()
    t_job = time.time()
    rank, world = distributed()
    if world > 1 and cfg.eval_only:
        raise ValueError("--eval-only under torchrun; accepted: evaluate in one process")
    torch.set_num_threads(cfg.threads or max(1, (os.cpu_count() or 1) // world))
    seed_everything(cfg.seed)
    os.makedirs(cfg.out, exist_ok=True)
    task_ids = cfg.task_ids()
    if rank:  # rank 0 writes the demo cache first, then the others read it
        dist.barrier()
    demos = load_demos(task_ids, cfg, ivm.IntentVLAConfig().image_size)
    if world > 1 and rank == 0:
        dist.barrier()
    print(f"demos: {', '.join(f'{toy_env.TASKS[k].name} {len(d):,} frames' for k, d in demos.items())}")
    policies, logs = {}, {}
    for variant in cfg.variants():
        if cfg.eval_only:
            policies[variant] = ivm.IntentVLAPolicy.from_pretrained(os.path.join(cfg.out, variant))
            log_path = os.path.join(cfg.out, variant, "train_log.json")
            logs[variant] = {"step": [], "train_seconds": float("nan")}
            if os.path.exists(log_path):
                with open(log_path) as f:
                    logs[variant] = json.load(f)
        else:
            policies[variant], logs[variant] = train_policy(variant, cfg, demos)
    if rank:
        return []  # data-parallel training done; rank 0 evaluates
    records = []
    for variant, policy in policies.items():
        print(f"[{variant}] closed-loop evaluation ({cfg.eval_episodes} episodes per task, "
              f"history ablation: {cfg.history_ablation})")
        for task_id in task_ids:
            rec = {"policy": variant, **evaluate(policy, task_id, cfg),
                   "train_seconds": logs[variant].get("train_seconds", float("nan")),
                   "seed": cfg.seed, "history_ablation": cfg.history_ablation,
                   "code_version": code_version(),
                   "config": {"train": dataclasses.asdict(cfg),
                              "model": policy.config.to_dict()}}
            records.append(rec)
    suffix = "" if cfg.history_ablation == "none" else f"_{cfg.history_ablation}"
    write_json(os.path.join(cfg.out, RESULTS_FILE.replace(".json", f"{suffix}.json")), records)
    print(format_table(records))
    if cfg.figures:
        files = plot_results(records, logs if not cfg.eval_only else {}, cfg.out, suffix)
        for task_id in task_ids:
            files.append(plot_rollouts(policies, task_id,
                                       toy_env.episode_seeds(cfg.seed, 1, "eval")[0], cfg.out,
                                       cfg.model_samples, cfg.history_ablation, suffix))
        print("figures: " + ", ".join(files))
    print(f"wall time of the whole job: {time.time() - t_job:.0f}s; results in {cfg.out}")
    return records


# ============================================================================ analysis helpers for the notebooks
# Used by notebooks/ (and tests/test_notebooks.py); nothing above depends on them. Each one is
# a step of a lesson: a cell of a notebook calls one of them and shows what it returns.
FAST_ENV_VAR = "INTENTVLA_FAST"
FAST_BUDGETS = dict(steps=30, n_demos=20, eval_every=10, eval_episodes=2, model_samples=4,
                    context_pretrain_steps=20, history_pretrain_frame_steps=20,
                    history_pretrain_window_steps=10, threads=1)
"""What FAST mode changes in a TrainConfig: a few optimiser steps on 20 demos per task, two
evaluation episodes, one torch thread. The numbers it gives only show that the code runs."""
OPPOSITE_GRID_TASK = "IntentVLAMini/MoveBlockToOppositeGrid-v0"


def fast_mode() -> bool:
    """True when the environment variable INTENTVLA_FAST is 1 (or true / yes): the notebooks
    then shrink every budget (``FAST_BUDGETS``, ``analysis_budget``) so that all three run in a
    few minutes; CI executes them so (tests/test_notebooks.py)."""
    return os.environ.get(FAST_ENV_VAR, "").strip().lower() in ("1", "true", "yes")


def notebook_setup(seed: int = 0) -> bool:
    """The first cell of every notebook: in FAST mode one torch thread (CI's machine is
    shared); python, numpy and torch seeded. Returns ``fast_mode()``."""
    fast = fast_mode()
    if fast:
        torch.set_num_threads(1)
    seed_everything(seed)
    return fast


def _job(fast: bool | None, out: str, **settings) -> TrainConfig:
    fast = fast_mode() if fast is None else fast
    if fast:
        return TrainConfig(**{**settings, **FAST_BUDGETS, "out": "runs/fast_" + out.split("/")[-1]})
    return TrainConfig(out=out, **settings)


def default_job(fast: bool | None = None) -> TrainConfig:
    """The main job: exactly ``TrainConfig()`` (what ``python train_toy.py`` runs, the README's
    results table: seed 0, MoveBlockOutAndBack + MoveBlockToOtherGrid, runs/default). In FAST
    mode the same with ``FAST_BUDGETS`` in its own folder (runs/fast_default), so a FAST run
    never overwrites the real one."""
    return _job(fast, "runs/default")


def opposite_grid_job(fast: bool | None = None) -> TrainConfig:
    """Both policies on MoveBlockToOppositeGrid alone, the task with the 4-way alias at the
    centre, which the default job leaves out. Every other setting is the default one (1,000
    steps per policy, batch 64 all of this task, 200 demos, the same pretrainings, 50
    evaluation episodes): on the 2-core machine about 4 minutes. Folder runs/opposite_grid
    (FAST: runs/fast_opposite_grid)."""
    return _job(fast, "runs/opposite_grid", tasks=OPPOSITE_GRID_TASK)


def aliasing_job(fast: bool | None = None) -> TrainConfig:
    """Settings of the aliasing diagnostic (notebook 1): all four tasks, 200 demos each and the
    default geometry pretrainings of both encoders (FAST: 20 demos, a few steps). Nothing is
    trained on actions."""
    return _job(fast, "runs/aliasing", tasks="all")


def analysis_budget(fast: bool | None = None) -> dict:
    """How much the analyses of notebooks 1 and 3 measure (FAST: just enough to run).

    queries: ambiguous frames per task used as nearest-neighbour queries; episodes: expert
    episodes replayed per task to measure p_t(z); samples: chunks drawn per policy and step;
    icc_episodes: closed-loop episodes per task for the ICC-L2 distributions (50 = the
    evaluation's, so the mean and p90 equal results.json's); ensemble_episodes: closed-loop
    episodes of the temporal-ensembling experiment."""
    fast = fast_mode() if fast is None else fast
    if fast:
        return dict(queries=60, episodes=2, samples=8, icc_episodes=2, ensemble_episodes=1)
    return dict(queries=500, episodes=20, samples=32, icc_episodes=50, ensemble_episodes=20)


# ---- loading the runs the notebooks share
@dataclasses.dataclass
class TrainedRun:
    """What ``load_or_train`` returns: the config, the policies by variant (in eval mode), the
    results records (one per policy and task, as in results.json)."""

    cfg: TrainConfig
    policies: dict
    records: list
    trained: bool  # False: loaded from the run folder


def _null_to_nan(obj):
    """results.json's null (a metric without samples) back to NaN."""
    if obj is None:
        return float("nan")
    if isinstance(obj, dict):
        return {k: (_null_to_nan(v) if k != "config" else v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_null_to_nan(v) for v in obj]
    return obj


def stored_run_mismatch(cfg: TrainConfig) -> str:
    """Why ``cfg.out`` does not hold the finished run of ``cfg`` ('' if it does): results.json
    with one record per (variant, task), no history ablation, made by this code
    (``code_version``: the task and model code) with the same model config, training settings
    (``training_fields``), evaluation episodes and model samples, and every policy folder."""
    path = os.path.join(cfg.out, RESULTS_FILE)
    if not os.path.exists(path):
        return f"{path} is missing"
    with open(path) as f:
        records = json.load(f)
    want = {(v, t) for v in cfg.variants() for t in cfg.task_ids()}
    have = {(r.get("policy"), r.get("task")) for r in records}
    if have != want:
        return f"{path} holds {sorted(have)}; this config makes {sorted(want)}"
    fields = {**training_fields(cfg), "eval_episodes": cfg.eval_episodes,
              "model_samples": cfg.model_samples, "history_ablation": "none"}
    for r in records:
        if r.get("code_version") != code_version():
            return f"{path}: made by other task or model code (code_version {r.get('code_version')})"
        saved = r.get("config", {}).get("train", {})
        changed = {k: (saved.get(k), v) for k, v in fields.items() if saved.get(k) != v}
        if changed:
            return f"{path}: made with other settings (stored, wanted): {changed}"
        model = json.loads(json.dumps(model_config(r["policy"], cfg).to_dict()))
        if r.get("config", {}).get("model") != model:
            return f"{path}: the {r['policy']} policy was made with another model config"
    for v in cfg.variants():
        folder = os.path.join(cfg.out, v)
        missing = [n for n in (ivm.CONFIG_FILE, ivm.NORM_FILE, ivm.WEIGHTS_FILE)
                   if not os.path.isfile(os.path.join(folder, n))]
        if missing:
            return f"{folder}: {', '.join(missing)} missing"
    return ""


def load_or_train(cfg: TrainConfig) -> TrainedRun:
    """The policies and results of ``cfg``'s run: loaded from ``cfg.out`` when it holds the
    finished run of this very config (``stored_run_mismatch`` says why not otherwise), else
    made by ``run(cfg)`` (training, evaluation, results.json, figures) and then returned.

    Notebook 3 calls it with ``default_job()``, so it reuses what notebook 2 (or ``python
    train_toy.py``) wrote to runs/default instead of training again."""
    why = stored_run_mismatch(cfg)
    trained = bool(why)
    if why:
        print(f"training {cfg.out}: {why}")
        run(cfg)
    else:
        print(f"loaded the finished run in {cfg.out} (same settings; delete it to retrain)")
    with open(os.path.join(cfg.out, RESULTS_FILE)) as f:
        records = [_null_to_nan(r) for r in json.load(f)]
    policies = {v: ivm.IntentVLAPolicy.from_pretrained(os.path.join(cfg.out, v)).eval()
                for v in cfg.variants()}
    return TrainedRun(cfg, policies, records, trained)


# ---- notebook 1: the observation-aliasing diagnostic
def pretrained_encoders(cfg: TrainConfig, demos: dict) -> dict:
    """The two perception modules of IntentVLA-mini after their geometry pretraining only (no
    actions, no intent labels): {"context": a frame policy whose q_psi is the shared
    geometry-pretrained context encoder of ``pretrained_context_encoder``, "history": an intent
    policy whose g_phi went through ``ivm.pretrain_history_encoder`` with cfg's step counts}."""
    table = concat_demos(demos)
    stats = ivm.IntentVLAPolicy.compute_normalization(table)
    weights, _ = pretrained_context_encoder(cfg, table)
    seed_everything(cfg.seed)
    frame = ivm.IntentVLAPolicy(model_config("frame", cfg))
    frame.set_normalization(stats)
    frame.context_encoder.load_state_dict(weights)
    intent = ivm.IntentVLAPolicy(model_config("intent", cfg))
    intent.set_normalization(stats)
    out = ivm.pretrain_history_encoder(intent, table["images"], table["geometry"], table["episode"],
                                       table["step"], seed=cfg.seed,
                                       frame_steps=cfg.history_pretrain_frame_steps,
                                       window_steps=cfg.history_pretrain_window_steps)
    print(f"history encoder pretrained on geometry in {out['seconds']:.1f}s")
    return {"context": frame.eval(), "history": intent.eval()}


def nearest_neighbours(features, episode, step, intent, queries, k: int = 5,
                       protocol: str = "cross", min_gap: int = 8) -> dict:
    """Top-k nearest neighbours by cosine distance, the retrieval of the paper's
    observation-aliasing diagnostic.

    features (N, D): one vector per candidate frame (all frames inside ambiguity windows),
    centred on their mean before the cosine (else the part every frame shares, the table and
    the walls in pixels or a constant direction in an embedding, puts every distance near 0);
    episode, step, intent (N,); queries: indices of the query frames among them.
    protocol "cross": neighbours come from other episodes only. Without that, the frame one
    step earlier in the same episode, which has the same intent and almost the same pixels,
    would win every time and the diagnostic would measure nothing. "intra" (the paper's
    protocol for back-and-forth tasks): neighbours come from the same episode, at least
    ``min_gap`` steps away (the paper: 20 frames at 30 FPS; here 8 steps at 10 Hz, one chunk).

    Returns per query: "different" (fraction of the k neighbours with another intent),
    "chance" (the fraction of all allowed candidates with another intent: what a feature that
    knows nothing about the intent gets), "d_same" / "d_diff" (cosine distance to the nearest
    allowed candidate of the same / another intent; NaN if none). A query with fewer than k
    allowed candidates gets NaN everywhere, so all four average over the same queries."""
    x = torch.as_tensor(np.asarray(features), dtype=torch.float32)
    x = x - x.mean(0)  # centred: otherwise what every frame shares (the table) sets the cosine
    x = x / x.norm(dim=1, keepdim=True).clamp_min(1e-12)
    episode, step, intent = (torch.as_tensor(np.asarray(a)).long() for a in (episode, step, intent))
    if protocol not in ("cross", "intra"):
        raise ValueError(f"protocol={protocol!r}; accepted: 'cross' or 'intra'")
    out = {name: [] for name in ("different", "chance", "d_same", "d_diff")}
    for q in torch.as_tensor(np.asarray(queries)).long().split(256):
        dist = (1.0 - x[q] @ x.T).clamp_min(0.0)  # (Q, N) cosine distances
        same_ep = episode[q, None] == episode[None]
        allowed = ~same_ep if protocol == "cross" else \
            same_ep & ((step[q, None] - step[None]).abs() >= min_gap)
        other = intent[q, None] != intent[None]
        dist = dist.masked_fill(~allowed, float("inf"))
        n_allowed = allowed.sum(1)
        kk = min(k, int(dist.shape[1]))
        top = dist.topk(kk, dim=1, largest=False).indices
        valid = n_allowed >= kk
        diff = other.gather(1, top).float().mean(1)
        out["different"] += torch.where(valid, diff, torch.nan).tolist()
        chance = (other & allowed).sum(1) / n_allowed.clamp_min(1)
        out["chance"] += torch.where(valid, chance, torch.nan).tolist()
        for name, mask in (("d_same", ~other), ("d_diff", other)):
            d = dist.masked_fill(~mask, float("inf")).min(1).values
            out[name] += torch.where(valid & torch.isfinite(d), d, torch.nan).tolist()
    return {name: np.array(v) for name, v in out.items()}


def aliasing_diagnostic(demos: dict, encoders: dict, k: int = 5, n_queries: int = 500,
                        seed: int = 0, min_gap: int = 8) -> list[dict]:
    """The paper's observation-aliasing diagnostic on the toy tasks, in three spaces: raw
    pixels, the geometry-pretrained context encoder q_psi (one frame, what a frame-only policy
    sees) and the geometry-pretrained history encoder g_phi (Pool(U_t) over the K frames before
    the frame). Candidates and queries are frames inside ambiguity windows (info["ambiguous"]);
    up to ``n_queries`` queries per task, drawn with ``seed``. Protocol "cross" for every task,
    and "intra" as well for the back-and-forth ones (see ``nearest_neighbours``).

    One row per (task, space, protocol): different-intent fraction of the top-k neighbours
    (mean over queries), its chance level, the median nearest-neighbour cosine distance to a
    same-intent and to a different-intent frame, and the number of queries."""
    rng = np.random.default_rng(seed)
    rows = []
    for task_id, d in demos.items():
        window = np.flatnonzero(d.ambiguous)
        queries = np.sort(rng.choice(len(window), min(n_queries, len(window)), replace=False))
        spaces = {
            "pixels": d.images[window].reshape(len(window), -1).astype(np.float32) / 255.0,
            "q_psi (frame)": ivm.context_embeddings(encoders["context"], d.images[window]).numpy(),
            "g_phi (window)": ivm.history_embeddings(encoders["history"], d.images, d.episode,
                                                     d.step, rows=window).numpy(),
        }
        protocols = ["cross"] + (["intra"] if toy_env.TASKS[task_id].family == "back_and_forth" else [])
        for protocol in protocols:
            for space, feats in spaces.items():
                nn_ = nearest_neighbours(feats, d.episode[window], d.step[window], d.intent[window],
                                         queries, k, protocol, min_gap)
                rows.append({"task": toy_env.TASKS[task_id].name, "space": space, "protocol": protocol,
                             "different": float(np.nanmean(nn_["different"])),
                             "chance": float(np.nanmean(nn_["chance"])),
                             "median_d_same": float(np.nanmedian(nn_["d_same"])),
                             "median_d_diff": float(np.nanmedian(nn_["d_diff"])),
                             "n_queries": int(np.isfinite(nn_["different"]).sum())})
    return rows


def format_aliasing_table(rows: list[dict]) -> str:
    """The diagnostic's rows as a text table (distances x 10^3, as in the paper's figure)."""
    head = (f"{'task':<25}{'protocol':<9}{'space':<16}{'diff. intent':>13}{'chance':>8}"
            f"{'NN dist same':>14}{'NN dist diff':>14}{'queries':>9}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['task']:<25}{r['protocol']:<9}{r['space']:<16}{r['different']:>13.1%}"
                     f"{r['chance']:>8.1%}{1e3 * r['median_d_same']:>14.3f}"
                     f"{1e3 * r['median_d_diff']:>14.3f}{r['n_queries']:>9}")
    return "\n".join(lines) + "\n(cosine distances of centred features, x 10^3)"


def plot_aliasing_diagnostic(rows: list[dict], protocol: str = "cross"):
    """The paper's diagnostic figure for one protocol: left, the different-intent fraction of
    the top-k neighbours per task and space (chance level as a tick, the paper's 49.7% as a
    dashed line); right, median nearest-neighbour cosine distances, same intent (open circle)
    and different intent (filled diamond). Returns the (closed) figure."""
    import matplotlib.pyplot as plt

    rows = [r for r in rows if r["protocol"] == protocol]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    spaces = list(dict.fromkeys(r["space"] for r in rows))
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.2))
    width = 0.8 / len(spaces)
    for j, space in enumerate(spaces):
        sel = [next(r for r in rows if r["task"] == t and r["space"] == space) for t in tasks]
        x = np.arange(len(tasks)) + (j - (len(spaces) - 1) / 2) * width
        ax.bar(x, [r["different"] for r in sel], width, label=space)
        ax.scatter(x, [r["chance"] for r in sel], marker="_", color="k", s=80, zorder=3)
        floor = lambda v: max(v, 1e-6)  # noqa: E731  (log axis; exact twins are at 0)
        bx.scatter(x - width / 5, [floor(r["median_d_same"]) for r in sel], marker="o",
                   facecolors="none", edgecolors=f"C{j}", label=f"{space}, same")
        bx.scatter(x + width / 5, [floor(r["median_d_diff"]) for r in sel], marker="D",
                   color=f"C{j}", label=f"{space}, different")
    ax.axhline(0.497, ls="--", color="0.4", lw=1, label="paper (Qwen3-VL-8B): 49.7%")
    for a in (ax, bx):
        a.set_xticks(np.arange(len(tasks)), tasks, fontsize=7, rotation=12)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("different-intent share of top-k")
    ax.legend(fontsize=6, loc="upper left")
    bx.set_yscale("log")
    bx.set_ylabel("median NN cosine distance")
    bx.legend(fontsize=5, ncol=3, loc="upper left")
    fig.suptitle(f"Observation-aliasing diagnostic ({protocol}-episode retrieval; black ticks: "
                 "chance)", fontsize=8)
    fig.tight_layout()
    plt.close(fig)
    return fig


def plot_aliased_frames(pair: dict, title: str = ""):
    """The frames of ``toy_env.aliased_frames`` side by side as the policy sees them (48 px),
    with their absolute difference amplified 50x in the last panel. Returns the (closed)
    figure."""
    import matplotlib.pyplot as plt

    images = pair["images"]
    n = len(images)
    fig, axes = plt.subplots(1, n + 1, figsize=(1.9 * (n + 1), 2.2))
    for i in range(n):
        axes[i].imshow(images[i], interpolation="nearest")
        axes[i].set_title(f"t={pair['steps'][i]}, intent z={pair['intents'][i]}", fontsize=7)
    diff = np.abs(images.astype(np.int16)[:, None] - images.astype(np.int16)[None]).max(axis=(0, 1))
    axes[n].imshow(np.clip(diff * 50, 0, 255).astype(np.uint8), interpolation="nearest")
    axes[n].set_title(f"|difference| x 50 (max {pair['max_abs_diff']}/255)", fontsize=7)
    for a in axes:
        a.set_xticks([])
        a.set_yticks([])
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    plt.close(fig)
    return fig


# ---- notebook 2: training curves and what the fusion looks at
def plot_training(logs: dict, gate_init: float = 0.0):
    """Left: held-out flow loss over training per policy. Right: the fusion gate sigma(alpha)
    of the intent policy at the same evaluations (train_log.json's "gate"), starting from
    sigma(gate_init) = 0.5 at step 0. Returns the (closed) figure."""
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(8, 2.8))
    for name, log in logs.items():
        if log.get("step"):
            ax.plot(log["step"], log["held_out_loss"], marker="o", ms=3, label=name)
        if log.get("gate"):
            bx.plot([0] + list(log["step"]), [1 / (1 + math.exp(-gate_init))] + list(log["gate"]),
                    marker="o", ms=3, color="C1", label=f"{name}: sigma(alpha)")
    ax.set_xlabel("training step")
    ax.set_ylabel("held-out flow loss")
    ax.legend(fontsize=7)
    bx.set_xlabel("training step")
    bx.set_ylabel("gate sigma(alpha)")
    bx.legend(fontsize=7)
    fig.tight_layout()
    plt.close(fig)
    return fig


def _expert_replay(task_id: str, seed: int, policies: dict, options: dict | None = None):
    """Teacher forcing: yield (t, env, policy_obs, info) along one expert episode. After each
    yield every policy is fed the observation (``select_action``, its action discarded, so its
    frame buffer advances exactly as in a rollout) and the env executes the expert's action.
    All policies thus see the same frames: the expert's."""
    task_id = toy_env.resolve_task(task_id)
    spec = toy_env.TASKS[task_id]
    env = toy_env.make_env(task_id)
    obs, info = env.reset(seed=seed, options=options)
    for p in policies.values():
        p.eval()
        p.reset()
    t = 0
    try:
        while True:
            pobs = _policy_obs(obs, info, spec.instruction)
            yield t, env, pobs, info
            for p in policies.values():
                with torch.random.fork_rng():
                    p.select_action(pobs)
            obs, _, terminated, truncated, info = env.step(toy_env.expert_action(env))
            t += 1
            if terminated or truncated:
                break
    finally:
        env.close()


@torch.no_grad()
def fusion_attention(policy: ivm.IntentVLAPolicy, task_id: str, seed: int, steps: list[int],
                     n_samples: int = 16, options: dict | None = None) -> list[dict]:
    """What the gated cross-attention looks at, at chosen steps of one expert episode (teacher
    forced, see ``_expert_replay``).

    For each step in ``steps``: "weights" (K', 5): the attention from F_t to the history tokens
    U~_t, averaged over heads and over the current-context tokens (the queries), one row per
    window frame (oldest first), columns camera, register 1-4 (``ivm.capture_fusion_attention``);
    "by_query" (N, K'): per query token, summed over a frame's five tokens; "window_images"
    (K', S, S, 3) and "window_steps"; "image" (the current frame); "intent" (the true one);
    "chunk_intents": what ``n_samples`` chunks drawn there head for."""
    wanted, found, frames = sorted(set(steps)), {}, []
    k_spec = policy.config.encoder_window()
    for t, env, pobs, info in _expert_replay(task_id, seed, {"p": policy}, options):
        frames.append(pobs["image"])
        if t in wanted:
            with ivm.capture_fusion_attention(policy) as caught, torch.random.fork_rng():
                torch.manual_seed(seed * 1000 + t)
                chunks = policy.sample_chunks(pobs, n_samples)
            w = caught[-1][0]  # (heads, N, 5K')
            k = w.shape[-1] // ivm.N_SPECIAL
            win = k_spec.steps(t)[0]
            found[t] = {"step": t, "weights": w.mean(dim=(0, 1)).view(k, ivm.N_SPECIAL).numpy(),
                        "by_query": w.mean(0).view(w.shape[1], k, ivm.N_SPECIAL).sum(-1).numpy(),
                        "window_steps": win, "window_images": np.stack([frames[s] for s in win]),
                        "image": pobs["image"], "intent": int(info["intent"]),
                        "ambiguous": bool(info["ambiguous"]),
                        "chunk_intents": [env.unwrapped.chunk_intent(c) for c in chunks]}
        if len(found) == len(wanted):
            break
    missing = [t for t in wanted if t not in found]
    if missing:
        raise ValueError(f"steps {missing}: the expert episode ended at step {len(frames) - 1}")
    return [found[t] for t in steps]


def plot_fusion_attention(results: list[dict], titles: list[str] | None = None):
    """One block per result of ``fusion_attention``: the K window frames (oldest left) and the
    current frame (right), above a heatmap of the attention weight on each window frame's 5
    tokens (camera, registers 1-4). Returns the (closed) figure."""
    import matplotlib.pyplot as plt

    k = len(results[0]["window_steps"])
    n = len(results)
    fig = plt.figure(figsize=(0.6 * (k + 1) + 0.6, 2.3 * n))
    grid = fig.add_gridspec(3 * n, k + 2, height_ratios=[1.0, 1.1, 0.45] * n,
                            width_ratios=[1] * (k + 1) + [0.12], hspace=0.15, wspace=0.08,
                            left=0.05, right=0.95, top=0.95, bottom=0.03)
    vmax = max(float(r["weights"].max()) for r in results)
    for i, r in enumerate(results):
        for j in range(k + 1):
            ax = fig.add_subplot(grid[3 * i, j])
            ax.imshow(r["window_images"][j] if j < k else r["image"], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"t-{r['step'] - r['window_steps'][j]}" if j < k else f"now t={r['step']}",
                         fontsize=6, color="red" if j == k else "black")
        hm = fig.add_subplot(grid[3 * i + 1, :k])
        im = hm.imshow(r["weights"].T, aspect="auto", cmap="magma", vmin=0, vmax=vmax)
        hm.set_yticks(range(ivm.N_SPECIAL), ["cam", "reg1", "reg2", "reg3", "reg4"], fontsize=6)
        hm.set_xticks(range(k), [str(s) for s in r["window_steps"]], fontsize=6)
        hm.set_xlabel("window frame (episode step)", fontsize=6, labelpad=1)
        name = titles[i] if titles else f"step {r['step']}"
        hm.set_title(f"{name}: true intent {r['intent']}; its sampled chunks head for "
                     f"{count_intents(r['chunk_intents'])} (-1: nowhere)", fontsize=7)
        cb = fig.colorbar(im, cax=fig.add_subplot(grid[3 * i + 1, k + 1]))
        cb.ax.tick_params(labelsize=5)
    plt.close(fig)
    return fig


def count_intents(ids) -> dict:
    """{intent id: how many} of a list of ``chunk_intent`` results, as plain ints."""
    values, counts = np.unique(np.asarray(ids), return_counts=True)
    return {int(v): int(c) for v, c in zip(values, counts)}


# ---- notebook 3: mode switching
def plot_p_switch_theory(max_m: int = 8):
    """P_switch = 1 - sum_z p_t(z) p_{t+r}(z) in two pictures: left, p_t = p_{t+r} uniform
    over M intents gives 1 - 1/M; right, p = (1 - eps) onehot(z*) + eps uniform over M (a
    policy that commits except with probability eps) interpolates from 0 (eps = 0: committed)
    to 1 - 1/M (eps = 1). Returns the (closed) figure."""
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(8, 2.8))
    ms = np.arange(1, max_m + 1)
    ax.plot(ms, [p_switch(np.full(m, 1 / m), np.full(m, 1 / m)) for m in ms], "o-")
    ax.set_xlabel("M, plausible intents")
    ax.set_ylabel("P_switch, uniform p")
    ax.set_ylim(0, 1)
    eps = np.linspace(0, 1, 21)
    for m in (2, 4):
        vals = []
        for e in eps:
            p = np.full(m, e / m)
            p[0] += 1 - e
            vals.append(p_switch(p, p))
        bx.plot(eps, vals, label=f"M = {m}")
    bx.set_xlabel("eps (probability of not committing)")
    bx.set_ylabel("P_switch")
    bx.legend(fontsize=7)
    fig.tight_layout()
    plt.close(fig)
    return fig


@torch.no_grad()
def teacher_forced_intents(policies: dict, task_id: str, seed: int, n_samples: int = 32,
                           options: dict | None = None) -> dict:
    """Measure p_t(z) along one expert episode for every policy: the policies are fed the same
    observations (the expert's, teacher-forced: see ``_expert_replay``), and at each step inside
    an ambiguity window each draws ``n_samples`` chunks (``sample_chunks``, seeded by the step,
    so the policies get the same noise) which ``env.unwrapped.chunk_intent`` classifies from
    the true state. The mean of the drawn chunks is classified too (temporal ensembling's
    average).

    Returns {"task", "seed", "steps", "ambiguous", "num_intents", "intent" (the true intent),
    "agent" (T, 2) gripper positions, "places", "destinations" (intent id -> place),
    "chunk_intents": {name: (T, n) int, -2 outside the windows}, "mean_intent": {name: (T,)},
    "chunks": {name: (T, n, H, 3), NaN outside the windows}}."""
    task_id = toy_env.resolve_task(task_id)
    out = {"task": task_id, "seed": seed, "steps": [], "ambiguous": [], "num_intents": [],
           "intent": [], "agent": []}
    per = {name: {"ids": [], "mean": [], "chunks": []} for name in policies}
    h = next(iter(policies.values())).config.chunk_size
    for t, env, pobs, info in _expert_replay(task_id, seed, policies, options):
        u = env.unwrapped
        if t == 0:
            out["places"] = u.places.copy()
            out["destinations"] = u.intent_destinations().copy()
        for key in ("ambiguous", "num_intents", "intent"):
            out[key].append(info[key])
        out["steps"].append(t)
        out["agent"].append(np.array(u.agent.position))
        for name, policy in policies.items():
            if info["ambiguous"]:
                with torch.random.fork_rng():
                    torch.manual_seed(seed * 1000 + t)
                    chunks = policy.sample_chunks(pobs, n_samples)
                per[name]["ids"].append([u.chunk_intent(c) for c in chunks])
                per[name]["mean"].append(u.chunk_intent(chunks.mean(0)))
                per[name]["chunks"].append(chunks)
            else:
                per[name]["ids"].append([-2] * n_samples)
                per[name]["mean"].append(-2)
                per[name]["chunks"].append(np.full((n_samples, h, 3), np.nan, np.float32))
    out = {k: (np.asarray(v) if isinstance(v, list) else v) for k, v in out.items()}
    out["chunk_intents"] = {n: np.asarray(v["ids"]) for n, v in per.items()}
    out["mean_intent"] = {n: np.asarray(v["mean"]) for n, v in per.items()}
    out["chunks"] = {n: np.stack(v["chunks"]) for n, v in per.items()}
    return out


def intent_probabilities(result: dict, name: str) -> np.ndarray:
    """p_t(z) of policy ``name`` at every step of a ``teacher_forced_intents`` result, (T, M)
    over the task's M intent ids; chunks heading nowhere (-1) are left out, rows outside the
    windows (or with no decided chunk) are NaN."""
    m = toy_env.TASKS[result["task"]].num_intents
    return np.stack([intent_distribution(ids, m) if ids[0] != -2 else np.full(m, np.nan)
                     for ids in result["chunk_intents"][name]])


def window_segments(result: dict) -> list[tuple[int, int]]:
    """The ambiguity windows of a replayed episode as (first, last) steps: maximal runs of
    ambiguous steps with one true intent (a back-and-forth episode has two: out and back)."""
    amb, intent = result["ambiguous"], result["intent"]
    segs, start = [], None
    for t in range(len(amb) + 1):
        inside = t < len(amb) and amb[t] and (start is None or intent[t] == intent[start])
        if start is not None and not inside:
            segs.append((start, t - 1))
            start = None
        if start is None and t < len(amb) and amb[t]:
            start = t
    return segs


def p_switch_pairs(result: dict, name: str, r: int, m: int | None = None) -> np.ndarray:
    """P_switch(t, r) = 1 - sum_z p_t(z) p_{t+r}(z) of policy ``name`` for every t such that t
    and t + r lie in the same ambiguity window (and, if ``m`` is given, num_intents at t is m:
    m = 4 picks the centre crossing of MoveBlockToOppositeGrid)."""
    p = intent_probabilities(result, name)
    vals = []
    for a, b in window_segments(result):
        for t in range(a, b - r + 1):
            if (m is None or result["num_intents"][t] == m) and not (
                    np.isnan(p[t]).any() or np.isnan(p[t + r]).any()):
                vals.append(p_switch(p[t], p[t + r]))
    return np.array(vals)


def measure_mode_switching(policies: dict, task_id: str, seeds: list[int], n_samples: int = 32) -> list[dict]:
    """``teacher_forced_intents`` on each of ``seeds`` (one expert episode each)."""
    return [teacher_forced_intents(policies, task_id, s, n_samples) for s in seeds]


def mode_switch_rows(results: list[dict], names: dict, r: int = 4) -> list[dict]:
    """Rows of notebook 3's table from the ``teacher_forced_intents`` results of one task: one
    row per alias count M found in its windows, with the theory 1 - 1/M and, per policy in
    ``names`` ({column label: policy name}), the mean measured P_switch(t, r) over all in-window
    pairs whose first step has that M, and under ``"pairs"`` the number of those pairs per
    label (a pair counts only if both steps drew at least one decided chunk)."""
    task = results[0]["task"]
    ms = sorted({int(m) for res in results for m, a in zip(res["num_intents"], res["ambiguous"]) if a})
    rows = []
    for m in ms:
        row = {"task": toy_env.TASKS[task].name, "M": m, "theory": p_switch_theory(m), "pairs": {}}
        for label, name in names.items():
            vals = np.concatenate([p_switch_pairs(res, name, r, m) for res in results])
            row[label] = float(vals.mean()) if len(vals) else float("nan")
            row["pairs"][label] = int(len(vals))
        rows.append(row)
    return rows


def format_mode_switch_table(rows: list[dict]) -> str:
    """Notebook 3's table: task, M, theory 1 - 1/M, measured frame-only P_switch, measured
    IntentVLA-mini P_switch (and the in-window pairs each mean is over, frame-only / intent)."""
    head = (f"{'task':<26}{'M':>3}{'theory 1-1/M':>14}{'frame-only P_switch':>21}"
            f"{'IntentVLA-mini P_switch':>25}{'pairs':>11}")
    lines = [head, "-" * len(head)]
    for r in rows:
        pairs = f"{r['pairs']['frame-only']}/{r['pairs']['IntentVLA-mini']}"
        lines.append(f"{r['task']:<26}{r['M']:>3}{r['theory']:>14.2f}{r['frame-only']:>21.2f}"
                     f"{r['IntentVLA-mini']:>25.2f}{pairs:>11}")
    return "\n".join(lines)


def p_switch_by_r(results: list[dict], name: str, rs=(1, 2, 4, 8), m: int | None = None) -> dict:
    """Mean measured P_switch(t, r) of policy ``name`` for each replan interval r (pairs as in
    ``p_switch_pairs``), over all ``results``: {r: (mean, pairs)}."""
    out = {}
    for r in rs:
        vals = np.concatenate([p_switch_pairs(res, name, r, m) for res in results])
        out[r] = (float(vals.mean()) if len(vals) else float("nan"), int(len(vals)))
    return out


def plot_intent_probabilities(result: dict, names: dict, title: str = ""):
    """p_t(z) along one replayed episode, one panel per policy ({label: name}): stacked bars of
    the share of sampled chunks heading for each intent (grey: heading nowhere), the true
    intent as a black line, the steps with M = 4 (the centre crossing) marked. Returns the
    (closed) figure."""
    import matplotlib.pyplot as plt

    m = toy_env.TASKS[result["task"]].num_intents
    t = result["steps"]
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 1.6 * len(names) + 0.4), sharex=True, squeeze=False)
    for ax, (label, name) in zip(axes[:, 0], names.items()):
        ids = result["chunk_intents"][name]
        inside = ids[:, 0] != -2
        bottom = np.zeros(len(t))
        for z in list(range(m)) + [-1]:
            share = np.where(inside, (ids == z).mean(1), 0.0)
            ax.bar(t, share, bottom=bottom, width=1.0, color="0.75" if z < 0 else f"C{z}",
                   label="heading nowhere" if z < 0 else f"z = {z}")
            bottom += share
        true = np.where(inside, result["intent"], np.nan)
        ax.plot(t, (true + 0.5) / m, "k.", ms=3, label="true intent (height: z)")
        for s in np.flatnonzero(result["num_intents"] == 4):
            ax.axvline(s, color="red", lw=1)
        ax.set_ylabel(f"{label}\np_t(z)", fontsize=7)
        ax.set_ylim(0, 1)
    axes[0, 0].legend(fontsize=6, ncol=m + 2, loc="upper left", bbox_to_anchor=(0, 1.35))
    axes[-1, 0].set_xlabel("episode step (bars only inside ambiguity windows" +
                           ("; red: the centre crossing, M = 4)" if (result["num_intents"] == 4).any() else ")"))
    fig.suptitle(title, fontsize=8, y=1.0)
    fig.tight_layout()
    plt.close(fig)
    return fig


@torch.no_grad()
def icc_values(policy: ivm.IntentVLAPolicy, task_id: str, seeds: list[int]) -> dict:
    """Closed-loop episodes of ``policy`` on ``seeds`` (seeded exactly as ``evaluate`` seeds
    them, so on the evaluation seeds they are the evaluation's episodes): every in-window
    ICC-L2 value of consecutive decisions, and the successes. {"icc": (pairs,), "success": (n,)}"""
    task_id = toy_env.resolve_task(task_id)
    icc, success = [], []
    for s in seeds:
        torch.manual_seed(s)
        ep = run_episode(policy, task_id, s, 0)
        icc += ep["icc"]
        success.append(ep["success"])
    return {"icc": np.array(icc), "success": np.array(success)}


def format_icc_table(values: dict, records: list[dict] | None = None) -> str:
    """ICC-L2 per (policy, task) from ``icc_values`` ({(policy, task name): array}): pairs,
    mean, p90, and beside them the evaluation's (results.json) mean and p90 if ``records`` are
    given: on the evaluation seeds the two agree, as these are the same episodes."""
    head = f"{'task':<26}{'policy':<9}{'pairs':>7}{'mean':>8}{'p90':>8}{'eval mean':>11}{'eval p90':>10}"
    lines = [head, "-" * len(head)]
    for (policy, task), v in values.items():
        rec = next((r for r in records or [] if r["policy"] == policy
                    and toy_env.TASKS[r["task"]].name == task), None)
        mean, p90 = (float(np.mean(v)), float(np.percentile(v, 90))) if len(v) else (math.nan, math.nan)
        ev = (rec["icc_l2_mean"], rec["icc_l2_p90"]) if rec else (math.nan, math.nan)
        lines.append(f"{task:<26}{policy:<9}{len(v):>7}{mean:>8.3f}{p90:>8.3f}{ev[0]:>11.3f}{ev[1]:>10.3f}")
    return "\n".join(lines)


def plot_icc(values: dict, title: str = ""):
    """Histograms of in-window ICC-L2 per policy ({label: array}), mean and p90 marked.
    Returns the (closed) figure."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 2.6))
    top = max([float(np.max(v)) for v in values.values() if len(v)] + [1.0])
    bins = np.linspace(0, top, 30)
    for j, (label, v) in enumerate(values.items()):
        if not len(v):
            continue
        ax.hist(v, bins=bins, alpha=0.5, color=f"C{j}", density=True,
                label=f"{label}: mean {np.mean(v):.2f}, p90 {np.percentile(v, 90):.2f}")
        ax.axvline(np.mean(v), color=f"C{j}", lw=1)
        ax.axvline(np.percentile(v, 90), color=f"C{j}", lw=1, ls="--")
    ax.set_xlabel("ICC-L2 of consecutive in-window chunks (solid: mean, dashed: p90)")
    ax.set_ylabel("density")
    if ax.get_legend_handles_labels()[0]:  # (no in-window pair: nothing to label)
        ax.legend(fontsize=7)
    ax.set_title(title, fontsize=8)
    fig.tight_layout()
    plt.close(fig)
    return fig


def most_mixed_step(result: dict, name: str) -> int:
    """The in-window step where policy ``name``'s p_t(z) is closest to uniform over its
    decided chunks (largest 1 - sum_z p_t(z)^2; the earliest among ties)."""
    p = intent_probabilities(result, name)
    inside = result["chunk_intents"][name][:, 0] != -2
    if not inside.any():
        raise ValueError(f"seed {result['seed']}: the replayed episode has no ambiguity window")
    mixed = np.where(np.isnan(p).any(1), 0.0, 1.0 - np.nansum(p * p, 1))
    return int(np.argmax(np.where(inside, mixed, -1.0)))


def averaged_chunk(result: dict, name: str, t: int) -> dict:
    """Temporal ensembling in one picture: at step t of a replayed episode, the chunks policy
    ``name`` drew, what each heads for, and their average. Returns {"ids" (n,), "mean_intent"
    (what the averaged chunk heads for; -1 = none), "paths" (n, H+1, 2) and "mean_path"
    (H+1, 2) (``toy_env.planned_path`` from the gripper's position), "midpoint" of the two
    destinations, "end_to_destinations" (n_intents,) distance of the averaged path's end to each
    destination, "mean_travel" and "sample_travel" (median) path lengths}."""
    chunks = result["chunks"][name][t]
    start = result["agent"][t]
    paths = np.stack([toy_env.planned_path(start, c) for c in chunks])
    mean_path = toy_env.planned_path(start, chunks.mean(0))
    dests = result["destinations"]
    travel = lambda p: float(np.hypot(*np.diff(p, axis=0).T).sum())  # noqa: E731
    return {"step": t, "ids": result["chunk_intents"][name][t], "mean_intent": int(result["mean_intent"][name][t]),
            "paths": paths, "mean_path": mean_path, "midpoint": dests[:2].mean(0),
            "end_to_destinations": np.hypot(*(mean_path[-1] - dests).T),
            "mean_travel": travel(mean_path), "sample_travel": float(np.median([travel(p) for p in paths]))}


def plot_averaged_chunk(avg: dict, result: dict, title: str = ""):
    """The planned paths of ``averaged_chunk``: every sampled chunk (coloured by the intent it
    heads for), their average (black), the places and the gripper. Returns the (closed) figure."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(3.6, 3.6))
    for z, (x, y) in enumerate(result["destinations"]):
        ax.add_patch(plt.Rectangle((x - toy_env.PLACE_HALF, y - toy_env.PLACE_HALF),
                                   2 * toy_env.PLACE_HALF, 2 * toy_env.PLACE_HALF,
                                   fill=False, ec=f"C{z}", lw=1.5))
        ax.text(x, y, f"z={z}", ha="center", va="center", fontsize=7, color=f"C{z}")
    for path, z in zip(avg["paths"], avg["ids"]):
        ax.plot(*path.T, color="0.7" if z < 0 else f"C{z}", lw=0.8, alpha=0.7)
    ax.plot(*avg["mean_path"].T, "k-", lw=2.5, label=f"average of the chunks (heads for {avg['mean_intent']})")
    ax.plot(*avg["mean_path"][-1], "kx", ms=8)
    ax.plot(*avg["midpoint"], "k+", ms=10, label="midpoint of the two places")
    ax.plot(*avg["paths"][0, 0], "o", color="purple", ms=6, label="gripper now")
    ax.set_aspect("equal")
    ax.set_xlim(-1, 1)
    ax.set_ylim(-1, 1)
    ax.legend(fontsize=5, loc="lower left")
    ax.set_title(title, fontsize=7)
    fig.tight_layout()
    plt.close(fig)
    return fig


@torch.no_grad()
def run_ensembled_episode(policy: ivm.IntentVLAPolicy, task_id: str, seed: int, m: float = 0.01) -> dict:
    """One closed-loop episode with ACT-style temporal ensembling: a new chunk at every step,
    and the executed action for step t is the weighted mean of every stored chunk's prediction
    for t, weights exp(-m * i) with i = 0 for the oldest (ACT's rule; the gripper command is
    averaged too). Returns {"success", "steps", "final_block" (x, y), "places",
    "window_steps" (steps spent inside ambiguity windows)}."""
    task_id = toy_env.resolve_task(task_id)
    spec = toy_env.TASKS[task_id]
    env = toy_env.make_env(task_id)
    obs, info = env.reset(seed=seed)
    policy.eval()
    policy.reset()
    saved, policy.config = policy.config, dataclasses.replace(policy.config, n_action_steps=1)
    torch.manual_seed(seed)
    plans: list[tuple[int, np.ndarray]] = []  # (step planned, chunk)
    t, in_window = 0, 0
    try:
        while True:
            policy.select_action(_policy_obs(obs, info, spec.instruction))  # replans every step
            plans.append((t, policy.last_chunk.copy()))
            plans = [(s, c) for s, c in plans if t - s < len(c)]
            preds = np.stack([c[t - s] for s, c in plans])  # oldest first
            w = np.exp(-m * np.arange(len(preds)))
            action = (w[:, None] * preds).sum(0) / w.sum()
            in_window += bool(info["ambiguous"])
            obs, _, terminated, truncated, info = env.step(action.astype(np.float32))
            t += 1
            if terminated or truncated:
                break
    finally:
        policy.config = saved
        policy.reset()
    u = env.unwrapped
    out = {"success": bool(info["is_success"]), "steps": t, "final_block": np.array(u.obj.position),
           "places": u.places.copy(), "window_steps": in_window}
    env.close()
    return out


def ensembling_experiment(policies: dict, task_id: str, seeds: list[int], m: float = 0.01) -> list[dict]:
    """Success with and without temporal ensembling, per policy, on ``seeds``: one row per
    policy with "plain" (replan every r steps, the evaluation's rollouts) and "ensembled"
    (``run_ensembled_episode``) success rates, and where the ensembled episodes leave the
    block: the median distance from its final position to the nearest place and to the
    midpoint between the places."""
    rows = []
    for name, policy in policies.items():
        plain = icc_values(policy, task_id, seeds)["success"]
        ens = [run_ensembled_episode(policy, task_id, s, m) for s in seeds]
        to_place = [np.hypot(*(e["final_block"] - e["places"]).T).min() for e in ens]
        to_mid = [np.hypot(*(e["final_block"] - e["places"][:2].mean(0))) for e in ens]
        rows.append({"policy": name, "plain": float(np.mean(plain)),
                     "ensembled": float(np.mean([e["success"] for e in ens])),
                     "block_to_nearest_place": float(np.median(to_place)),
                     "block_to_midpoint": float(np.median(to_mid)), "episodes": len(seeds)})
    return rows


def main(argv=None) -> None:
    args = build_parser().parse_args(argv)
    cfg = TrainConfig(**vars(args))
    if int(os.environ.get("RANK", "0")):
        sys.stdout = open(os.devnull, "w")  # under torchrun only rank 0 reports
    try:
        run(cfg)
    except KeyboardInterrupt:
        sys.exit(130)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


if __name__ == "__main__":
    main()

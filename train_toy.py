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
    demo_perturb: float = _field(0.0, "probability per demo step of executing a mistake "
                                      "instead of the expert's action (toy_env."
                                      "perturbed_action; the label stays the expert's), so "
                                      "that the policies see how to recover")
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

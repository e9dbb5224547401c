"""Train frame-only and IntentVLA-mini on the aliased toy tasks, evaluate them, compare.

    python train_toy.py                      # the main job (its table: docs/results.md)
    python train_toy.py --help               # every flag

What lives here, top to bottom
    * ``TrainConfig``: every setting of a run, with the model's ``IntentVLAConfig`` inside it
      (one field each, its docstring is its ``--help``); ``toy_model_config``, the model
      defaults with the toy's default vocabulary (``TOY_INSTRUCTIONS``, from toy_env.TASKS).
    * Data: ``load_demos`` (cached expert demos); what a policy computes once from them
      (``normalization_from_demos``, ``history_frame_tokens``, ``context_memory_entries``);
      ``DemoBatches`` (demo tables -> the batches ``IntentVLAPolicy.compute_loss`` takes:
      balanced over tasks, with cached history tokens).
    * The geometry pretrainings that stand in for the backbones' own: ``pretrain_context_encoder``
      (q_psi) and ``pretrain_history_encoder`` (g_phi, no intent labels, frozen afterwards).
    * ``train_policy``: AdamW with warm-up, a late cosine decay and gradient clipping; resume,
      Ctrl-C, divergence and data-parallel plumbing live in ``train_plumbing.py``.
    * ``run`` and ``main``: demos, training, evaluation (``evaluation.py``), results.json, figures.

What does not live here: the model (intentvla_mini.py) and its policy wrapper
(intentvla_policy.py), the tasks (toy_env.py), the metrics, closed-loop evaluation and the
history ablations (evaluation.py), checkpoints, locks and the other plumbing
(train_plumbing.py, run_utils.py), the notebooks' helpers (notebooks/lesson_helpers.py).
"""
from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import functools
import hashlib
import inspect
import json
import math
import os
import sys
import textwrap
import time
import warnings

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F

import evaluation
import intentvla_backbones  # noqa: F401  (registers the full-size encoders by name)
import intentvla_mini as ivm
import intentvla_policy as ivp
import toy_env
import train_plumbing
from run_utils import ProgressBar, RunLock, atomic_write, check_writable, code_hash, read_json, seed_everything, write_json
from train_plumbing import (Checkpoint, CtrlC, TrainingDiverged, agree_across_ranks, check_finite_step,  # noqa: F401
                            check_ranks_agree, distributed, load_checkpoint, record_mismatch, write_record)

DEFAULT_TASKS = ("IntentVLAMini/MoveBlockOutAndBack-v0", "IntentVLAMini/MoveBlockToOtherGrid-v0")
RESULTS_FILE = "results.json"
DEMOS_CACHE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "demos_cache")  # whatever the current folder
# Model fields fixed by the toy tasks or set per policy, so not command-line flags.
FIXED_MODEL_FIELDS = ("variant", "image_size", "proprio_dim", "action_dim", "geometry_dim",
                      "instructions", "num_intents")


# The toy's default vocabulary: the instructions of the back-and-forth and crossing-path tasks.
# A run replaces it by its own tasks' (``TrainConfig.model_config``), but every run's settings
# record it (run.json, the suite's keys), so it stays these tasks'.
TOY_INSTRUCTIONS = tuple(s.instruction for s in toy_env.TASKS.values()
                         if s.family in ("back_and_forth", "crossing_path"))


def toy_model_config() -> ivm.IntentVLAConfig:
    """The model defaults, with the toy's default vocabulary and the largest intent count of
    the toy tasks (the oracle's intent ids are place ids, and no task has more places than
    that). The instructions are set per run from its tasks (``TrainConfig.model_config``)."""
    return ivm.IntentVLAConfig(instructions=TOY_INSTRUCTIONS,
                               num_intents=max(s.num_intents for s in toy_env.TASKS.values()))


# ----------------------------------------------------------------------------- config
@dataclasses.dataclass
class TrainConfig:
    """Every setting of one run; each field is a command-line flag (``--n-demos`` etc.)."""

    tasks: str = "default"
    """Task ids or bare names, comma-separated; families (back_and_forth, crossing_path, multi_goal, bimanual; one run takes tasks of one
    action size: the bimanual ones have 6 values, the others 3); or 'default' =
    MoveBlockOutAndBack + MoveBlockToOtherGrid (one per family)."""
    policies: str = "frame,intent"
    """Model variants to train, comma-separated: frame, raw_last, raw_uniform, memory, intent, oracle."""
    steps: int = 1000
    """Optimiser steps per policy (one multi-task policy per variant)."""
    minutes: float = 0.0
    """Wall-time budget per policy in minutes; training stops at whichever of --steps and
    --minutes comes first (0: no budget)."""
    batch_size: int = 64
    """Samples per step, split evenly over the tasks."""
    lr: float = 1e-3
    """Peak AdamW learning rate."""
    warmup_steps: int = 100
    """Linear warm-up steps."""
    decay_start: float = 0.7
    """Fraction of training after which the learning rate decays (cosine, to 10%); an early
    decay starves the history pathway (docs/design_notes.md)."""
    grad_clip: float = 1.0
    """Gradient-norm clip (the paper: 1.0)."""
    seed: int = 0
    """Seed of torch, numpy, the demos and the evaluation episodes."""
    n_demos: int = 200
    """Expert episodes per task (10% of them are held out)."""
    cue_lag: int = 1
    """Cue lag of every task, for demos and evaluation (toy_env.CUE_LAG_NOTE): the steps between
    the last frame that shows the intent and the decision that needs it; 1 = no hold (the
    tasks as first built), 0 = each task at its benchmark lag (TaskSpec.benchmark_cue_lag)."""
    demo_perturb: float = 0.05
    """Probability per demo step of executing a mistake instead of the expert's action (the
    label stays the expert's), so that the policies see recoveries (0: clean demos)."""
    context_pretrain_steps: int = 600
    """Steps of q_psi's geometry pretraining, run once and shared by every variant (0: none)."""
    history_pretrain_frame_steps: int = 400
    """Steps of g_phi's geometry pretraining on single frames."""
    history_pretrain_window_steps: int = 300
    """Steps of g_phi's geometry pretraining on windows."""
    eval_every: int = 250
    """Steps between held-out loss measurements and checkpoints."""
    eval_episodes: int = 50
    """Closed-loop evaluation episodes per task and policy (0: train and save the policies only)."""
    history_ablation: str = "none"
    """At evaluation, destroy the history: 'shuffle' permutes the window frames, 'blank'
    replaces them with the current frame (none: keep it)."""
    model_samples: int = 16
    """Chunks drawn per decision for the model's P_switch."""
    out: str = "runs/default"
    """Run folder (results, checkpoints, figures)."""
    resume: bool = False
    """Continue from the checkpoints in --out."""
    eval_only: bool = False
    """Skip training; evaluate the policies saved in --out."""
    threads: int = 0
    """Torch threads (0: all cores)."""
    figures: bool = True
    """Write figures (success bars, loss curves, rollout strips)."""
    stage_cache: str = ""
    """Folder where the geometry pretrainings' outputs (q_psi, g_phi) are kept, each under a
    key of everything it depends on, and shared by every run that has the same key ('': none)."""
    model: ivm.IntentVLAConfig = dataclasses.field(default_factory=toy_model_config)
    """The model's settings (its variant is set per policy); flags named as its fields."""

    def task_ids(self) -> list[str]:
        names = [s.strip() for s in self.tasks.split(",") if s.strip()]
        if names == ["default"]:
            return list(DEFAULT_TASKS)
        out: list[str] = []
        for name in names:
            if name in toy_env.FAMILIES:
                out += [k for k, s in toy_env.TASKS.items() if s.family == name]
            else:
                out.append(toy_env.resolve_task(name))
        return list(dict.fromkeys(out))

    def task_cue_lag(self, task_id: str) -> int:
        """The cue lag this run gives ``task_id`` (``cue_lag``; 0 = the task's benchmark lag)."""
        return self.cue_lag or toy_env.TASKS[task_id].benchmark_cue_lag

    def variants(self) -> list[str]:
        names = [s.strip() for s in self.policies.split(",") if s.strip()]
        for name in names:
            if name not in ivm.VARIANTS:
                raise ValueError(f"policy {name!r}; accepted: {', '.join(ivm.VARIANTS)}")
        if not names:
            raise ValueError("--policies is empty; accepted: " + ", ".join(ivm.VARIANTS))
        return names

    def model_config(self, variant: str) -> ivm.IntentVLAConfig:
        """The model's config for one variant of this run. The run's tasks fix the instruction
        vocabulary, so a policy's words (and its initial weights) do not change when tasks are
        added to the project, and their spaces fix the action, proprio and geometry sizes
        (one policy per action space: 3 values for one gripper, 6 for the bimanual tasks)."""
        specs = [toy_env.TASKS[k] for k in self.task_ids()]
        self.check_one_action_space(specs)
        return dataclasses.replace(self.model, variant=variant,
                                   instructions=tuple(s.instruction for s in specs),
                                   action_dim=specs[0].action_dim, proprio_dim=specs[0].proprio_dim,
                                   geometry_dim=specs[0].geometry_dim)

    @staticmethod
    def check_one_action_space(specs) -> None:
        """A policy has one action space: a run whose tasks differ in action size is refused."""
        if len({s.action_dim for s in specs}) > 1:
            sizes = ", ".join(f"{s.name}: {s.action_dim}" for s in specs)
            raise ValueError(f"tasks with different action sizes in one run ({sizes}); accepted: "
                             "tasks of one action size (one-gripper tasks: 3, bimanual: 6), one run each")

    def validate(self) -> None:
        self.check_one_action_space([toy_env.TASKS[k] for k in self.task_ids()])
        for variant in self.variants():  # the model's own checks, per variant
            self.model_config(variant)
        if self.history_ablation not in evaluation.HISTORY_ABLATIONS:
            raise ivm.bad_value("history_ablation", self.history_ablation, ", ".join(evaluation.HISTORY_ABLATIONS))
        for name in ("steps", "batch_size", "eval_every", "model_samples"):
            if getattr(self, name) < 1:
                raise ivm.bad_value(name, getattr(self, name), "an integer >= 1")
        if self.cue_lag != 0 and not (isinstance(self.cue_lag, int) and 1 <= self.cue_lag <= 100):
            raise ivm.bad_value("cue_lag", self.cue_lag, "0 (each task at its benchmark lag) or an int in [1, 100]")
        for name in ("context_pretrain_steps", "history_pretrain_frame_steps",
                     "history_pretrain_window_steps", "eval_episodes", "warmup_steps", "threads"):
            if getattr(self, name) < 0:
                raise ivm.bad_value(name, getattr(self, name), "an integer >= 0")
        if self.model.n_action_steps >= self.model.chunk_size:
            raise ivm.bad_value("n_action_steps", self.model.n_action_steps,
                                f"1 <= r < chunk_size = {self.model.chunk_size} (ICC-L2 and P_switch "
                                "need overlapping chunks)")
        checks = {"minutes": (self.minutes >= 0, ">= 0"), "lr": (self.lr > 0, "> 0"),
                  "decay_start": (0.0 <= self.decay_start <= 1.0, "in [0, 1]"),
                  "demo_perturb": (0.0 <= self.demo_perturb < 1.0, "in [0, 1)"),
                  "grad_clip": (self.grad_clip > 0, "> 0"), "n_demos": (self.n_demos >= 10, ">= 10")}
        for name, (ok, accepted) in checks.items():
            if not ok or not math.isfinite(getattr(self, name)):
                raise ivm.bad_value(name, getattr(self, name), f"a finite number {accepted}")


def field_docs(cls) -> dict[str, str]:
    """{field: the docstring written under it} of a dataclass, read from its source."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    return {a.target.id: " ".join(b.value.value.split()) for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr)
            and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)}


def build_parser() -> argparse.ArgumentParser:
    """The command line: one flag per TrainConfig field and per settable model field; the task
    and policy lists and the seed are checked as they are parsed, the rest by
    ``TrainConfig.validate`` before any work."""
    import cli_checks
    parse_as = {"tasks": cli_checks.task_list, "policies": cli_checks.comma_list(ivm.VARIANTS),
                "seed": cli_checks.int_range(0, 999)}
    parser = cli_checks.ArgumentParser(
        description="Train frame-only and IntentVLA-mini policies on the aliased toy tasks, "
                    "evaluate them in closed loop and compare success, ICC-L2 and P_switch.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    model_group = parser.add_argument_group("model (IntentVLAConfig; see intentvla_mini.py)")
    train_defaults, model_defaults = TrainConfig(), toy_model_config()
    for cls, group, defaults in ((TrainConfig, parser, train_defaults),
                                 (ivm.IntentVLAConfig, model_group, model_defaults)):
        docs = field_docs(cls)
        for f in dataclasses.fields(cls):
            if f.name == "model" or (cls is ivm.IntentVLAConfig and f.name in FIXED_MODEL_FIELDS):
                continue
            flag, default = "--" + f.name.replace("_", "-"), getattr(defaults, f.name)
            help_text = docs.get(f.name, "").replace("%", "%%")
            if f.type == "bool":
                group.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_text)
            else:
                kind = parse_as.get(f.name) or {"int": int, "float": float, "str": str, "dict": _json_object}[f.type]
                group.add_argument(flag, type=kind, default=json.dumps(default) if f.type == "dict" else default,
                                   help=help_text + (" (a JSON object)" if f.type == "dict" else ""))
    return parser


def _json_object(text: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"{text!r} is not JSON ({err}); accepted: a JSON object") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"{text!r}; accepted: a JSON object")
    return value


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig of parsed flags (model flags go into its model config)."""
    values = vars(args)
    model_names = {f.name for f in dataclasses.fields(ivm.IntentVLAConfig)}
    model = {k: (json.loads(v) if isinstance(v, str) and k.endswith("_kwargs") else v)
             for k, v in values.items() if k in model_names}
    return TrainConfig(**{k: v for k, v in values.items() if k not in model_names},
                       model=dataclasses.replace(toy_model_config(), **model))


# ----------------------------------------------------------------------------- run identity
@functools.cache
def code_version() -> str:
    """Short hash of the code that can change a result (tasks, model, policy, training and its
    data-parallel plumbing, evaluation; docstrings, comments, figures and command lines left
    out), stored in every results record: which code made a number, and whether a stored run
    is still this code's. Computed once per process (the files do not change under a run)."""
    parts = ((toy_env, toy_env.PRESENTATION), (ivm, ()), (ivp, ()), (evaluation, evaluation.PRESENTATION),
             (train_plumbing, ()), (sys.modules[__name__], ("build_parser", "config_from_args", "main")))
    return code_hash([m.__file__ for m, _ in parts], [name for _, skip in parts for name in skip])


def model_settings(config: ivm.IntentVLAConfig) -> dict:
    """A model config as JSON values, less the fields added later that hold their old value
    (``intentvla_mini.FIELDS_ADDED_LATER``): while they do, the runs made before them count."""
    old = ivm.FIELDS_ADDED_LATER
    return {k: v for k, v in config.to_dict().items() if not (k in old and v == old[k])}


def training_fields(cfg: TrainConfig) -> dict:
    """The settings a checkpoint depends on (a resume must use the same ones), as JSON values."""
    skip = {"resume", "eval_only", "out", "threads", "figures", "eval_episodes",
            "history_ablation", "model_samples", "stage_cache"}
    fields = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in skip}
    fields["model"] = {k: v for k, v in model_settings(cfg.model).items() if k not in ("variant", "device")}
    return json.loads(json.dumps(fields))


def run_fingerprint(cfg: TrainConfig) -> dict:
    """The settings that make a run folder's numbers: the training settings except the list of
    policies (each policy has a folder of its own)."""
    fields = training_fields(cfg)
    fields.pop("policies")
    return fields


def write_run_record(cfg: TrainConfig, finished: bool) -> None:
    """``<out>/run.json``: this run's settings (``run_fingerprint``) and whether it finished."""
    write_record(cfg.out, run_fingerprint(cfg), finished)


def run_folder_mismatch(cfg: TrainConfig, require_finished: bool = True) -> str:
    """Why ``cfg.out`` is not (or cannot become) a run of ``cfg``'s settings ('' if it is):
    the one check behind --resume, --eval-only, a fresh run into a used folder and the
    notebooks' stored runs (``train_plumbing.record_mismatch``)."""
    return record_mismatch(cfg.out, run_fingerprint(cfg), require_finished)


# ----------------------------------------------------------------------------- data
def load_demos(task_ids: list[str], cfg: TrainConfig) -> dict[str, toy_env.Demos]:
    """Expert demos per task, cached under the project's demos_cache/ (re-made when the task code
    changes)."""
    out, size = {}, cfg.model.image_size
    for task_id in task_ids:
        name, lag = toy_env.TASKS[task_id].name, cfg.task_cue_lag(task_id)
        path = os.path.join(DEMOS_CACHE, f"{name}-n{cfg.n_demos}-s{cfg.seed}-{size}px-p{cfg.demo_perturb}"
                            + (f"-lag{lag}" if lag != 1 else "") + ".npz")
        out[task_id] = toy_env.collect_demos(task_id, cfg.n_demos, cfg.seed, size, path=path,
                                             perturb=cfg.demo_perturb, cue_lag=lag)
    return out


def concat_demos(demos: dict[str, toy_env.Demos]) -> dict[str, np.ndarray]:
    """All tasks' frames in one table (episode ids made unique) for statistics and the
    geometry pretrainings."""
    parts, offset = [], 0
    for d in demos.values():
        parts.append(dict(images=d.images, geometry=d.geometry, proprio=d.proprio,
                          actions=d.actions, step=d.step, episode=d.episode + offset))
        offset += d.n_episodes
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _has(table, key: str) -> bool:
    return key in table if isinstance(table, dict) else hasattr(table, key)


def normalization_from_demos(proprio, actions) -> dict[str, list[float]]:
    """Statistics from demo arrays (N, P) and (N, d_a) for ``IntentVLAPolicy.set_normalization``:
    proprio mean/std, action min/max per dimension. Proprio is standardised; actions are mapped
    min..max -> -1..1 (GR00T's)."""
    proprio, actions = np.asarray(proprio, np.float64), np.asarray(actions, np.float64)
    for name, arr in (("proprio", proprio), ("actions", actions)):
        if arr.ndim != 2 or len(arr) == 0 or not np.isfinite(arr).all():
            raise ValueError(f"{name}: got shape {arr.shape} (or NaN/inf); accepted: "
                             "a non-empty finite (N, dim) array")
    std = proprio.std(0)
    lo, hi = actions.min(0), actions.max(0)
    flat = hi - lo < 1e-6  # a constant action dimension: widen so the map stays defined
    lo, hi = np.where(flat, lo - 1, lo), np.where(flat, hi + 1, hi)
    return {"proprio_mean": proprio.mean(0).tolist(), "proprio_std": np.maximum(std, 1e-3).tolist(),
            "action_min": lo.tolist(), "action_max": hi.tolist()}


@torch.no_grad()
def history_frame_tokens(policy: ivp.IntentVLAPolicy, frames, batch_size: int = 512) -> torch.Tensor:
    """Per-frame tokens (N, 5, d_h) of g_phi's per-frame stage, for caching: with a frozen
    encoder, compute them once per dataset frame and pass windows of them as
    batch['history_tokens']. frames: uint8 (N,S,S,3) or float (N,3,S,S)."""
    enc = policy.model.history_encoder
    if enc is None or not ivm.is_per_frame(enc):
        raise ivm.bad_value("history_encoder", f"{policy.config.variant}/{policy.config.history_encoder}",
                            "an intent or memory policy whose g_phi has per-frame tokens (encode_frames, mix)")
    frames = policy.prepare_images(frames, "frames")
    with policy.autocast():
        return torch.cat([enc.encode_frames(frames[i: i + batch_size]).float()
                          for i in range(0, len(frames), batch_size)])


@torch.no_grad()
def context_memory_entries(policy: ivp.IntentVLAPolicy, images, proprio, instruction_ids,
                           batch_size: int = 512) -> torch.Tensor:
    """Bank entries (N, 5, d) of q_psi for frames (N,...), proprio (N, P) in env units and
    instruction_ids (N, T), by the current weights in eval mode (``IntentVLA.memory_entry``):
    a memory policy with memory_entries='context' trains on banks of these, rebuilt as q_psi
    trains (``DemoBatches.refresh_memory``)."""
    cfg = policy.config
    if cfg.variant != "memory" or cfg.memory_entries != "context":
        raise ivm.bad_value("memory_entries", f"{cfg.variant}/{cfg.memory_entries}",
                            "a memory policy with memory_entries='context'")
    frames = policy.prepare_images(images, "frames")
    proprio = ivp.check_finite(proprio, "proprio", (len(frames), cfg.proprio_dim)).to(policy.device)
    proprio = policy.normalize_proprio(proprio)
    ids = torch.as_tensor(instruction_ids, dtype=torch.long, device=policy.device)
    was_training = policy.training
    policy.eval()
    try:
        with policy.autocast():
            return torch.cat([policy.model.memory_entry(frames[i: i + batch_size], ids[i: i + batch_size],
                                                        proprio[i: i + batch_size])
                              for i in range(0, len(frames), batch_size)])
    finally:
        policy.train(was_training)


class DemoBatches:
    """Demo tables (one per task) as the batches ``IntentVLAPolicy.compute_loss`` takes.

    Every table is converted once (images to float, the frozen history encoder's per-frame
    tokens cached, memory banks precomputed) and indexed by rows of all tables together. The
    last 10% of each table's episodes are held out. ``sample`` draws a balanced batch:
    batch_size / n_tables rows of each table's training episodes.

        data = DemoBatches(policy, [demos_a, demos_b], batch_size=64)   # after pretraining
        batch = data.sample(generator)      # image, proprio, actions (B,H,d_a), instruction_ids,
                                            # intent, and the variant's history inputs
        held = data.held_out()
    A table is a ``toy_env.Demos`` or a dict with its arrays and "instruction". The oracle's
    "intent" column is the table's "destination" where it has one (the toy demos: the place the
    object goes next, which the frame can ground), else its "intent".
    """

    def __init__(self, policy: ivp.IntentVLAPolicy, tables: list, batch_size: int):
        cfg = self.config = policy.config
        enc = policy.model.history_encoder
        cache = enc is not None and cfg.freeze_history_encoder and ivm.is_per_frame(enc)
        if cache and int(getattr(enc, "pretrain_steps", 1)) == 0:
            warnings.warn("the history encoder is frozen but was never pretrained; "
                          "call pretrain_history_encoder first")
        cols: dict[str, list] = {k: [] for k in ("images", "proprio", "actions", "intent", "instruction_ids",
                                                 "episode", "step", "tokens")}
        self.train_rows, self.held_rows = [], []
        rows = episodes = 0
        for d in tables:
            images = policy.prepare_images(d["images"], "demos['images']")
            n = len(images)
            episode = np.asarray(d["episode"]).reshape(-1)
            instruction = str(d["instruction"])
            unknown = policy.unknown_words(instruction)
            if unknown:
                raise ValueError(f"demos['instruction']={instruction!r} has words {unknown} outside the "
                                 f"vocabulary; accepted: words of config.instructions {list(cfg.instructions)}")
            cols["images"].append(images)
            cols["proprio"].append(ivp.check_finite(d["proprio"], "demos['proprio']", (n, cfg.proprio_dim)))
            cols["actions"].append(ivp.check_finite(d["actions"], "demos['actions']", (n, cfg.action_dim)))
            oracle_ids = d["destination"] if _has(d, "destination") else d["intent"]
            cols["intent"].append(torch.as_tensor(np.asarray(oracle_ids), dtype=torch.long))
            cols["instruction_ids"].append(policy.tokenize([instruction]).expand(n, -1))
            cols["episode"].append(episode + episodes)
            cols["step"].append(np.asarray(d["step"]).reshape(-1))
            if cache:  # once per dataset frame: training then runs only g_phi's cross-frame stage
                cols["tokens"].append(history_frame_tokens(policy, images))
            n_episodes = int(episode.max()) + 1
            n_held = max(1, n_episodes // 10)
            self.train_rows.append(torch.from_numpy(np.flatnonzero(episode < n_episodes - n_held) + rows))
            held = torch.from_numpy(np.flatnonzero(episode >= n_episodes - n_held) + rows)
            self.held_rows.append(held[:: max(1, len(held) // 256)])
            rows, episodes = rows + n, episodes + n_episodes
        self.images, self.proprio, self.actions, self.intent, self.instruction_ids = (
            torch.cat(cols[k]) for k in ("images", "proprio", "actions", "intent", "instruction_ids"))
        self.episode, self.step = np.concatenate(cols["episode"]), np.concatenate(cols["step"])
        self.frame_tokens = torch.cat(cols["tokens"]) if cache else None
        self.chunk_idx = torch.from_numpy(ivm.chunk_indices(self.episode, self.step, cfg.chunk_size))
        window = cfg.variant_window()
        self.hist_idx = None if window is None else torch.from_numpy(ivm.history_indices(self.episode, self.step, window))
        self.memory = None
        if cfg.variant == "memory":
            self.refresh_memory(policy)
        self.per_task = max(1, batch_size // len(tables))

    def refresh_memory(self, policy: ivp.IntentVLAPolicy) -> None:
        """(Re)build every row's memory bank (``ivm.build_memory_banks``). With g_phi's entries
        (memory_entries='history') they are fixed; with q_psi's own ('context') they follow
        q_psi as it trains, so ``train_policy`` rebuilds the banks every ``eval_every`` steps.
        Toy departure: between rebuilds the banks hold entries of a q_psi up to that many steps
        old (a bank recomputed per sample would cost a q_psi pass per bank slot)."""
        cfg = self.config
        entries = (self.frame_tokens if cfg.memory_entries == "history"
                   else context_memory_entries(policy, self.images, self.proprio, self.instruction_ids))
        self.memory = ivm.build_memory_banks(entries, self.episode, self.step, cfg.memory_length)

    def __len__(self) -> int:
        return len(self.images)

    def batch(self, rows: torch.Tensor) -> dict:
        """The batch of dataset rows ``rows`` (indices over all tables)."""
        rows = torch.as_tensor(rows, dtype=torch.long)
        batch = {"image": self.images[rows], "proprio": self.proprio[rows],
                 "actions": self.actions[self.chunk_idx[rows]],  # tau_t = a_t .. a_{t+H-1}
                 "instruction_ids": self.instruction_ids[rows], "intent": self.intent[rows]}
        if self.hist_idx is not None:  # h_t^K, by the window rule
            window = self.hist_idx[rows]
            if self.config.variant in ivm.HISTORY_VARIANTS and self.frame_tokens is not None:
                batch["history_tokens"] = self.frame_tokens[window]
            else:
                batch["history_images"] = self.images[window]
        if self.memory is not None:
            tokens, age, empty = self.memory
            batch.update(memory_tokens=tokens[rows], memory_age=age[rows], memory_mask=empty[rows])
        return batch

    def sample(self, gen: torch.Generator) -> dict:
        """A balanced training batch: per_task random training rows of each table."""
        picks = [rows[torch.randint(len(rows), (self.per_task,), generator=gen)] for rows in self.train_rows]
        return self.batch(torch.cat(picks))

    def held_out(self) -> dict:
        return self.batch(torch.cat(self.held_rows))


# ----------------------------------------------------------------------------- geometry pretraining
def make_optimizer(params, lr: float, weight_decay: float = 0.0) -> torch.optim.Optimizer:
    """AdamW over the trainable parameters, fused where torch supports it (faster on CPU)."""
    params = [p for p in params if p.requires_grad]
    try:
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)


def _pretraining_inputs(frames, geometry, cfg: ivm.IntentVLAConfig, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Both geometry pretrainings' inputs: frames as float (N,3,S,S) and the (N, G) geometry
    checked and standardised per column."""
    frames = ivp.prepare_images(frames, cfg.image_size, "frames").to(device)
    geo = torch.as_tensor(np.asarray(geometry), dtype=torch.float32, device=device)
    if geo.shape != (len(frames), cfg.geometry_dim) or not bool(torch.isfinite(geo).all()):
        raise ValueError(f"geometry: got shape {tuple(geo.shape)}; accepted: finite ({len(frames)}, {cfg.geometry_dim})")
    return frames, (geo - geo.mean(0)) / geo.std(0).clamp_min(1e-3)


def pretrain_context_encoder(policy: ivp.IntentVLAPolicy, frames, geometry, steps: int = 600,
                             batch: int = 64, lr: float = 2e-3, seed: int = 0) -> dict:
    """Teach q_psi where things are before the policy is trained (any variant).

    Toy stand-in for the VLM's own pretraining: the paper fine-tunes Qwen3-VL, which already
    localises objects; a small CNN from scratch does not, and a policy that cannot place the
    block within two pixels fails at the grasp whatever its history tells it. So q_psi first
    regresses each single frame's geometry vector (agent, object, place centres, gripper
    state; no intent, no phase) from the mean of its image and keypoint tokens through a
    throw-away linear head. Text is the default instruction, proprio is zero (the image must
    carry the positions). Targets are standardised; the loss is MSE. The learning rate decays
    from ``lr`` to 10% on a cosine: with 300 constant-rate steps the place centres were still
    0.11 table units off on average (2.6 px), and the trained policies set the block down that
    far from a pad's centre, often outside it; 600 decayed steps at twice the rate bring it to
    0.04 (the failed-episode traces and the measurements: docs/results.md).

    Returns {"loss": [...], "seconds": wall time}."""
    enc, cfg, device = policy.model.context_encoder, policy.config, policy.device
    frames, geo_n = _pretraining_inputs(frames, geometry, cfg, device)
    head = torch.nn.Linear(cfg.d_model, cfg.geometry_dim).to(device)
    n_image = enc.tokens_per_frame
    gen = torch.Generator().manual_seed(seed)
    trainable = [p.requires_grad for p in enc.parameters()]
    enc.requires_grad_(True)  # also when q_psi is to stay frozen afterwards
    opt = make_optimizer(list(enc.parameters()) + list(head.parameters()), lr)
    text = policy.tokenize([policy.instruction]).expand(batch, -1)
    proprio = torch.zeros(batch, cfg.proprio_dim, device=device)
    out, t0 = {"loss": []}, time.time()
    for i in range(steps):
        for group in opt.param_groups:
            group["lr"] = lr * (0.1 + 0.45 * (1 + math.cos(math.pi * i / steps)))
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


def cue_marker_targets(frames: torch.Tensor) -> torch.Tensor:
    """What each frame itself shows of a transient cue, g_phi's optional pretraining target
    (config.history_cue_target): [shows, x, y], x and y the centre of the cue-coloured pixels
    in [-1, 1] image coordinates (0, 0 where none shows).

    Read from the pixels, so it is frame content and never the intent label: on the toy table
    only the cue marker has the cue's colour (toy_env.CUE_RGB); a pixel counts when each
    channel is within 40/255 of it (anti-aliased edge pixels drawn less than ~80% do not).
    frames: float (N, 3, S, S) in [0, 1]. Returns (N, 3)."""
    cue = torch.as_tensor(toy_env.CUE_RGB / 255.0, dtype=frames.dtype, device=frames.device)
    mask = ((frames - cue[:, None, None]).abs().amax(1) < 40 / 255).float()  # (N, S, S)
    count = mask.sum((1, 2))
    coord = torch.linspace(-1.0, 1.0, frames.shape[-1], device=frames.device)
    x = (mask.sum(1) * coord).sum(1) / count.clamp_min(1)  # columns
    y = (mask.sum(2) * coord).sum(1) / count.clamp_min(1)  # rows
    return torch.stack([(count > 0).float(), x, y], 1)


def pretrain_history_encoder(policy_or_encoder, frames, geometry, episode, step, frame_steps: int = 400,
                             window_steps: int = 300, frame_batch: int = 128, window_batch: int = 64,
                             lr: float = 1e-3, seed: int = 0) -> dict:
    """Teach g_phi geometry from frames alone, then leave it frozen (if the config says so).

    The paper's VGGT is pretrained on multi-view geometry and frozen; in miniature, without
    intent labels, in two phases so that it costs seconds on a CPU:
      1. per-frame stage on single frames: the camera token of a frame regresses its geometry
         vector (agent, object, place centres, gripper state) through the camera head;
      2. cross-frame stage on windows drawn with the encoder's window rule, the per-frame
         tokens computed once for all frames (as training will cache them): each frame's
         camera token again regresses its geometry, its four registers the change from the
         previous window frame (zero for the first).
    Targets are standardised; losses are MSE (phase 2: camera + registers). With
    config.history_cue_target the camera token also regresses its frame's cue marker
    (``cue_marker_targets``) in both phases, on tasks where some frame shows one.

    frames: uint8 (N,S,S,3) or float (N,3,S,S); episode, step: (N,) as in the demos.
    Returns {"frame_loss": [...], "window_loss": [...], "seconds": wall time}.
    """
    enc = policy_or_encoder
    if isinstance(enc, ivp.IntentVLAPolicy):
        enc = enc.model.history_encoder
    if not isinstance(enc, ivm.HistoryEncoder):
        raise ValueError(f"pretrain_history_encoder: got {type(policy_or_encoder).__name__}; accepted: "
                         "an IntentVLAPolicy with a history encoder (intent, memory) or a HistoryEncoder")
    cfg = enc.config
    device = next(enc.parameters()).device
    frames, geo_n = _pretraining_inputs(frames, geometry, cfg, device)
    window = torch.from_numpy(ivm.history_indices(episode, step, cfg.encoder_window())).to(device)
    k = window.shape[1]
    prev = torch.cat([window[:, :1], window[:, :-1]], 1)  # the previous window frame (itself first)
    delta = geo_n[window] - geo_n[prev]
    delta = delta / delta.flatten(0, 1).std(0).clamp_min(1e-3)
    gen = torch.Generator().manual_seed(seed)
    out, t0 = {"frame_loss": [], "window_loss": []}, time.time()
    cue = cue_marker_targets(frames) if enc.cue_head is not None else None
    if cue is not None and bool(cue[:, 0].any()):  # standardised as the geometry
        cue = (cue - cue.mean(0)) / cue.std(0).clamp_min(1e-3)
    else:  # no head, or a task without a transient cue: the geometry targets alone
        cue = None

    def with_cue(loss, camera_tokens, rows):
        return loss if cue is None else loss + F.mse_loss(enc.cue_head(camera_tokens), cue[rows])

    def fit(n_steps, batch, loss_fn, name):
        opt = make_optimizer(enc.parameters(), lr)
        for _ in range(n_steps):
            loss = loss_fn(torch.randint(len(frames), (batch,), generator=gen).to(device))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            out[name].append(loss.item())

    enc.requires_grad_(True)
    try:
        def frame_loss(rows):
            camera = enc.encode_frames(frames[rows])[:, 0]
            return with_cue(F.mse_loss(enc.camera_head(camera), geo_n[rows]), camera, rows)

        fit(frame_steps, frame_batch, frame_loss, "frame_loss")
        with torch.no_grad():
            tokens = torch.cat([enc.encode_frames(frames[i: i + 512]) for i in range(0, len(frames), 512)])

        def window_loss(rows):
            u = enc.mix(tokens[window[rows]])
            cam, reg = enc.geometry_predictions(u, k)
            camera = u.view(len(rows), k, ivm.N_SPECIAL, -1)[:, :, 0]
            return with_cue(F.mse_loss(cam, geo_n[window[rows]]) + F.mse_loss(reg, delta[rows]), camera, window[rows])

        fit(window_steps, window_batch, window_loss, "window_loss")
    finally:
        enc.requires_grad_(not cfg.freeze_history_encoder)
    enc.pretrain_steps += frame_steps + window_steps
    out["seconds"] = time.time() - t0
    return out


_PRETRAINED_CONTEXT: dict[str, tuple[dict, float, str]] = {}
# Model fields that choose how a row reads the past, not what a pretraining computes: left out of
# the pretrainings' stage keys so that rows share them (their initial weights are in the key).
READER_FIELDS = ("variant", "n_action_steps", "raw_k", "raw_span", "memory_entries", "use_intent_token",
                 "intent_pool", "history_frame_age")


def _pretraining_settings(config: ivm.IntentVLAConfig, *steps, leave_out=()) -> list:
    fields = {k: v for k, v in model_settings(config).items() if k not in READER_FIELDS
              and not any(k.startswith(p) for p in leave_out)}
    return [*steps, fields]


def stage_key(name: str, module: torch.nn.Module, table: dict, columns, settings) -> str:
    """The key of a pretraining's output: the code that computes it (``code_version``), the
    module's initial weights, its inputs (``columns`` of the demo table) and its settings. Two
    runs with equal keys compute the same weights, so one computes them and both use them.
    The torch thread count is part of it: kernels sum in another order at another count, and
    the weights differ bit for bit (a training at 2 threads must not read a 1-thread stage)."""
    h = hashlib.sha256(json.dumps([name, code_version(), settings, torch.get_num_threads()],
                                  sort_keys=True).encode())
    for k, v in sorted(module.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    for column in columns:
        h.update(np.ascontiguousarray(table[column]).tobytes())
    return h.hexdigest()[:16]


def cached_stage(cfg: TrainConfig, name: str, key: str, compute) -> tuple[dict, float, dict]:
    """``compute()`` -> (state dict, seconds, gradients left on the module's parameters), or what
    a run with the same key stored under ``cfg.stage_cache`` (written atomically; read without
    unpickling code)."""
    if not cfg.stage_cache:
        return compute()
    path = os.path.join(cfg.stage_cache, name, f"{key}.pt")
    if os.path.exists(path):
        stored = torch.load(path, weights_only=True)
        return stored["state"], float(stored["seconds"]), stored["grads"]
    state, seconds, grads = compute()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    atomic_write(path, lambda f: torch.save({"state": state, "seconds": seconds, "grads": grads}, f))
    return state, seconds, grads


def pretrained_context_encoder(cfg: TrainConfig, table: dict) -> tuple[dict, float, str]:
    """q_psi's weights after geometry pretraining, its seconds and its stage key, computed once
    per process and run settings and then shared, so frame-only and IntentVLA-mini start from
    the same perception (and, with a stage cache, once for every run with the same key). Runs
    on a forked RNG: it does not shift the training's random streams."""
    geometry = np.asarray(table["geometry"], np.float64)
    key = json.dumps([training_fields(cfg), geometry.shape, float(geometry.sum())], sort_keys=True)
    if key not in _PRETRAINED_CONTEXT:
        with torch.random.fork_rng():
            torch.manual_seed(cfg.seed)
            donor = ivp.IntentVLAPolicy(cfg.model_config("frame"))

            def compute():
                out = pretrain_context_encoder(donor, table["images"], table["geometry"],
                                               steps=cfg.context_pretrain_steps, seed=cfg.seed)
                print(f"context encoder pretrained on geometry in {out['seconds']:.1f}s "
                      f"({cfg.context_pretrain_steps} steps, loss {out['loss'][0]:.3f} -> "
                      f"{np.mean(out['loss'][-20:]):.3f}); every variant starts from it")
                return donor.model.context_encoder.state_dict(), out["seconds"], {}

            settings = _pretraining_settings(donor.config, cfg.context_pretrain_steps, cfg.seed,
                                             type(donor.model.context_encoder).__name__, leave_out=("history_",))
            key_c = stage_key("context", donor.model.context_encoder, table, ("images", "geometry"), settings)
            _PRETRAINED_CONTEXT[key] = (*cached_stage(cfg, "context", key_c, compute)[:2], key_c)
    return _PRETRAINED_CONTEXT[key]


def pretrain_encoders(policy: ivp.IntentVLAPolicy, variant: str, cfg: TrainConfig, table: dict, log: dict) -> None:
    """The geometry pretrainings a fresh policy starts from: the shared q_psi weights, and for
    a toy g_phi its own pretraining (full-size backbones come pretrained)."""
    if cfg.context_pretrain_steps and isinstance(policy.model.context_encoder, ivm.CurrentContextEncoder):
        weights, log["context_pretrain_seconds"], key = pretrained_context_encoder(cfg, table)
        log["stage_keys"] = {**log.get("stage_keys", {}), "context": key}
        own = policy.model.context_encoder.state_dict()  # raw variants: more frame slots
        policy.model.context_encoder.load_state_dict(
            {k: v for k, v in weights.items() if own[k].shape == v.shape}, strict=False)
    if isinstance(policy.model.history_encoder, ivm.HistoryEncoder):
        enc = policy.model.history_encoder

        def compute():
            t0 = time.time()
            pretrain_history_encoder(policy, table["images"], table["geometry"], table["episode"], table["step"],
                                     seed=cfg.seed, frame_steps=cfg.history_pretrain_frame_steps,
                                     window_steps=cfg.history_pretrain_window_steps)
            print(f"[{variant}] history encoder pretrained on geometry in {time.time() - t0:.1f}s "
                  "(no intent labels), then frozen")
            grads = {n: p.grad for n, p in enc.named_parameters() if p.grad is not None}
            return enc.state_dict(), time.time() - t0, grads

        settings = _pretraining_settings(enc.config, cfg.history_pretrain_frame_steps,
                                         cfg.history_pretrain_window_steps, cfg.seed, type(enc).__name__)
        key = stage_key("history", enc, table, ("images", "geometry", "episode", "step"), settings)
        state, log["pretrain_seconds"], grads = cached_stage(cfg, "history", key, compute)
        enc.load_state_dict(state)  # a no-op where it was just computed
        enc.requires_grad_(not enc.config.freeze_history_encoder)
        # The pretraining leaves its last gradients on g_phi's parameters, and the training's
        # gradient clipping reads every parameter's gradient (a frozen g_phi is in no optimiser
        # and keeps them): a run that reads the stage restores them, so that it trains as one
        # that computed it, bit for bit. Clearing them would change every history row's numbers.
        for n, p in enc.named_parameters():
            p.grad = grads[n].clone() if n in grads else None
        log["stage_keys"] = {**log.get("stage_keys", {}), "history": key}


# ----------------------------------------------------------------------------- training
def lr_factor(progress: float, step: int, cfg: TrainConfig) -> float:
    """Warm-up, constant, then a cosine decay to 10% over the last (1 - decay_start)."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    if progress <= cfg.decay_start:
        return 1.0
    x = min(1.0, (progress - cfg.decay_start) / max(1e-9, 1.0 - cfg.decay_start))
    return 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * x))


@torch.no_grad()
def held_out_loss(policy: ivp.IntentVLAPolicy, batch: dict, seed: int = 1234) -> float:
    """Flow loss on the held-out rows with fixed noise and flow times (comparable over time)."""
    policy.eval()
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        loss = float(policy.compute_loss(batch))
    policy.train()
    return loss


def train_policy(variant: str, cfg: TrainConfig, demos: dict[str, toy_env.Demos],
                 interrupt_at: int | None = None) -> tuple[ivp.IntentVLAPolicy, dict]:
    """Train one multi-task policy of ``variant`` on ``demos``; returns it and its log.

    Checkpoints are written every ``eval_every`` steps, at the end and on Ctrl-C (but for a
    memory bank of q_psi's entries, which is rebuilt every ``eval_every`` steps: there the last
    multiple's is kept); with ``cfg.resume`` training continues from one and ends where an
    uninterrupted run ends.
    Under torchrun every rank builds the same policy, draws the same global batch and one draw
    of flow noise, and trains on its strided share; DDP averages the gradients, so a step is one
    step on the global batch; rank 0 alone writes and logs. ``interrupt_at`` simulates a Ctrl-C
    at that step (for the resume test). Kept as one sequence (set-up, then the step loop) so
    that an optimiser step reads top to bottom; the plumbing around it lives in ``Checkpoint``,
    ``CtrlC``, ``agree_across_ranks`` and ``check_ranks_agree``."""
    run_dir = os.path.join(cfg.out, variant)
    rank, world = distributed()
    seed_everything(cfg.seed)
    table = concat_demos(demos)
    policy = ivp.IntentVLAPolicy(cfg.model_config(variant))
    policy.set_normalization(normalization_from_demos(table["proprio"], table["actions"]))
    opt = make_optimizer(policy.parameters(), cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)  # the batches' random stream
    log = {"step": [], "loss": [], "held_out_loss": [], "gate": [], "lr": [],
           "pretrain_seconds": 0.0, "context_pretrain_seconds": 0.0, "train_seconds": 0.0}
    ckpt = Checkpoint(os.path.join(run_dir, "checkpoint.pt"), training_fields(cfg), cfg.steps, rank, variant)
    step = 0
    if cfg.resume and os.path.exists(ckpt.path):
        log, step = ckpt.restore(policy, opt, gen)
        print(f"[{variant}] resumed from {ckpt.path} at step {step}")
    else:
        pretrain_encoders(policy, variant, cfg, table, log)
    data = DemoBatches(policy, list(demos.values()), cfg.batch_size)
    held = data.held_out()
    counts = policy.parameter_counts()
    print(f"[{variant}] {counts['trainable']:,} trainable / {counts['total']:,} parameters; "
          f"{sum(len(r) for r in data.train_rows):,} training samples of {len(demos)} tasks")
    model = policy
    if world > 1:
        if (data.per_task * len(demos)) % world or policy.config.flow_repeats != 1:
            raise ValueError(f"batch_size={cfg.batch_size}, flow_repeats={policy.config.flow_repeats}; accepted "
                             f"under torchrun: {data.per_task * len(demos)} rows a multiple of {world}, flow_repeats 1")
        model = torch.nn.parallel.DistributedDataParallel(policy)

    # A bank of q_psi's entries follows q_psi as it trains: rebuilt every eval_every steps (DemoBatches)
    banks_follow_q_psi = data.memory is not None and policy.config.memory_entries == "context"
    bar = ProgressBar(cfg.steps, f"[{variant}]") if rank == 0 else None
    t_start, budget = time.time() - log["train_seconds"], cfg.minutes * 60.0
    policy.train()
    with CtrlC() as ctrl_c:
        try:
            while step < cfg.steps:
                elapsed, halt = agree_across_ranks(time.time() - t_start, ctrl_c.pressed, world)
                if budget and elapsed >= budget:
                    print(f"\n[{variant}] time budget of {cfg.minutes} min reached at step {step}")
                    break
                if halt or step == interrupt_at:
                    raise KeyboardInterrupt
                progress = max(step / cfg.steps, elapsed / budget if budget else 0.0)
                for group in opt.param_groups:
                    group["lr"] = cfg.lr * lr_factor(progress, step, cfg)
                batch = data.sample(gen)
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
                grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
                check_finite_step(variant, step, loss.item(), float(grad_norm), cfg.lr, ckpt)
                opt.step()
                step += 1
                log["train_seconds"] = time.time() - t_start
                if step % cfg.eval_every == 0 or step == cfg.steps:
                    log["step"].append(step)
                    log["loss"].append(loss.item())
                    log["held_out_loss"].append(held_out_loss(policy, held) if rank == 0 else float("nan"))
                    log["lr"].append(opt.param_groups[0]["lr"])
                    if variant in ivm.HISTORY_VARIANTS:
                        log["gate"].append(torch.sigmoid(policy.model.fusion.alpha).item())
                    ckpt.save(policy, opt, gen, step, log)
                    if banks_follow_q_psi and step < cfg.steps:
                        data.refresh_memory(policy)
                        held = data.held_out()  # the held-out rows read the rebuilt banks too
                if bar is not None and (step % 10 == 0 or step == cfg.steps):
                    shown = {"loss": loss.item(), **({"held-out": log["held_out_loss"][-1]} if log["held_out_loss"] else {})}
                    bar.update(step, **shown)
        except KeyboardInterrupt:
            if ctrl_c.forced:
                print(f"\n[{variant}] interrupted twice: the last checkpoint is the one written at a "
                      "multiple of --eval-every")
                raise
            if banks_follow_q_psi and step % cfg.eval_every:
                # Its banks hold q_psi's entries as of the last multiple of eval_every; a checkpoint here
                # would resume with banks of today's q_psi, which the uninterrupted run never reads.
                print(f"\n[{variant}] interrupted at step {step}; the last checkpoint (of a multiple of --eval-every, "
                      "where this policy's memory banks are rebuilt, so it resumes exactly) is kept, if there is one "
                      "(continue with --resume)")
                raise
            ckpt.save(policy, opt, gen, step, log)
            print(f"\n[{variant}] interrupted at step {step}; checkpoint saved to {ckpt.path} (continue with --resume)")
            raise
    ckpt.save(policy, opt, gen, step, log)
    check_ranks_agree(policy, variant, world)
    if rank == 0:
        policy.save_pretrained(run_dir)
        write_json(os.path.join(run_dir, "train_log.json"), log)
    return policy, log


# ----------------------------------------------------------------------------- the job
def run(cfg: TrainConfig) -> list[dict]:
    """The whole job for one config: demos, training, evaluation, results and figures."""
    cfg.validate()
    t_job = time.time()
    rank, world = distributed()
    if world > 1 and cfg.eval_only:
        raise ValueError("--eval-only under torchrun; accepted: evaluate in one process")
    if cfg.eval_only and not os.path.isdir(cfg.out):
        raise ValueError(f"--eval-only: {cfg.out} holds no finished run (no such folder); accepted: the "
                         "--out of a finished run")
    if rank == 0:  # before any work: the folder must take the results, and be this run's alone
        check_writable(cfg.out, create=not cfg.eval_only)
    with RunLock(cfg.out) if rank == 0 else contextlib.nullcontext():
        if rank == 0:
            why = run_folder_mismatch(cfg, require_finished=cfg.eval_only)
            if why:
                raise ValueError(why)
            if not cfg.eval_only:
                write_run_record(cfg, finished=False)
        records = _run_in_folder(cfg, rank, world)
        if rank == 0 and not cfg.eval_only:
            write_run_record(cfg, finished=True)
    print(f"wall time of the whole job: {time.time() - t_job:.0f}s; results in {cfg.out}")
    return records


def _run_in_folder(cfg: TrainConfig, rank: int, world: int) -> list[dict]:
    """``run`` inside its locked folder: demos, training, evaluation, results and figures."""
    torch.set_num_threads(cfg.threads or max(1, (os.cpu_count() or 1) // world))
    seed_everything(cfg.seed)
    task_ids = cfg.task_ids()
    if rank:  # rank 0 writes the demo cache first, then the others read it
        dist.barrier()
    demos = {} if cfg.eval_only else load_demos(task_ids, cfg)  # evaluating reads no demos
    if world > 1 and rank == 0:
        dist.barrier()
    if demos:
        print(f"demos: {', '.join(f'{toy_env.TASKS[k].name} {len(d):,} frames' for k, d in demos.items())}")
    policies, logs = {}, {}
    for variant in cfg.variants():
        if cfg.eval_only:
            policies[variant] = ivp.IntentVLAPolicy.from_pretrained(os.path.join(cfg.out, variant))
            log_path = os.path.join(cfg.out, variant, "train_log.json")
            logs[variant] = read_json(log_path) if os.path.exists(log_path) else {"step": [], "train_seconds": float("nan")}
            if not isinstance(logs[variant], dict):
                raise ValueError(f"{log_path}: not a training log; accepted: a JSON object (train_log.json)")
        else:
            policies[variant], logs[variant] = train_policy(variant, cfg, demos)
    if rank:
        return []  # data-parallel training done; rank 0 evaluates
    if not cfg.eval_episodes:  # training only: the policies are saved, nothing is evaluated
        return []
    records = [r for variant, policy in policies.items() for r in evaluation_records(cfg, variant, policy, logs[variant])]
    suffix = "" if cfg.history_ablation == "none" else f"_{cfg.history_ablation}"
    write_json(os.path.join(cfg.out, RESULTS_FILE.replace(".json", f"{suffix}.json")), records)
    print(evaluation.format_table(records))
    if cfg.figures:
        files = evaluation.plot_results(records, logs if not cfg.eval_only else {}, cfg.out, suffix)
        for task_id in task_ids:
            files.append(evaluation.plot_rollouts(policies, task_id, toy_env.episode_seeds(cfg.seed, 1, "eval")[0],
                                                  cfg.out, cfg.model_samples, cfg.history_ablation, suffix,
                                                  cue_lag=cfg.task_cue_lag(task_id)))
        print("figures: " + ", ".join(files))
    return records


def evaluation_records(cfg: TrainConfig, variant: str, policy: ivp.IntentVLAPolicy, log: dict) -> list[dict]:
    """The closed-loop evaluation of one trained policy on each of the run's tasks, as results
    records (the metrics, the training's seconds, the seed, the code version and the config)."""
    print(f"[{variant}] closed-loop evaluation ({cfg.eval_episodes} episodes per task, "
          f"history ablation: {cfg.history_ablation})")
    records = []
    for task_id in cfg.task_ids():
        result = evaluation.evaluate(policy, task_id, cfg.seed, cfg.eval_episodes, cfg.model_samples,
                                     cfg.history_ablation, cue_lag=cfg.task_cue_lag(task_id))
        records.append({"policy": variant, **result, "train_seconds": log.get("train_seconds", float("nan")),
                        "seed": cfg.seed, "history_ablation": cfg.history_ablation, "code_version": code_version(),
                        "config": {"train": dataclasses.asdict(cfg), "model": policy.config.to_dict()}})
    return records


def main(argv=None) -> None:
    """The command line: a bad flag or folder ends with one line ``error: ...`` and exit 2.
    The default --out lies under the project's runs/, whatever the current folder; a fresh
    run (no --resume) into a folder that holds an unfinished run of its own settings is
    refused, so that run's checkpoints are not overwritten."""
    import cli_checks

    def train(argv):
        parser = build_parser()
        args = parser.parse_args(argv)
        if args.out == parser.get_default("out"):
            args.out = cli_checks.project_path(args.out)
        if int(os.environ.get("RANK", "0")):
            sys.stdout = open(os.devnull, "w")  # under torchrun only rank 0 reports
        try:
            cfg = config_from_args(args)
            if not (cfg.resume or cfg.eval_only or int(os.environ.get("RANK", "0"))):
                cfg.validate()
                kept = [os.path.join(cfg.out, v, "checkpoint.pt") for v in cfg.variants()]
                kept = [p for p in kept if os.path.exists(p)]
                record = os.path.join(cfg.out, train_plumbing.RUN_FILE)
                if (kept and os.path.exists(record) and not RunLock(cfg.out).busy()
                        and not run_folder_mismatch(cfg, require_finished=False)
                        and run_folder_mismatch(cfg, require_finished=True)):
                    raise cli_checks.UsageError(
                        f"--out {cfg.out} holds an unfinished run of these settings, with checkpoints "
                        f"({', '.join(kept)}); accepted: --resume to continue it, another --out, or remove "
                        "the folder to start over")
            run(cfg)
        finally:
            if dist.is_initialized():
                dist.destroy_process_group()

    cli_checks.command(train)(argv)


if __name__ == "__main__":
    main()

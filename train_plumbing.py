"""The plumbing around the training loop, fenced off from the algorithm.

What lives here: data-parallel set-up (``distributed``, ``agree_across_ranks``,
``check_ranks_agree``), checkpoints (``Checkpoint``, ``load_checkpoint``: atomic, checksummed,
checked against the run's settings, variant and step range), Ctrl-C at a step boundary
(``CtrlC``), the divergence check (``check_finite_step``, ``TrainingDiverged``) and the run
record of a run folder (``write_record``, ``record_mismatch``). What does not: the training
step itself and what the settings are (``train_toy.py``). Imports no other project module but
``run_utils``.
"""
from __future__ import annotations

import json
import math
import os
import signal
import threading

import torch
import torch.distributed as dist

from run_utils import atomic_write, load_tensors, read_json, write_json

RUN_FILE = "run.json"  # a run folder's settings, and whether the run finished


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


def write_record(folder: str, settings: dict, finished: bool) -> None:
    """``<folder>/run.json``: the settings a run folder's numbers come from, and whether it finished."""
    write_json(os.path.join(folder, RUN_FILE), {"settings": settings, "finished": finished})


def record_mismatch(folder: str, settings: dict, require_finished: bool = True) -> str:
    """Why ``folder`` is not (or cannot become) a run made with ``settings`` ('' if it is). A
    folder without a run record is free unless a finished run is required."""
    path = os.path.join(folder, RUN_FILE)
    if not os.path.exists(path):
        return f"{folder} holds no finished run ({path} is missing)" if require_finished else ""
    record = read_json(path)
    if not isinstance(record, dict) or not isinstance(record.get("settings"), dict):
        raise ValueError(f"{path}: not a run record; accepted: a JSON object with 'settings' and 'finished'")
    changed = settings_diff(record["settings"], settings)
    if changed:
        return (f"{folder} was made with other settings (stored, wanted): {changed}; accepted: the same "
                "settings, or another --out")
    if require_finished and not record.get("finished"):
        return f"{folder} holds an unfinished run (run it to the end, or continue it with --resume)"
    return ""


def settings_diff(saved: dict, now: dict) -> dict:
    """{setting: (saved, now)} for every setting that one side holds otherwise than the other
    (None: that side leaves it out, as ``train_toy.training_fields`` leaves out a field added
    later while it holds its old value); the model's fields are compared one by one (as
    model.<field>), so a diff names the field. The one comparison behind the run record,
    --resume and the notebooks' stored runs."""
    saved, now = _flat(saved), _flat(now)
    return {k: (saved.get(k), now.get(k)) for k in {**saved, **now} if saved.get(k) != now.get(k)}


def _flat(settings: dict) -> dict:
    """Settings with the model's fields beside the run's, as model.<field>."""
    model = settings.get("model") or {}
    return {**{k: v for k, v in settings.items() if k != "model"}, **{f"model.{k}": v for k, v in model.items()}}


class TrainingDiverged(ValueError):
    """A non-finite loss or gradient: training stops at that step, the last good checkpoint kept."""


def load_checkpoint(path: str) -> dict:
    """Read a training checkpoint without unpickling code (weights_only=True); a damaged file
    (zip checksums) is refused."""
    ckpt = load_tensors(path, "checkpoint")
    if not isinstance(ckpt, dict) or not {"model", "optim", "step"} <= set(ckpt):
        raise ValueError(f"{path}: not a train_toy checkpoint; accepted: a dict with the keys model, optim and step")
    return ckpt


class Checkpoint:
    """``<out>/<variant>/checkpoint.pt``: weights, optimiser, step, RNG states, log and the
    training settings, written atomically by rank 0; ``restore`` checks the settings."""

    def __init__(self, path: str, settings: dict, max_step: int, rank: int, variant: str):
        self.path, self.settings, self.max_step, self.rank, self.variant = path, settings, max_step, rank, variant
        self.last_step: int | None = None  # the step of the last checkpoint written

    def save(self, policy, opt, gen, step: int, log: dict) -> None:
        self.last_step = step
        if self.rank:
            return
        state = {"model": policy.state_dict(), "optim": opt.state_dict(), "step": step, "variant": self.variant,
                 "generator": gen.get_state(), "torch_rng": torch.get_rng_state(), "log": log,
                 "train_config": json.dumps(self.settings)}
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        atomic_write(self.path, lambda f: torch.save(state, f))

    def restore(self, policy, opt, gen) -> tuple[dict, int]:
        ckpt = load_checkpoint(self.path)
        if ckpt.get("variant", self.variant) != self.variant:
            raise ValueError(f"{self.path}: a checkpoint of the {ckpt['variant']!r} policy; accepted: one of "
                             f"{self.variant!r} (the folder's own)")
        step = ckpt["step"]
        if not isinstance(step, int) or not 0 <= step <= self.max_step:
            raise ValueError(f"{self.path}: step {step}; accepted: 0 <= step <= {self.max_step} (--steps)")
        saved = json.loads(ckpt.get("train_config", "{}"))
        changed = settings_diff(saved, self.settings)
        if changed:
            raise ValueError(f"{self.path}: --resume with other training settings (saved, now): "
                             f"{changed}; accepted: the settings it was made with")
        policy.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optim"])
        gen.set_state(ckpt["generator"])
        torch.set_rng_state(ckpt["torch_rng"])
        return ckpt["log"], int(ckpt["step"])


class CtrlC:
    """Ctrl-C only raises a flag, read at the top of the next step, so a checkpoint never holds
    weights one update ahead of its step counter; a second Ctrl-C interrupts at once (then
    nothing is saved: the state may be mid-update)."""

    def __init__(self):
        self.pressed, self.forced = False, False

    def __enter__(self) -> "CtrlC":
        self.in_main = threading.current_thread() is threading.main_thread()
        self.previous = signal.signal(signal.SIGINT, self._handle) if self.in_main else None
        return self

    def _handle(self, *_):
        if self.pressed:
            self.forced = True
            raise KeyboardInterrupt
        self.pressed = True

    def __exit__(self, *exc):
        if self.in_main:
            signal.signal(signal.SIGINT, self.previous if self.previous is not None else signal.SIG_DFL)
        return False


def check_finite_step(variant: str, step: int, loss: float, grad_norm: float, lr: float,
                      ckpt: Checkpoint) -> None:
    """Stop at the first non-finite loss or gradient, before the update reaches the weights."""
    if math.isfinite(loss) and math.isfinite(grad_norm):
        return
    what = f"the loss is {loss}" if not math.isfinite(loss) else f"the gradient norm is {grad_norm}"
    kept = (f"the last good checkpoint is {ckpt.path} (step {ckpt.last_step})" if ckpt.last_step is not None
            else "no checkpoint was written yet")
    raise TrainingDiverged(f"[{variant}] step {step + 1}: {what}, not finite; the likely cause: a learning "
                           f"rate too high (--lr {lr:g}; the default is 1e-3); {kept}")


def agree_across_ranks(elapsed: float, halt: bool, world: int) -> tuple[float, bool]:
    """One decision for all data-parallel ranks: the slowest clock, anyone's Ctrl-C."""
    if world == 1:
        return elapsed, halt
    shared = torch.tensor([elapsed, float(halt)], dtype=torch.float64)
    dist.all_reduce(shared, op=dist.ReduceOp.MAX)
    return shared[0].item(), bool(shared[1].item())


def check_ranks_agree(policy: torch.nn.Module, variant: str, world: int) -> None:
    """The ranks must hold the same weights, or the gradients were not shared."""
    if world == 1:
        return
    sums = torch.stack([p.detach().double().sum() for p in policy.parameters()])
    spread = torch.stack([sums, -sums])
    dist.all_reduce(spread, op=dist.ReduceOp.MAX)  # max and -min of every checksum
    if not torch.equal(spread[0], -spread[1]):
        raise RuntimeError(f"[{variant}] the {world} processes ended with different weights")

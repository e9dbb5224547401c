"""Behaviour fingerprints of the suite's stages: a tiny deterministic run of each, hashed bit for bit.

A fingerprint *unit* is one row on one task family. Its run is the suite's job for that row and
family at the smallest sizes (``spec.FAST_SIZES``: 10 demos, 2 steps of each pretraining and
of training, 1 evaluation episode per task), at the tasks' benchmark cue lags, on one torch
thread, seed 0; each stage's output is hashed as it comes out:

    demos    every array of every task's demos
    context  q_psi's weights after its geometry pretraining ('' for a run without it)
    history  g_phi's weights after its geometry pretraining ('' for a row without g_phi)
    train    the trained policy's weights
    eval     every number of the evaluation records but wall times

Two code versions whose digests agree on a unit compute the same numbers for that unit's
stages at those sizes: ``keys.py`` takes that as the proof that a record one made counts for
the other. The file is a script too, run against another code tree in a fresh process
(``--code DIR``; only ``train_toy.run``, ``train_toy.load_demos``, the two pretraining
functions and ``toy_env.collect_demos`` of that tree are called), which is how the records of
an older commit are checked against this code:

    python benchmarks/paper_tables/fingerprint.py --code /path/to/old/tree < units.json

It imports no project module at import time: the tree it measures is the one on ``sys.path``.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import tempfile

FINGERPRINT_SEED = 0
FINGERPRINT_THREADS = 1
SIZES = dict(steps=2, n_demos=10, eval_every=2, eval_episodes=1, model_samples=2, context_pretrain_steps=2,
             history_pretrain_frame_steps=2, history_pretrain_window_steps=2)
# Fields of an evaluation record that are not numbers of the computation (times, provenance).
NOT_RESULTS = ("eval_seconds", "train_seconds", "code_version", "config", "trained_by")


def _digest_arrays(items) -> str:
    """sha256 over (name, dtype, shape, bytes) of each (name, array or tensor), in order."""
    import numpy as np
    h = hashlib.sha256()
    for name, value in items:
        if hasattr(value, "detach"):
            value = value.detach().cpu().contiguous().numpy()
        value = np.ascontiguousarray(value)
        h.update(f"{name}|{value.dtype}|{value.shape}|".encode())
        h.update(value.tobytes())
    return h.hexdigest()[:16]


def _digest_json(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def settings_of(cfg) -> dict:
    """A TrainConfig's settings that can change a number, split by the stage that reads them:
    ``train`` (everything a checkpoint depends on, less r, which training never reads) and
    ``eval`` (episodes, chunks per decision, r, history ablation). The thread count is kept
    apart (``threads``): it changes numbers bit for bit, like another machine would."""
    import train_toy
    train = train_toy.training_fields(cfg)
    train["model"].pop("n_action_steps", None)
    return {"train": train,
            "eval": {"eval_episodes": cfg.eval_episodes, "model_samples": cfg.model_samples,
                     "n_action_steps": cfg.model.n_action_steps, "history_ablation": cfg.history_ablation}}


def unit_config(variant: str, model: dict, family: str, out: str):
    """The TrainConfig of one fingerprint unit (a row's variant and model settings, one family)."""
    import train_toy
    return train_toy.TrainConfig(tasks=family, policies=variant, seed=FINGERPRINT_SEED, cue_lag=0, out=out,
                                 model=dataclasses.replace(train_toy.toy_model_config(), **model),
                                 figures=False, threads=FINGERPRINT_THREADS, **SIZES)


def run_unit(variant: str, model: dict, family: str) -> dict:
    """The stage digests of one unit, from one tiny run in a fresh temporary folder."""
    import contextlib
    import io
    import torch
    import train_toy
    seen: dict[str, str] = {}
    originals = {name: getattr(train_toy, name) for name in
                 ("load_demos", "pretrain_context_encoder", "pretrain_history_encoder")}

    def load_demos(task_ids, cfg):
        demos = originals["load_demos"](task_ids, cfg)
        seen["demos"] = _digest_arrays((f"{t}.{k}", getattr(d, k)) for t, d in demos.items()
                                       for k in ("images", "geometry", "proprio", "actions", "step", "episode"))
        return demos

    def pretrain_context_encoder(policy, *a, **k):
        out = originals["pretrain_context_encoder"](policy, *a, **k)
        seen["context"] = _digest_arrays(sorted(policy.model.context_encoder.state_dict().items()))
        return out

    def pretrain_history_encoder(policy_or_encoder, *a, **k):
        out = originals["pretrain_history_encoder"](policy_or_encoder, *a, **k)
        enc = getattr(getattr(policy_or_encoder, "model", None), "history_encoder", policy_or_encoder)
        seen["history"] = _digest_arrays(sorted(enc.state_dict().items()))
        return out

    with tempfile.TemporaryDirectory(dir=".") as tmp, contextlib.redirect_stdout(io.StringIO()), \
            contextlib.redirect_stderr(io.StringIO()):
        try:
            for name, fn in (("load_demos", load_demos), ("pretrain_context_encoder", pretrain_context_encoder),
                             ("pretrain_history_encoder", pretrain_history_encoder)):
                setattr(train_toy, name, fn)
            getattr(train_toy, "_PRETRAINED_CONTEXT", {}).clear()
            out = os.path.join(tmp, "run")
            records = train_toy.run(unit_config(variant, model, family, out))
            state = torch.load(os.path.join(out, variant, "model.pt"), weights_only=True)
        finally:
            for name, fn in originals.items():
                setattr(train_toy, name, fn)
    seen.setdefault("history", "")
    seen["train"] = _digest_arrays(sorted(state.items()))
    seen["eval"] = _digest_json([{k: v for k, v in r.items() if k not in NOT_RESULTS} for r in records])
    return {k: seen.get(k, "") for k in ("demos", "context", "history", "train", "eval")}


def job_settings(jobs: list[dict]) -> list[dict]:
    """``settings_of`` each job ({row, group, cue_lag, replan, seed, steps, episodes}) as the
    measured tree's own suite resolves it (its ``benchmarks.paper_tables.job_config``)."""
    import argparse as _argparse
    from benchmarks import paper_tables as pt
    out = []
    for j in jobs:
        job = pt.Job(j["row"], j["group"], j["cue_lag"], j["replan"], j["seed"])
        try:
            cfg = pt.job_config(job, j["steps"], j["episodes"], 0)
        except (AttributeError, TypeError):  # the suite before stage keys: job_config(job, args)
            cfg = pt.job_config(job, _argparse.Namespace(runs="", steps=j["steps"], episodes=j["episodes"],
                                                         threads=0, fast=False))
        out.append(settings_of(cfg))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Stage digests of fingerprint units (JSON on stdin: a list of "
                                             "{variant, model, family}), as JSON on stdout.")
    ap.add_argument("--code", default=None, help="the code tree to measure (default: this project)")
    ap.add_argument("--settings", action="store_true",
                    help="print the resolved settings of suite jobs (JSON on stdin) instead of digests")
    args = ap.parse_args(argv)
    root = os.path.abspath(args.code) if args.code else os.path.dirname(os.path.dirname(os.path.dirname(
        os.path.abspath(__file__))))
    sys.path.insert(0, root)
    import torch
    torch.set_num_threads(FINGERPRINT_THREADS)
    units = json.load(sys.stdin)
    scratch = tempfile.mkdtemp(prefix="fingerprint-")
    os.chdir(scratch)  # the measured tree's demo cache (shared by the units) lands here, not in a project
    if args.settings:
        print(json.dumps(job_settings(units)))
        return
    out = []
    for i, u in enumerate(units):
        out.append(run_unit(u["variant"], u["model"], u["family"]))
        print(f"fingerprint {i + 1}/{len(units)}: {u['variant']} {u['model']} on {u['family']}",
              file=sys.stderr, flush=True)
    print(json.dumps(out))
    import shutil
    shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()

"""Plumbing shared by the project's modules, kept apart from the algorithm.

What lives here: ``atomic_write`` (a crash or Ctrl-C never leaves a half-written file),
``write_json`` / ``read_json`` (NaN written as null, a broken file named in the error),
``seed_everything``, ``ProgressBar``, and ``code_hash`` (which code made a number).
What does not: what goes into the files (checkpoints: ``train_toy.py``; weights and configs:
``IntentVLAPolicy.save_pretrained``; results: ``train_toy.run``). This module imports no
other module of the project.
"""
from __future__ import annotations

import ast
import hashlib
import json
import math
import os
import random
import sys
import tempfile
import time
from typing import Callable, Iterable

import numpy as np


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


def nan_to_null(obj):
    """NaN (a metric with no samples) becomes JSON null: strict JSON has no NaN."""
    if isinstance(obj, float) and math.isnan(obj):
        return None
    if isinstance(obj, dict):
        return {k: nan_to_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [nan_to_null(v) for v in obj]
    return obj


def write_json(path: str, obj) -> None:
    """``obj`` as strict, indented JSON at ``path``, written atomically (folders made)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    text = json.dumps(nan_to_null(obj), indent=2, allow_nan=False)
    atomic_write(path, lambda f: f.write(text.encode()))


def read_json(path: str):
    """The JSON value in ``path``; a missing, unreadable or malformed file raises ValueError
    naming it."""
    try:
        with open(path, "rb") as f:
            return json.loads(f.read().decode())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not a readable JSON file ({err})") from err


def seed_everything(seed: int) -> None:
    """One seeding block for python, numpy and torch (envs are seeded per episode)."""
    import torch
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def code_hash(paths: Iterable[str], skip: Iterable[str] = ()) -> str:
    """Short hash of the code in ``paths`` that can change a number: the syntax tree without
    docstrings and comments, and without the top-level functions named in ``skip`` (figures,
    command lines). Editing a docstring, a comment or a plot keeps the hash."""
    skip, digest = set(skip), hashlib.sha256()
    for path in paths:
        with open(path, "rb") as f:
            tree = ast.parse(f.read())
        tree.body = [n for n in tree.body if not (isinstance(n, ast.FunctionDef) and n.name in skip)]
        for node in ast.walk(tree):
            body = getattr(node, "body", None)
            if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
                    and body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                    and isinstance(body[0].value.value, str)):
                node.body = body[1:] or [ast.Pass()]
            if isinstance(node, ast.ClassDef):  # attribute docstrings under dataclass fields
                node.body = [n for n in node.body if not (isinstance(n, ast.Expr) and isinstance(
                    n.value, ast.Constant) and isinstance(n.value.value, str))] or [ast.Pass()]
        digest.update(ast.dump(tree).encode())
    return digest.hexdigest()[:16]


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

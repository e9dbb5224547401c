"""Plumbing shared by the project's modules, kept apart from the algorithm.

What lives here: ``atomic_write`` (a crash or Ctrl-C never leaves a half-written file; the
file gets the user's umask; a killed writer's temporary file is removed by the next write),
``write_json`` / ``read_json`` (NaN written as null, a broken file named in the error),
``check_zip`` and ``load_tensors`` (a damaged checkpoint is refused, and none unpickles code),
``check_writable`` and ``RunLock`` (one run per folder, checked before any work),
``seed_everything``, ``ProgressBar``, and ``code_hash`` (which code made a number).
What does not: what goes into the files (checkpoints: ``train_toy.py``; weights and configs:
``IntentVLAPolicy.save_pretrained``; results: ``train_toy.run``). This module imports no
other module of the project.
"""
from __future__ import annotations

import ast
import contextlib
import hashlib
import json
import math
import os
import random
import sys
import tempfile
import time
import warnings
import zipfile
from typing import Callable, Iterable

import numpy as np


TMP_PREFIX = ".tmp-"  # atomic_write's temporary files: .tmp-<pid>-<random>


def atomic_write(path: str, write: Callable) -> None:
    """Call ``write(f)`` on a temporary file in the folder of ``path``, then rename it over
    ``path``: a crash or Ctrl-C never leaves a half-written file. The temporary file names its
    writer's pid; one left behind by a writer that was killed (kill -9, where no clean-up
    runs) is removed by the next write into that folder."""
    folder = os.path.dirname(os.path.abspath(path))
    remove_stale_tmp(folder)
    fd, tmp = tempfile.mkstemp(prefix=f"{TMP_PREFIX}{os.getpid()}-", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; a shared run must stay readable
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def remove_stale_tmp(folder: str) -> list[str]:
    """Remove the temporary files of ``atomic_write`` in ``folder`` whose writer no longer runs;
    returns their paths."""
    removed = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for name in names:
        pid = name[len(TMP_PREFIX):].split("-", 1)[0]
        if name.startswith(TMP_PREFIX) and pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
            with contextlib.suppress(OSError):
                os.remove(os.path.join(folder, name))
                removed.append(os.path.join(folder, name))
    return removed


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_zip(path: str) -> None:
    """Refuse a damaged zip archive (torch checkpoints are zips): every member's stored CRC-32
    must match its bytes, which torch.load itself never checks."""
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as err:
        raise ValueError(f"{path}: damaged: not a readable zip archive ({err})") from None
    if bad is not None:
        raise ValueError(f"{path}: damaged: the stored checksum (CRC-32) of {bad} does not match its "
                         "bytes; accepted: an intact file (copy it again, or retrain)")


def load_tensors(path: str, what: str):
    """``torch.load`` without unpickling code (weights_only=True), after ``check_zip``; a file
    that is damaged or not torch's raises ValueError saying it is not a readable ``what``."""
    import torch
    check_zip(path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, foreign pickle, ...: all mean "not ours"
        raise ValueError(f"{path}: not a readable {what} ({type(err).__name__}: {err}); accepted: an intact "
                         "file of plain tensors that torch.save wrote") from err


def _probe_write(path: str, write: Callable) -> None:
    atomic_write(path, write)


def check_writable(folder: str, create: bool = True) -> None:
    """Refuse, before any work starts, a folder a run could not write its results into."""
    try:
        if create:
            os.makedirs(folder, exist_ok=True)
        probe = os.path.join(folder, ".write-test")
        _probe_write(probe, lambda f: f.write(b"ok"))
        os.remove(probe)
    except OSError as err:
        raise ValueError(f"{folder}: cannot write there ({err.strerror or err}); accepted: a folder "
                         "this user can write (choose another --out)") from None


LOCK_FILE = ".lock"
_HELD_LOCKS: set[str] = set()  # lock files this process holds


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def process_start(pid: int) -> str:
    """When process ``pid`` started, in clock ticks since boot (``/proc/<pid>/stat``, field 22),
    or '' where that cannot be read: with the pid it names one process, since a pid is reused
    once its process ends."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return ""


class FileLock:
    """An exclusive ``flock`` on ``path`` while the block runs, for a file that several processes
    update (read, merge, write): the system releases it when the holder ends, however it ends.

        with FileLock("results/records.json.lock"):
            ...   # read what is on disk now, merge, write
    """

    def __init__(self, path: str):
        self.path, self._file = path, None

    def __enter__(self) -> "FileLock":
        import fcntl
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        self._file = open(self.path, "a")
        fcntl.flock(self._file, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc) -> bool:
        self._file.close()  # closing the file releases the lock
        return False


class RunLock:
    """A run folder is owned by one run at a time: ``<folder>/.lock`` holds the owner's pid and
    its start time (``process_start``) while the run lasts and is removed when it ends. A
    second run into the folder is refused; the lock of a run that was killed (no live process
    has that pid and start time: gone, or its pid reused by another process) is taken over
    with a warning.

        with RunLock("runs/default"):
            ...   # train, evaluate, write results
    """

    def __init__(self, folder: str):
        self.folder, self.path = folder, os.path.abspath(os.path.join(folder, LOCK_FILE))

    def _read(self) -> tuple[int | None, str]:
        try:
            with open(self.path) as f:
                words = f.read().split()
            return int(words[0]), (words[1] if len(words) > 1 else "")
        except (OSError, ValueError, IndexError):
            return None, ""

    def _owner(self) -> int | None:
        return self._read()[0]

    def _another_live(self, owner: int | None) -> bool:
        """Whether the lock's owner is another process that still runs: its pid is alive and,
        started when the lock says (a reused pid, or a lock without a start time, names no owner)."""
        if owner is None or owner == os.getpid() or not _alive(owner):
            return False
        started = self._read()[1]
        return bool(started) and process_start(owner) == started

    def busy(self) -> int | None:
        """The pid of another live process that holds this folder's lock now; None if none does."""
        owner = self._owner()
        return owner if self._another_live(owner) else None

    def acquire(self) -> "RunLock":
        os.makedirs(self.folder, exist_ok=True)
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
            except FileExistsError:
                owner = self._owner()
                ours = owner == os.getpid() and self.path in _HELD_LOCKS
                if ours or self._another_live(owner):
                    raise ValueError(f"{self.folder} is in use by process {owner} (its lock: {self.path}); "
                                     "accepted: wait for that run to end, or another --out") from None
                warnings.warn(f"{self.path}: taking over the stale lock of process {owner}, which no "
                              "longer runs (a killed run)")
                with contextlib.suppress(FileNotFoundError):
                    os.remove(self.path)
                continue
            with os.fdopen(fd, "w") as f:
                f.write(f"{os.getpid()} {process_start(os.getpid())}\n")
            _HELD_LOCKS.add(self.path)
            return self
        raise ValueError(f"{self.path}: could not take the lock; accepted: a folder no other run is using")

    def release(self) -> None:
        if self.path in _HELD_LOCKS:
            _HELD_LOCKS.discard(self.path)
            if self._owner() == os.getpid():
                with contextlib.suppress(FileNotFoundError):
                    os.remove(self.path)

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> bool:
        self.release()
        return False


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

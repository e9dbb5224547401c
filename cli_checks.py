"""The checks every command line of the project shares: a bad input is refused before any
work, with one line that names the value and what is accepted.

What lives here
    * ``ArgumentParser``: argparse's parser whose errors are one line, ``error: ...``, exit 2.
    * ``type=`` factories that refuse a value at parse time: ``int_range``, ``number``
      (finite floats, e.g. positive ones), ``comma_list`` (named items, no empty or repeated
      one), ``task_list`` (task ids, bare names, families, 'default'), ``cue_lag``.
    * ``check_output``: an output file's folder must be writable and its name must end in an
      accepted format, checked before the work that fills it.
    * ``project_path``: where a default such as runs/ lies, under the project (the folder that
      holds train_toy.py) whatever the current folder.
    * ``run_settings``, ``check_policy_task``: a loaded policy against the task, action size
      and cue lag it is asked to run (by default the ones it was trained on, read from the
      ``run.json`` of its run folder).
    * ``UsageError`` and ``command``: a command's ``main`` ends a user error (``UsageError``,
      or the project's ``ValueError`` naming a bad value) with one line on stderr and exit
      status 2; any other exception, a bug, keeps its traceback.

What does not: the checks of the settings themselves (``train_toy.TrainConfig.validate``, the
model's config, the envs' own arguments), which every caller gets, command line or not.
This module imports the project's other modules only inside the functions that need them.
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
from typing import Callable, Iterable

ROOT = os.path.dirname(os.path.abspath(__file__))
RUN_FILE = "run.json"  # a run folder's settings (train_plumbing.RUN_FILE)
IMAGE_FORMATS = ("png", "pdf", "svg", "jpg")  # figures matplotlib writes
CUE_LAG_MAX = 100


class UsageError(ValueError):
    """A bad input of a command, with a message that names the value and what is accepted."""


def project_path(*parts: str) -> str:
    """``parts`` under the project's folder (the one that holds train_toy.py)."""
    return os.path.join(ROOT, *parts)


# ----------------------------------------------------------------------------- the parser
class ArgumentParser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line (``error: ...``, exit 2), without the
    usage block; ``--help`` still shows it."""

    def error(self, message: str):
        self.exit(2, f"error: {one_line(message)} (see --help)\n")


def one_line(text) -> str:
    return " ".join(str(text).split())


def command(main: Callable) -> Callable:
    """Wrap a command's ``main(argv=None)``: a ``UsageError`` or ``ValueError`` (the project's
    bad-input error; also a parse-time type's refusal raised outside argparse) ends it with ``error: <message>`` on stderr and exit status 2, Ctrl-C
    with exit status 130; every other exception (a bug) propagates with its traceback."""

    @functools.wraps(main)
    def wrapped(argv=None):
        try:
            return main(argv)
        except KeyboardInterrupt:
            sys.exit(130)
        except (ValueError, argparse.ArgumentTypeError) as err:
            print(f"error: {one_line(err)}", file=sys.stderr)
            sys.exit(2)

    return wrapped


# ----------------------------------------------------------------------------- parse-time types
def int_range(lo: int | None = None, hi: int | None = None, what: str = "") -> Callable[[str], int]:
    """An argparse ``type``: an integer in [lo, hi] (either end may be open)."""
    if lo is not None and hi is not None:
        accepted = f"an integer in [{lo}, {hi}]"
    elif lo is not None:
        accepted = f"an integer >= {lo}"
    elif hi is not None:
        accepted = f"an integer <= {hi}"
    else:
        accepted = "an integer"
    accepted += f" ({what})" if what else ""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"{text!r}; accepted: {accepted}") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"{text!r}; accepted: {accepted}")
        return value

    parse.__name__ = "integer"
    return parse


def number(lo: float | None = None, hi: float | None = None, lo_open: bool = False,
           hi_open: bool = False) -> Callable[[str], float]:
    """An argparse ``type``: a finite float between lo and hi (``number(0, lo_open=True)``: > 0)."""
    bounds = []
    if lo is not None:
        bounds.append(f"{'>' if lo_open else '>='} {lo:g}")
    if hi is not None:
        bounds.append(f"{'<' if hi_open else '<='} {hi:g}")
    accepted = "a finite number" + (" " + " and ".join(bounds) if bounds else "")

    def parse(text: str) -> float:
        try:
            value = float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"{text!r}; accepted: {accepted}") from None
        bad = not math.isfinite(value)
        if lo is not None:
            bad = bad or value < lo or (lo_open and value == lo)
        if hi is not None:
            bad = bad or value > hi or (hi_open and value == hi)
        if bad:
            raise argparse.ArgumentTypeError(f"{text!r}; accepted: {accepted}")
        return value

    parse.__name__ = "number"
    return parse


def split_items(text: str) -> list[str]:
    """The comma-separated items of ``text``, stripped; an empty item or list is refused."""
    items = [s.strip() for s in text.split(",")]
    if not text.strip() or any(not s for s in items):
        raise argparse.ArgumentTypeError(f"{text!r} has an empty item; accepted: comma-separated "
                                         "names, none empty")
    repeated = sorted({s for s in items if items.count(s) > 1})
    if repeated:
        raise argparse.ArgumentTypeError(f"{text!r} names {', '.join(repeated)} more than once; "
                                         "accepted: each name once")
    return items


def comma_list(choices: Iterable[str]) -> Callable[[str], str]:
    """An argparse ``type``: comma-separated names out of ``choices``, each once, none empty;
    the value stays the text (as the settings store it)."""
    choices = tuple(choices)

    def parse(text: str) -> str:
        unknown = [s for s in split_items(text) if s not in choices]
        if unknown:
            raise argparse.ArgumentTypeError(f"{', '.join(map(repr, unknown))} in {text!r}; accepted: "
                                             f"comma-separated names out of {', '.join(choices)}")
        return text

    parse.__name__ = "list"
    return parse


def task_list(text: str) -> str:
    """An argparse ``type``: task ids or bare names and families, comma-separated, or 'default'
    alone (train_toy's ``--tasks``); the value stays the text."""
    import toy_env
    names = [n for n in toy_env.TASKS] + [s.name for s in toy_env.TASKS.values()]
    accepted = ("'default' alone, or comma-separated task names (" + ", ".join(s.name for s in toy_env.TASKS.values())
                + ", or their ids) and families (" + ", ".join(toy_env.FAMILIES) + ")")
    items = split_items(text)
    if "default" in items and len(items) > 1:
        raise argparse.ArgumentTypeError(f"{text!r}: 'default' is a whole task list; accepted: {accepted}")
    unknown = [s for s in items if s != "default" and s not in names and s not in toy_env.FAMILIES]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown task {', '.join(map(repr, unknown))}; accepted: {accepted}")
    return text


def task_name(text: str) -> str:
    """An argparse ``type``: one task id or bare name, as its full id."""
    import toy_env
    try:
        return toy_env.resolve_task(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"unknown task {text!r}; accepted: one of "
                                         + ", ".join(s.name for s in toy_env.TASKS.values())
                                         + " (or their ids)") from None


def tasks_or_all(text: str) -> list[str]:
    """An argparse ``type``: 'all', or comma-separated task ids or bare names; the full ids."""
    import toy_env
    if text.strip() == "all":
        return list(toy_env.TASKS)
    return [task_name(t) for t in split_items(text)]


def cue_lag(text: str) -> int:
    """An argparse ``type``: a cue lag, 0 (each task's benchmark lag) or an int in [1, 100]."""
    return int_range(0, CUE_LAG_MAX, "0: each task's benchmark lag; 1: no hold")(text)


# ----------------------------------------------------------------------------- output files
def check_output(path: str, formats: Iterable[str], flag: str = "--out") -> str:
    """Refuse, before any work, an output file that could not be written: a folder, a name
    without one of ``formats`` as its extension, or a folder this user cannot create or write.
    Returns ``path``; its folder exists afterwards."""
    from run_utils import check_writable
    formats = tuple(f.lower().lstrip(".") for f in formats)
    accepted = "a file name ending in " + " or ".join(f".{f}" for f in formats)
    if not path or path.endswith(os.sep) or os.path.isdir(path):
        raise UsageError(f"{flag}={path!r} is a folder; accepted: {accepted}")
    ext = os.path.splitext(path)[1].lower().lstrip(".")
    if ext not in formats:
        raise UsageError(f"{flag}={path!r}: format {ext or '(none)'!r}; accepted: {accepted}")
    folder = os.path.dirname(os.path.abspath(path))
    try:
        check_writable(folder, create=True)
    except ValueError as err:
        raise UsageError(f"{flag}={path!r}: {err}") from None
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise UsageError(f"{flag}={path!r} cannot be overwritten (no write permission); accepted: "
                         "a file this user can write")
    return path


def check_folder(path: str, flag: str, holds: str) -> str:
    """Refuse, before any work, an input folder that does not exist."""
    if not os.path.isdir(path):
        raise UsageError(f"{flag}={path!r} is not a folder; accepted: {holds}")
    return path


# ----------------------------------------------------------------------------- policies
def run_settings(policy_folder: str) -> dict | None:
    """The settings of the run a policy folder belongs to (``<run>/run.json``, the folder above
    the policy's); None when the policy has no run record beside it."""
    path = os.path.join(os.path.dirname(os.path.abspath(policy_folder)), RUN_FILE)
    if not os.path.exists(path):
        return None
    try:
        with open(path, "rb") as f:
            record = json.loads(f.read().decode())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise UsageError(f"{path}: not a readable run record ({err}); accepted: the run.json "
                         "train_toy.py writes") from None
    settings = record.get("settings") if isinstance(record, dict) else None
    if not isinstance(settings, dict):
        raise UsageError(f"{path}: not a run record; accepted: a JSON object with 'settings'")
    return settings


def run_tasks(settings: dict) -> list[str]:
    """The task ids of a run's settings (``train_toy.TrainConfig.task_ids`` of its ``tasks``)."""
    import train_toy
    return train_toy.TrainConfig(tasks=settings["tasks"]).task_ids()


def results_seed(run: str) -> int:
    """The seed of a run folder's results records (``results.json``); a UsageError if they do
    not name one seed."""
    from run_utils import read_json
    path = os.path.join(run, "results.json")
    records = read_json(path) if os.path.exists(path) else None
    seeds = {r.get("seed") for r in records if isinstance(r, dict)} if isinstance(records, list) else set()
    if len(seeds) != 1 or not isinstance(min(seeds), int):
        raise UsageError(f"{run}: neither its run.json nor its results.json names the run's seed "
                         f"(results.json seeds: {sorted(map(str, seeds)) or 'none'}); accepted: --seed")
    return seeds.pop()


def trained_tasks(policy) -> list[str]:
    """The task ids a policy was trained on (its instructions name them)."""
    import toy_env
    return [k for k, s in toy_env.TASKS.items() if s.instruction in policy.config.instructions]


def trained_cue_lag(settings: dict | None, task_id: str) -> int | None:
    """The cue lag a run gave ``task_id`` (its ``cue_lag``; 0 = the task's benchmark lag);
    None without settings."""
    import toy_env
    if not settings or not isinstance(settings.get("cue_lag"), int):
        return None
    return settings["cue_lag"] or toy_env.TASKS[task_id].benchmark_cue_lag


def check_policy_task(policy, task_id: str, cue_lag: int | None, settings: dict | None,
                      allow_untrained: bool = False, flag: str = "--allow-untrained") -> tuple[int, list[str]]:
    """Check a loaded policy against the task it is asked to run and return (the cue lag to
    run at, warnings). Another action size is always refused; a task or cue lag it was not
    trained on is refused unless ``allow_untrained`` (then a warning says so). ``cue_lag``
    None means the one it was trained at (1 if its run folder does not say)."""
    import toy_env
    spec = toy_env.TASKS[task_id]
    trained = trained_tasks(policy)
    names = ", ".join(toy_env.TASKS[k].name for k in trained) or "no task of this project"
    if policy.config.action_dim != spec.action_dim:
        fitting = [toy_env.TASKS[k].name for k in trained] or [
            s.name for s in toy_env.TASKS.values() if s.action_dim == policy.config.action_dim]
        raise UsageError(f"task {spec.name} has {spec.action_dim} action values but this policy was trained "
                         f"for {policy.config.action_dim} (on {names}); accepted: a task of "
                         f"{policy.config.action_dim} action values: {', '.join(fitting)}")
    warnings = []
    if task_id not in trained:
        why = f"this policy was trained on {names}, not on {spec.name}"
        if not allow_untrained:
            raise UsageError(f"{why}; accepted: one of its tasks, or {flag} to run it anyway")
        warnings.append(why)
    lag_trained = trained_cue_lag(settings, task_id) if task_id in trained else None
    lag = cue_lag if cue_lag is not None else (lag_trained or 1)
    if lag_trained is not None and lag != lag_trained:
        why = f"cue lag {lag}: this policy was trained on {spec.name} at cue lag {lag_trained}"
        if not allow_untrained:
            raise UsageError(f"{why}; accepted: {lag_trained} (the default), or {flag} to run it anyway")
        warnings.append(why)
    return lag, warnings


def default_task(settings: dict | None, policy=None, what: str = "") -> str:
    """The task a command runs when ``--task`` is left out: the first task of the policy's run
    (its run.json), else the first it was trained on."""
    if settings and isinstance(settings.get("tasks"), str):
        return run_tasks(settings)[0]
    trained = trained_tasks(policy) if policy is not None else []
    if not trained:
        raise UsageError(f"{what or 'the policy'}: the tasks it was trained on are unknown (no run.json beside "
                         "it); accepted: --task")
    return trained[0]


def load_policy_for_task(folder: str, task_id: str | None, cue_lag: int | None,
                         allow_untrained: bool = False):
    """The policy saved in ``folder``, checked against the task (``task_id``; None: its run's
    first) and the cue lag (0: the task's benchmark lag; None: the one it was trained at) it is
    to run, warnings printed to stderr: returns (policy, task id, cue lag)."""
    import intentvla_policy as ivp
    import toy_env
    settings = run_settings(folder)
    policy = ivp.IntentVLAPolicy.from_pretrained(folder)
    policy.eval()
    task_id = task_id or default_task(settings, policy, folder)
    if cue_lag == 0:
        cue_lag = toy_env.TASKS[task_id].benchmark_cue_lag
    cue_lag, warned = check_policy_task(policy, task_id, cue_lag, settings, allow_untrained)
    for why in warned:
        print(f"warning: {folder}: {why}", file=sys.stderr)
    return policy, task_id, cue_lag

"""Stage keys: what each stored output depends on, hashed, so that equal work is done once and a
change of code re-runs what it changes and nothing else.

A job's work is five stages, each reading the one before:

    demos -> q_psi pretraining -> g_phi pretraining -> training -> evaluation (r, episodes)

Its two stored outputs are the trained policy (a run folder under ``--runs``, named by the
*train key*) and the evaluation records (``records.json``, each carrying its *eval key*):

    train key = H(train settings, threads, library versions, train tokens of its units)
    eval key  = H(eval settings, train key, eval tokens of its units)

*Settings* are the resolved configuration (``fingerprint.settings_of``: every field of the
job's ``TrainConfig`` that changes a number, not the row's name), so a changed row definition
gives another key. Training never reads r: the jobs of the replan table share one training.
The q_psi and g_phi pretrainings are shared inside training by content (``train_toy``'s stage
cache: the key of their inputs, initial weights and settings), so that rows whose pretraining
is the same compute it once.

*Tokens* stand for the code. Source hashes alone would either re-run everything after a
refactor or miss a change, so the code is known by what it computes: each (row, task family)
*unit* has a behaviour fingerprint (``fingerprint.py``: a tiny deterministic run of every
stage, each output hashed bit for bit). A unit's train token hashes its demos, q_psi, g_phi
and training digests; its eval token, the evaluation digest. Hence:

- a refactor that changes no number leaves every digest, every key, and so every stored
  output as it was: nothing re-runs;
- a change of code only one row runs (the memory reader) changes that row's digests only: its
  jobs re-run, every other record keeps counting;
- a change of a shared stage (q_psi's pretraining) changes every unit's train token: every
  job re-runs; a change of evaluation code only re-evaluates the stored policies.

Fingerprints are computed once per *source* (``source_hash``: the syntax trees of every
module that can change a number, docstrings and comments left out) and kept in
``<out>/fingerprints.json``; unchanged sources read them from there, an edited source has its
units fingerprinted (seconds each) before any job runs. The limit of the proof: a change that
alters numbers only at sizes or settings the tiny run does not reach (e.g. only past step 2,
only at cue lag 1) is not seen by it; such a change has to say so by bumping ``KEY_EPOCH``.

Records made before stage keys (seeds 10-12) carry their code version (``code_version``) and
no keys; ``fingerprints.json`` holds that code's digests, measured on its own commit with
``python -m benchmarks.paper_tables --prove COMMIT``, and their keys are computed from them.
Those records kept neither their thread count (1 or 2) nor library versions: a missing
value stands for the job's own.
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import run_utils
import train_toy

from . import fingerprint, spec

KEY_EPOCH = 1  # bump to re-run everything after a change the fingerprints cannot see
LEDGER_FILE = "fingerprints.json"
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def key_of(*parts) -> str:
    """A short key: the sha256 of ``parts`` as JSON."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def config_hash(cfg) -> str:
    """The hash of a job's resolved configuration: its settings (``fingerprint.settings_of``)
    and its thread count."""
    return key_of(fingerprint.settings_of(cfg), cfg.threads)


def versions() -> dict:
    """The versions of the libraries that compute the numbers, and of python."""
    import gymnasium
    import numpy
    import pymunk
    import torch
    return {"python": sys.version.split()[0], "torch": torch.__version__, "numpy": numpy.__version__,
            "pymunk": pymunk.version, "gymnasium": gymnasium.__version__}


def source_hash() -> str:
    """The code whose fingerprints are measured: train_toy's code version (tasks, model,
    training, evaluation), the plumbing it calls (seeding, atomic writes) and the fingerprint
    run itself. The suite's own settings (``spec.job_config``) and key code (this file) are
    not in it: they enter every key directly, so a change there gives other keys without a
    new measurement."""
    return key_of(KEY_EPOCH, train_toy.code_version(), run_utils.code_hash([run_utils.__file__, fingerprint.__file__]))


def unit_name(row: str, family: str) -> str:
    """A unit's name in the ledger: the row's definition (variant and model settings, not its
    name: a changed row is another unit) and the family."""
    return f"{spec.ROWS[row].variant}|{json.dumps(dict(spec.ROWS[row].model), sort_keys=True)}|{family}"


def unit_spec(row: str, family: str) -> dict:
    return {"variant": spec.ROWS[row].variant, "model": dict(spec.ROWS[row].model), "family": family}


class Ledger:
    """``<folder>/fingerprints.json``: {entry: {"versions": ..., "units": {unit: stage digests}}},
    an entry being a source (a ``source_hash`` or, for records made before stage keys,
    ``code:<code version>``) and the hash of the versions it was measured with
    (``Keys.entry``). Written under its own lock and merged with what is on disk."""

    def __init__(self, folder: str):
        self.path = os.path.join(folder, LEDGER_FILE)

    def read(self) -> dict:
        if not os.path.exists(self.path):
            return {}
        data = run_utils.read_json(self.path)
        if not isinstance(data, dict) or not all(isinstance(v, dict) and isinstance(v.get("units"), dict)
                                                 for v in data.values()):
            raise ValueError(f"{self.path}: not a fingerprint ledger; accepted: a JSON object "
                             "{source: {'versions': ..., 'units': {unit: digests}}}")
        return data

    def add(self, source: str, units: dict, lib_versions: dict) -> None:
        with run_utils.FileLock(self.path + ".lock"):
            data = self.read()
            entry = data.setdefault(source, {"versions": lib_versions, "units": {}})
            entry["units"].update(units)
            run_utils.write_json(self.path, data)


def measure(units: list[tuple[str, str]], code: str | None = None) -> dict:
    """Stage digests of ``units`` ((row, family) pairs), measured in a fresh process on the code
    tree ``code`` (default: this project)."""
    if not units:
        return {}
    print(f"fingerprinting {len(units)} stage unit(s) of {code or 'this code'} (a tiny run each)", flush=True)
    digests = _in_tree(code or ROOT, [], [unit_spec(row, family) for row, family in units])
    return dict(zip((unit_name(*u) for u in units), digests))


def job_units(job: spec.Job) -> list[tuple[str, str]]:
    return [(job.row, family) for family in spec.group_families(job.group)]


# Every ledger's fingerprints are also kept here, so that another results folder on this
# machine (a test's, a --fast run's) does not measure the same code again.
MACHINE_LEDGER = os.path.join(ROOT, "runs")


class Keys:
    """The keys of the suite's jobs under this code (fingerprints measured on demand, once per
    source and library versions, into the ledger of ``out``). A ledger entry is named by the
    source and the versions it was measured with (``entry``): other versions, other entry."""

    def __init__(self, out: str):
        self.ledger, self.machine = Ledger(out), Ledger(MACHINE_LEDGER)
        self.versions = versions()
        self.source = source_hash()
        self.known = self.ledger.read()

    def entry(self, source: str) -> str:
        return f"{source}|{key_of(self.versions)}"

    def ensure(self, jobs) -> None:
        """Fingerprint the units of ``jobs`` that the ledger lacks for this source (taken from
        this machine's ledger where it has them)."""
        name = self.entry(self.source)
        have = self.known.get(name, {}).get("units", {})
        need = list(dict.fromkeys(u for job in jobs for u in job_units(job) if unit_name(*u) not in have))
        if need:
            kept = self.machine.read().get(name, {}).get("units", {})
            found = {unit_name(*u): kept[unit_name(*u)] for u in need if unit_name(*u) in kept}
            found.update(measure([u for u in need if unit_name(*u) not in kept]))
            self.ledger.add(name, found, self.versions)
            self.machine.add(name, found, self.versions)
        self.known = self.ledger.read()

    def digests(self, source: str, job: spec.Job) -> list[dict] | None:
        units = self.known.get(self.entry(source), {}).get("units", {})
        found = [units.get(unit_name(*u)) for u in job_units(job)]
        return None if any(d is None for d in found) else found

    def train_key(self, job: spec.Job, cfg, source: str | None = None) -> str | None:
        """The train key of ``job`` (its ``cfg``) under ``source``'s digests (default: this code's);
        None where the ledger has none."""
        digests = self.digests(source or self.source, job)
        if digests is None:
            return None
        tokens = [[d["demos"], d["context"], d["history"], d["train"]] for d in digests]
        return key_of("train", fingerprint.settings_of(cfg)["train"], cfg.threads, self.versions, tokens)

    def eval_key(self, job: spec.Job, cfg, train_key: str | None, source: str | None = None) -> str | None:
        digests = self.digests(source or self.source, job)
        if digests is None or train_key is None:
            return None
        return key_of("eval", fingerprint.settings_of(cfg)["eval"], train_key, [d["eval"] for d in digests])

    def record_key(self, record: dict, job: spec.Job, cfg) -> str | None:
        """The eval key a stored record was made under: its own, or for a record made before stage
        keys, the one its code version's digests give (``code:<version>`` in the ledger), with
        the job's thread count and this machine's versions where it kept none."""
        if "eval_key" in record:
            return record["eval_key"]
        source = f"code:{record.get('code_version')}"
        return self.eval_key(job, cfg, self.train_key(job, cfg, source), source)


def _in_tree(tree: str, args: list[str], payload) -> list:
    """Run fingerprint.py on the code tree ``tree`` (a fresh process) and return its JSON answer."""
    cmd = [sys.executable, os.path.join(os.path.dirname(os.path.abspath(__file__)), "fingerprint.py"), "--code", tree]
    done = subprocess.run(cmd + args, input=json.dumps(payload), capture_output=True, text=True, cwd=tree,
                          env={**os.environ, "PYTHONPATH": tree})
    if done.returncode:
        raise RuntimeError(f"fingerprint.py {' '.join(args)} failed on {tree}:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def prove(commit: str, out: str, jobs, steps: int, episodes: int) -> dict:
    """Check that the code of ``commit`` computes what this code computes for ``jobs``: in a git
    worktree of it (made and removed here), measure its stage digests for the jobs' units
    (stored in the ledger under its code version) and resolve its job settings, and compare
    both with this code's. Returns {unit or job: [what differs]}; empty: the records that code
    made for these jobs count for this code."""
    import tempfile
    keys = Keys(out)
    keys.ensure(jobs)
    units = list(dict.fromkeys(u for job in jobs for u in job_units(job)))
    payload = [{**vars(job), "steps": steps, "episodes": episodes} for job in jobs]
    with tempfile.TemporaryDirectory() as tmp:
        tree = os.path.join(tmp, "tree")
        subprocess.run(["git", "-C", ROOT, "worktree", "add", "--detach", tree, commit], check=True,
                       capture_output=True)
        try:
            version = subprocess.run([sys.executable, "-c", "import train_toy; print(train_toy.code_version())"],
                                     cwd=tree, env={**os.environ, "PYTHONPATH": tree}, check=True,
                                     capture_output=True, text=True).stdout.strip()
            old = dict(zip((unit_name(*u) for u in units), _in_tree(tree, [], [unit_spec(*u) for u in units])))
            old_settings = _in_tree(tree, ["--settings"], payload)
        finally:
            subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", tree], capture_output=True)
    keys.ledger.add(keys.entry(f"code:{version}"), old, keys.versions)
    now = keys.known[keys.entry(keys.source)]["units"]
    differ = {u: [s for s in old[u] if old[u][s] != now[u][s]] for u in old if old[u] != now[u]}
    for job, settings in zip(jobs, old_settings):
        if settings != fingerprint.settings_of(spec.job_config(job, steps, episodes, 0)):
            differ[job.name()] = ["settings"]
    return differ

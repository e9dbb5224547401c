"""The suite's records, ``<out>/records.json``: the one home of its numbers.

One record per task of a finished job (train_toy's evaluation record without its config, plus
the job's row, group, cue lag, r, training steps, the stage keys behind it and the hash of its
resolved settings). The file is append-only: ``RecordStore.append`` takes the store's lock,
reads what is on disk *then*, adds what is new and writes the whole atomically, so processes
sharing one ``--out`` never write back a stale copy over each other's records. No command
deletes a record: one that a newer record of the same job and sizes replaces (other code, other
keys) is kept and marked with ``replaced_by`` (a note for the reader: whether a record counts
for a job is decided by its keys alone, ``keys.Keys.record_key``). Every read checks every record (types, ranges,
duplicates) and refuses a bad one with the file and the record's place in it.
"""
from __future__ import annotations

import math
import os

from run_utils import FileLock, read_json, write_json

RECORDS_FILE = "records.json"
# field: (accepted types, check, what is accepted)
FIELDS = {
    "row": (str, None, "a row name"),
    "group": (str, None, "a group of tasks"),
    "task": (str, None, "a task id"),
    "seed": (int, lambda v: v >= 0, "an integer >= 0"),
    "cue_lag": (int, lambda v: 0 <= v <= 100, "an integer in [0, 100]"),
    "replan": (int, lambda v: v >= 1, "an integer >= 1"),
    "train_steps": (int, lambda v: v >= 1, "an integer >= 1"),
    "n_episodes": (int, lambda v: v >= 1, "an integer >= 1"),
    "success_rate": ((int, float), lambda v: 0.0 <= v <= 1.0, "a number in [0, 1]"),
}
JOB_FIELDS = ("row", "group", "cue_lag", "replan", "seed")


def check_record(record, where: str) -> None:
    """Refuse a record that is not what the suite writes, naming ``where`` it is."""
    if not isinstance(record, dict):
        raise ValueError(f"{where}: not a record ({type(record).__name__}); accepted: a JSON object")
    for name, (types, ok, accepted) in FIELDS.items():
        if name not in record:
            raise ValueError(f"{where}: no {name!r}; accepted: a record with {', '.join(FIELDS)}")
        value = record[name]
        bad = isinstance(value, bool) or not isinstance(value, types)
        if not bad and isinstance(value, float) and not math.isfinite(value):
            bad = True
        if bad or (ok is not None and not ok(value)):
            raise ValueError(f"{where}: {name}={value!r}; accepted: {accepted}")


def job_of(record: dict) -> tuple:
    """The job a record belongs to: (row, group, cue lag, r, seed)."""
    return tuple(record[k] for k in JOB_FIELDS)


def identity(record: dict) -> tuple:
    """What makes two records one: the job, the task, the sizes, and the keys it was made under
    (its eval key, or for a record made before keys, its code version)."""
    return (*job_of(record), record["task"], record["train_steps"], record["n_episodes"],
            record.get("eval_key") or record.get("code_version"))


class RecordStore:
    """``<out>/records.json``, read checked and written append-only under its lock."""

    def __init__(self, out: str):
        self.path = os.path.join(out, RECORDS_FILE)
        self.lock = self.path + ".lock"

    def read(self) -> list[dict]:
        if not os.path.exists(self.path):
            return []
        records = read_json(self.path)
        if not isinstance(records, list):
            raise ValueError(f"{self.path}: not a list of records ({type(records).__name__}); accepted: "
                             "a JSON list of objects, as the suite writes it")
        seen: dict[tuple, int] = {}
        for i, r in enumerate(records):
            check_record(r, f"{self.path}, record {i}")
            first = seen.setdefault(identity(r), i)
            if first != i:
                raise ValueError(f"{self.path}, record {i}: a second record of job {job_of(r)} on {r['task']} "
                                 f"with the same sizes and keys as record {first} (success "
                                 f"{records[first]['success_rate']} and {r['success_rate']}); accepted: one "
                                 "record each (a record that no longer counts is marked, not repeated)")
        return records

    def append(self, new: list[dict]) -> int:
        """Add ``new`` to what is on disk now (under the lock); a record already there (same
        identity, same numbers) is not added twice, one with the same identity but other
        numbers is refused. Older records of the same job, task and sizes made under other
        keys are marked ``replaced_by`` the new one's eval key. Returns how many were added."""
        for i, r in enumerate(new):
            check_record(r, f"new record {i} for {self.path}")
        with FileLock(self.lock):
            records = self.read()
            at = {identity(r): i for i, r in enumerate(records)}
            added = 0
            for r in new:
                i = at.get(identity(r))
                if i is not None:
                    if records[i].get("success_rate") != r["success_rate"]:
                        raise ValueError(f"{self.path}: record {i} of job {job_of(r)} on {r['task']} has success "
                                         f"{records[i]['success_rate']}, a new one with the same keys "
                                         f"{r['success_rate']}; accepted: the same numbers for the same keys")
                    continue
                for old in records:  # the same job, task and sizes, other keys
                    if identity(old)[:-1] == identity(r)[:-1] and "replaced_by" not in old:
                        old["replaced_by"] = r.get("eval_key")
                at[identity(r)] = len(records)
                records.append(r)
                added += 1
            if added:
                write_json(self.path, records)
        return added

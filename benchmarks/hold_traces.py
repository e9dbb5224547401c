"""How long the lag-sweep policies really wait at the staging point before they go on.

At cue lag L the expert holds the carried object still at the staging point for L frames, so
when it decides which way to go the newest frame that tells the intents apart is L frames
back. Nothing in the task makes a closed-loop policy wait that long. This script traces every
finished job of the lag-sweep table of one seed on the held-out layouts that evaluation uses,
rolled out one by one (``failure_traces.traced_episode``: its success can differ a little from
the table's, whose episodes run as a batch), and measures two things per episode:

    dwell   the held frames of the first stretch spent within NEAR of the staging point. It
            counts a wait made of small steps as well as a still one. The expert's dwell is
            L + 4: its hold, plus the full-speed steps in and out of the NEAR circle.
    still   the most frames in a row that show the object held and (nearly) standing still,
            each within STILL_TOL of the stretch's first: the stretch of alike frames that a
            history has to reach past. The expert's frames there are identical, and a history
            that reaches back R frames sees one from before them while still <= R. The
            expert's count is exactly L (checked at every lag).

    python -m benchmarks.hold_traces --seed 10 [--episodes 50] [--runs runs/paper_tables] [--out FILE.md]
    python -m benchmarks.hold_traces --seed 20 --results results/paper_tables_report --steps 2000 \
        --runs runs/paper_tables_report        # the report seeds' re-run

It prints one markdown table, row by lag: the median dwell, the median still stretch and the
success of the traced episodes. The expert's row comes first, traced on the same episodes. The
table also goes, under the command that made it, to ``--out`` (runs/hold_traces/
hold_traces_seed<seed>.md in the project by default; the committed tables are
results/paper_tables/hold_traces_seed<seed>.md, written when ``--out`` names them). It writes
nothing else.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import intentvla_policy as ivp  # noqa: E402
import toy_env  # noqa: E402
import cli_checks  # noqa: E402
from benchmarks import failure_traces, paper_tables  # noqa: E402
from run_utils import atomic_write  # noqa: E402

STILL_TOL = 0.1 * toy_env.MAX_SPEED  # a frame this close to its stretch's first counts as standing still
NEAR = 0.2  # "at the staging point" for the dwell: about three full-speed steps around it


def still_frames(steps: list[dict]) -> int:
    """The most frames in a row that show the carried object held and standing still.

    A stretch starts at a held frame (the one that arrived) and goes on while the next frames
    are held and within STILL_TOL of that first one (so a slow drift ends it). An episode
    without such a stretch counts 1, as cue lag 1 does: the previous frame already differs."""
    best, anchor, run = 1, None, 0
    for s in steps:
        if anchor is not None and s["holding"] and np.linalg.norm(s["agent"] - anchor) < STILL_TOL:
            run += 1
            best = max(best, run)
        else:
            anchor, run = (s["agent"], 1) if s["holding"] else (None, 0)
    return best


def dwell(steps: list[dict], stage: np.ndarray) -> int:
    """Held frames of the first stretch spent within NEAR of the staging point ``stage``."""
    count = 0
    for s in steps:
        if s["holding"] and np.linalg.norm(s["agent"] - stage) < NEAR:
            count += 1
        elif count:
            break
    return count


def staging_point(task_id: str, seed: int) -> np.ndarray:
    """The staging point of the episodes reset with ``seed``: fixed by the layout, whatever the cue lag."""
    env = toy_env.make_env(task_id)
    env.reset(seed=seed)
    return np.array(env.unwrapped.staging_point())


def expert_episode(task_id: str, seed: int, cue_lag: int) -> dict:
    """One expert episode, with the fields ``still_frames`` and ``dwell`` read: the state after
    each step, as ``failure_traces.traced_episode`` records a policy's."""
    env = toy_env.make_env(task_id, cue_lag=cue_lag)
    obs, info = env.reset(seed=seed)
    u = env.unwrapped

    def state() -> dict:
        return {"agent": np.array(u.agent.position), "holding": u.holding}

    before = [state() for _ in toy_env.expert_steps(env, obs, info)]
    return {"steps": before[1:] + [state()], "success": u.is_success}


def summary(eps: list[dict], stages: list[np.ndarray]) -> dict:
    return {"dwell": float(np.median([dwell(e["steps"], st) for e, st in zip(eps, stages)])),
            "still": float(np.median([still_frames(e["steps"]) for e in eps])),
            "success": float(np.mean([e["success"] for e in eps]))}


def trace_job(job: paper_tables.Job, suite, stages: list, episodes: int) -> dict | None:
    """Dwell, still stretch and success of one trained lag-sweep job; None if it has not been trained."""
    folder = paper_tables.trained_policy_dir(job, suite)
    if folder is None:
        return None
    policy = ivp.IntentVLAPolicy.from_pretrained(folder)
    policy.eval()
    task_id = toy_env.resolve_task(job.group)
    seeds = toy_env.episode_seeds(job.seed, episodes, split="eval")
    return summary([failure_traces.traced_episode(policy, task_id, s, job.cue_lag) for s in seeds], stages)


def cell(got: dict | None) -> str:
    return "-" if got is None else f"{got['dwell']:.0f} / {got['still']:.0f} / {got['success']:.2f}"


@cli_checks.command
def main(argv=None) -> None:
    ap = cli_checks.ArgumentParser(description=__doc__.split("\n\n")[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", default=10,
                    type=cli_checks.int_range(0, 999, "a suite seed: 20, 21, 22; 10, 11, 12 under the first recipe"),
                    help="the suite seed whose lag-sweep jobs to trace")
    ap.add_argument("--episodes", type=cli_checks.int_range(1), default=50,
                    help="held-out episodes per job (as the suite's)")
    ap.add_argument("--runs", default=None,
                    help="the suite's run folders, as paper_tables --runs (default: runs/paper_tables in the project)")
    ap.add_argument("--results", default=None,
                    help="the suite's results folder, as paper_tables --out, whose keys name the trainings "
                         "(default: results/paper_tables in the project)")
    ap.add_argument("--steps", type=cli_checks.int_range(1), default=paper_tables.SUITE_STEPS,
                    help="the suite's training steps, as paper_tables --steps (part of each training's key)")
    ap.add_argument("--threads", type=cli_checks.int_range(1), default=1, help="torch threads")
    ap.add_argument("--out", default=None,
                    help="markdown file for the table (default: runs/hold_traces/hold_traces_seed<seed>.md in "
                         "the project)")
    args = ap.parse_args(argv)
    args.runs = args.runs or cli_checks.project_path("runs", "paper_tables")
    cli_checks.check_folder(args.runs, "--runs", "the --runs folder of benchmarks/paper_tables.py")
    out = cli_checks.check_output(args.out or cli_checks.project_path("runs", "hold_traces",
                                                                      f"hold_traces_seed{args.seed}.md"), ("md",))
    torch.set_num_threads(args.threads)
    # the suite's own sizes (its steps and episodes), for the keys of its trainings
    results = args.results or cli_checks.project_path("results", "paper_tables")
    cli_checks.check_folder(results, "--results", "the --out folder of benchmarks/paper_tables.py")
    suite = paper_tables.Suite(results, args.runs, steps=args.steps, episodes=50, threads=1)
    table = paper_tables.TABLES["lag_sweep"]
    jobs = paper_tables.jobs_of(table, [args.seed])
    if not any(paper_tables.trained_policy_dir(job, suite) for job in jobs):
        ap.error(f"no lag-sweep job of seed {args.seed} under --runs={args.runs} has finished with this code; "
                 f"accepted: the run folders of `python -m benchmarks.paper_tables --tables lag_sweep --seeds {args.seed}`")
    task_id = toy_env.resolve_task(table.groups[0])
    seeds = toy_env.episode_seeds(args.seed, args.episodes, split="eval")
    stages = [staging_point(task_id, s) for s in seeds]
    expert = {lag: summary([expert_episode(task_id, s, lag) for s in seeds], stages) for lag in table.cue_lags}
    wrong = [lag for lag, got in expert.items() if got["still"] != lag]
    if wrong:
        raise RuntimeError(f"the expert's still stretch differs from the cue lag at lags {wrong}: "
                           "the measure no longer counts what the task holds")
    lines = [f"Dwell / still / success on {paper_tables.short(task_id)}, seed {args.seed}, {args.episodes} "
             f"episodes per job (medians; dwell: held frames within {NEAR} of the staging point; still: "
             "held frames in a row that stand still; the row's reach in frames in brackets):", "",
             "| row | " + " | ".join(f"lag {lag}" for lag in table.cue_lags) + " |",
             "|" + " --- |" * (len(table.cue_lags) + 1),
             "| expert | " + " | ".join(cell(expert[lag]) for lag in table.cue_lags) + " |"]
    print("\n".join(lines), flush=True)
    for row in table.rows:
        row_jobs = [paper_tables.Job(row, table.groups[0], lag, table.replans[0], args.seed) for lag in table.cue_lags]
        model = paper_tables.job_config(row_jobs[0], suite.steps, suite.episodes, suite.threads).model
        window = dataclasses.replace(model, variant=paper_tables.ROWS[row].variant).variant_window()
        reach = 0 if window is None else window.max_back
        lines.append(f"| {paper_tables.ROWS[row].label} ({reach}) | "
                     + " | ".join(cell(trace_job(job, suite, stages, args.episodes)) for job in row_jobs) + " |")
        print(lines[-1], flush=True)
    command = " ".join(["python -m benchmarks.hold_traces"] + (argv if argv is not None else sys.argv[1:]))
    text = "\n".join([f"`{command}`", ""] + lines) + "\n"
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    atomic_write(out, lambda f: f.write(text.encode()))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

"""Closed-loop evaluation speed: episodes one at a time against all episodes stepped together.

Both run ``evaluation.run_episodes`` on the same trained policy and the same held-out seeds:
"one by one" calls it once per seed (a batch of one, each episode seeded by its own seed: the
way evaluation ran before episodes were batched), "batched" once for all seeds (one forward
pass per step for every episode that replans). It prints episodes/s and the success rate and
model P_switch of each, side by side in one process.

    python benchmarks/bench_eval.py runs/default/intent [--task MoveBlockOutAndBack] [--episodes 50]
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import cli_checks  # noqa: E402
import evaluation  # noqa: E402
import intentvla_mini as ivm  # noqa: E402
import toy_env  # noqa: E402


def summary(eps: list[dict], seconds: float) -> str:
    pm = [x for e in eps for x in e["p_model"]]
    return (f"{len(eps) / seconds:6.2f} episodes/s  success {np.mean([e['success'] for e in eps]):.2f}  "
            f"P_switch model {np.mean(pm) if pm else float('nan'):.2f}  ({seconds:.1f} s)")


@cli_checks.command
def main(argv=None) -> None:
    ap = cli_checks.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("policy", help="a saved policy folder, e.g. runs/default/intent")
    ap.add_argument("--task", default=None, type=cli_checks.task_name,
                    help="task id or bare name (default: the first task of the policy's run)")
    ap.add_argument("--cue-lag", type=cli_checks.cue_lag, default=None,
                    help="the task's cue lag (0: its benchmark lag; default: the one the policy was trained at)")
    ap.add_argument("--allow-untrained", action="store_true",
                    help="run a task or cue lag the policy was not trained on (a warning says so)")
    ap.add_argument("--seed", type=cli_checks.int_range(0, 999), default=0, help="the run's seed (picks the eval episodes)")
    ap.add_argument("--episodes", type=cli_checks.int_range(1), default=50)
    ap.add_argument("--model-samples", type=cli_checks.int_range(0), default=16, help="chunks drawn per in-window decision")
    ap.add_argument("--threads", type=cli_checks.int_range(1), default=2)
    args = ap.parse_args(argv)
    cli_checks.check_folder(args.policy, "policy", "a saved policy folder, e.g. runs/default/intent")
    torch.set_num_threads(args.threads)
    policy, task_id, cue_lag = cli_checks.load_policy_for_task(args.policy, args.task, args.cue_lag,
                                                               args.allow_untrained)
    seeds = toy_env.episode_seeds(args.seed, args.episodes, split="eval")
    print(f"{args.policy} on {toy_env.TASKS[task_id].name}, {len(seeds)} episodes, "
          f"{args.model_samples} model samples per in-window decision, {args.threads} threads")
    t0 = time.time()
    one = [evaluation.run_episodes(policy, task_id, [s], args.model_samples, cue_lag=cue_lag)[0] for s in seeds]
    print("one by one:", summary(one, time.time() - t0), flush=True)
    t0 = time.time()
    batched = evaluation.run_episodes(policy, task_id, seeds, args.model_samples, cue_lag=cue_lag)
    print("batched:   ", summary(batched, time.time() - t0))


if __name__ == "__main__":
    main()

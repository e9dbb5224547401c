"""What the aliasing allows: the success rate of an *uncommitted* expert on every task.

The policy is the scripted expert, except that while it carries the object it re-draws its
destination uniformly among the destinations the current frame leaves plausible at every
decision (every ``--n-action-steps`` steps), as a frame-only policy that has learned the demos
perfectly would. Plausible: a destination z such that the carried object lies on the straight
line between z and another place (the expert carries along such lines both ways), so two on
the two-place tasks, and two (a diagonal) or four (at the exact centre) on the 2x2 grid. In
CookAndReturn's dwell the frame does not tell whether the item has cooked: there it draws
"wait" or "take it back" at every decision. On multi-goal tasks it draws the block (or pad)
among all M while the frame is ambiguous and fails on a wrong draw; on bimanual tasks it draws
the handoff direction during the handoff wait the same way (a wrong draw sends the wrong gripper
to the object). It prints, per task, the success rate with a
Wilson 95% interval within the task's step limit, and the switch probability 1 - 1/M.

    python benchmarks/aliasing_ceiling.py [--episodes 200] [--n-action-steps 4] [--seed 0] [--tasks all]
"""
from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import cli_checks  # noqa: E402
import toy_env  # noqa: E402
from evaluation import wilson_interval  # noqa: E402

ON_LINE_TOL = 1e-6 + toy_env.MAX_SPEED / 2  # how far off a place-to-place line still counts


def plausible_destinations(env) -> np.ndarray:
    """Intent destinations the current frame cannot rule out while the object is held."""
    pos = np.array(env.obj.position)
    dests, places = env.intent_destinations(), env.places
    keep = []
    for z, d in enumerate(dests):
        for p in places:
            seg = p - d
            if np.allclose(seg, 0.0):
                continue
            u = np.clip(np.dot(pos - d, seg) / np.dot(seg, seg), 0.0, 1.0)
            if np.hypot(*(d + u * seg - pos)) <= ON_LINE_TOL:
                keep.append(z)
                break
    return np.array(keep if keep else range(len(dests)))


def uncommitted_wait_episode(env, obs: dict, info: dict, n_action_steps: int, rng: np.random.Generator) -> bool:
    """Multi-goal and bimanual tasks: while the frame is ambiguous (the wait before and after
    the cue; the handoff wait) the policy re-draws an intent uniformly at every decision; when
    the expert would go on, it goes for the drawn one. A wrong draw fails: the frame then shows
    a carry (or a grasp) the demos always finish, so nothing sends the policy back (the episode
    is counted lost). A right one acts as the expert to the end. ``obs`` and ``info``: those of
    the env's reset."""
    u = env.unwrapped
    drawn, decided = None, False
    for step in toy_env.expert_steps(env, obs, info):
        if decided:
            continue
        if step.info["ambiguous"] and (step.t % n_action_steps == 0 or drawn is None):
            drawn = int(rng.integers(u.task.num_intents))
        if u.hold_done:  # the expert goes on from this frame: the policy goes for its draw
            if drawn != u.current_intent():
                return False
            decided = True
    return u.is_success


def uncommitted_episode(task_id: str, seed: int, n_action_steps: int, rng: np.random.Generator) -> bool:
    """One episode of the uncommitted expert (see the module docstring) from reset ``seed``."""
    env = toy_env.make_env(task_id)
    obs, info = env.reset(seed=seed)
    u = env.unwrapped
    if u.task.family in ("multi_goal", "bimanual"):
        return uncommitted_wait_episode(env, obs, info, n_action_steps, rng)
    dest, waiting = None, None
    for step in toy_env.expert_steps(env, obs, info):
        decision = step.t % n_action_steps == 0
        if u.holding:
            if decision or dest is None:
                dest = u.intent_destinations()[rng.choice(plausible_destinations(u))]
            arrived = np.hypot(*(np.array(u.agent.position) - dest)) < toy_env.AT_TOL
            step.executed = np.r_[dest, -1.0 if arrived else 1.0]
        else:
            dest = None
            in_dwell = u.task.name == "CookAndReturn" and u._on_skillet()
            if not in_dwell:
                waiting = None
            elif decision or waiting is None:
                waiting = bool(rng.integers(2))  # wait, or take it back now
            if in_dwell:
                step.executed = np.r_[u.obj.position, -1.0 if waiting else 1.0]
    return u.is_success


@cli_checks.command
def main(argv=None) -> None:
    parser = cli_checks.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=cli_checks.int_range(1, 10**6 - 1), default=200, help="episodes per task")
    parser.add_argument("--n-action-steps", type=cli_checks.int_range(1), default=4,
                        help="r, steps between decisions (as the policies' n_action_steps)")
    parser.add_argument("--seed", type=cli_checks.int_range(0, 999), default=0, help="seed of the episodes and draws")
    parser.add_argument("--tasks", default="all", type=cli_checks.tasks_or_all,
                        help="comma-separated task names, or 'all'")
    args = parser.parse_args(argv)
    tasks = args.tasks
    rng = np.random.default_rng(args.seed)
    print(f"uncommitted expert, r = {args.n_action_steps}, {args.episodes} held-out episodes per task")
    print(f"{'task':26s} {'success':>8s} {'95% CI':>13s} {'1 - 1/M':>8s}")
    for task_id in tasks:
        spec = toy_env.TASKS[task_id]
        seeds = toy_env.episode_seeds(args.seed, args.episodes, split="eval")
        wins = sum(uncommitted_episode(task_id, s, args.n_action_steps, rng) for s in seeds)
        lo, hi = wilson_interval(wins, len(seeds))
        print(f"{spec.name:26s} {wins / len(seeds):8.2f} {lo:6.2f}-{hi:4.2f} {1 - 1 / spec.num_intents:8.2f}")


if __name__ == "__main__":
    main()

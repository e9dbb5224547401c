"""Why a trained policy fails: the events of its failed closed-loop episodes, and what changes
at inference time (Euler steps, replan interval) do to its success.

For each held-out episode (the same seeds ``evaluation.evaluate`` uses) it records every step's
gripper, object and held state, then reads the failed ones as a list of events: each grasp and
each release, with where the object was set down (the nearest place and the distance from its
centre; a place counts within ``toy_env.REST_TOL``), and how the episode ended. A failed
episode is filed under one failure mode:

    set down off a place   some release left the object more than REST_TOL from every place
    turned back holding    (back-and-forth) the object came within reach of B's centre and
                           was carried away again without having rested on B
    wrong place            the object was set down on a place that was not the destination
    never grasped          the gripper never held the object
    ran out of steps       none of the above: still on its way when the step limit came

    python benchmarks/failure_traces.py runs/default/intent [--task MoveBlockOutAndBack] \\
        [--seed 0] [--episodes 50] [--cue-lag 1] [--num-inference-steps 4 8] [--n-action-steps 4 2] [--show 3]

The task, the seed and the cue lag default to the policy's run (its ``run.json``: its first
task, its seed, the cue lag it trained that task at); a task or cue lag the policy was not
trained on, or of another action size, is refused (``--allow-untrained`` traces the first two
anyway, with a warning), and so is a replan interval longer than its chunk.

``--num-inference-steps`` and ``--n-action-steps`` take several values: every combination is
evaluated on the same episodes and one line per combination is printed (success, the count per
failure mode), then the events of the first ``--show`` failed episodes of the first one.
"""
from __future__ import annotations

import argparse
import itertools
import os
import sys
from collections import Counter

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import cli_checks  # noqa: E402
import evaluation  # noqa: E402
import intentvla_policy as ivp  # noqa: E402
import toy_env  # noqa: E402

FAILURE_MODES = ("set down off a place", "turned back holding", "wrong place", "never grasped",
                 "ran out of steps")
REACH_TOL = 2 * toy_env.MAX_SPEED  # "came within reach of B": one or two steps from its centre


@torch.no_grad()
def traced_episode(policy: ivp.IntentVLAPolicy, task_id: str, seed: int, cue_lag: int = 1) -> dict:
    """One closed-loop episode (seeded as ``evaluation.evaluate`` does) with its state per step."""
    env = toy_env.make_env(task_id, cue_lag=cue_lag)
    spec = toy_env.TASKS[task_id]
    torch.manual_seed(seed)
    obs, info = env.reset(seed=seed)
    u = env.unwrapped
    policy.reset()
    steps = []
    while True:
        action = policy.select_action(evaluation.policy_obs(obs, info, spec.instruction))
        destination = info["destination"]  # where the object had to go when the step began
        obs, _, terminated, truncated, info = env.step(action)
        steps.append({"agent": np.array(u.agent.position), "obj": np.array(u.obj.position),
                      "holding": u.holding, "destination": destination, "target": np.array(action[:2]),
                      "success": info["is_success"]})
        if terminated or truncated:
            break
    return {"seed": seed, "success": bool(info["is_success"]), "steps": steps,
            "places": u.places.copy(), "order": np.lexsort((u.places[:, 1], u.places[:, 0])),
            "family": spec.family}


def events(ep: dict) -> list[dict]:
    """Grasps and releases of one traced episode, each with the object's nearest place."""
    out, was = [], False
    for t, s in enumerate(ep["steps"]):
        if s["holding"] != was:
            d = np.abs(ep["places"] - s["obj"]).max(axis=1)  # Chebyshev, as REST_TOL
            k = int(d.argmin())
            place_id = int(np.flatnonzero(ep["order"] == k)[0])
            out.append({"t": t, "kind": "grasp" if s["holding"] else "release",
                        "place": place_id, "off_centre": float(d[k]),
                        "target_off": float(np.abs(ep["places"][k] - s["target"]).max()),
                        "moved": float(np.linalg.norm(s["agent"] - ep["steps"][max(0, t - 1)]["agent"])),
                        "destination": s["destination"]})
            was = s["holding"]
    return out


def failure_mode(ep: dict) -> str:
    """File one failed episode under one of ``FAILURE_MODES`` (in that order of precedence)."""
    evs = events(ep)
    if not any(e["kind"] == "grasp" for e in evs):
        return "never grasped"
    releases = [e for e in evs if e["kind"] == "release"]
    if any(e["off_centre"] > toy_env.REST_TOL for e in releases):
        return "set down off a place"
    if ep["family"] == "back_and_forth":
        far = ep["places"][1]
        rested_far = any(e["place"] == int(np.flatnonzero(ep["order"] == 1)[0]) for e in releases)
        near = [np.linalg.norm(s["obj"] - far) < REACH_TOL and s["holding"] for s in ep["steps"]]
        if any(near) and not rested_far:
            return "turned back holding"
    if any(e["place"] != e["destination"] for e in releases):
        return "wrong place"
    return "ran out of steps"


def describe(ep: dict) -> str:
    lines = [f"  seed {ep['seed']}: {len(ep['steps'])} steps, {failure_mode(ep)}"]
    for e in events(ep):
        lines.append(f"    t={e['t']:3d} {e['kind']:7s} near place {e['place']} "
                     f"({e['off_centre']:.3f} from its centre), destination {e['destination']}")
    return "\n".join(lines)


@cli_checks.command
def main(argv=None) -> None:
    ap = cli_checks.ArgumentParser(description=__doc__.split("\n\n")[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("policy", help="a saved policy folder, e.g. runs/default/intent")
    ap.add_argument("--task", default=None, type=cli_checks.task_name,
                    help="task id or bare name (default: the first task of the policy's run)")
    ap.add_argument("--seed", type=cli_checks.int_range(0, 999), default=None,
                    help="the run's seed, which picks the eval episodes (default: the one in the run's run.json, else 0)")
    ap.add_argument("--episodes", type=cli_checks.int_range(1), default=50, help="held-out episodes per setting")
    ap.add_argument("--cue-lag", type=cli_checks.cue_lag, default=None,
                    help="the task's cue lag (0: the task's benchmark lag, as in benchmarks/paper_tables.py; "
                         "default: the one the policy was trained at, read from its run's run.json, else 1)")
    ap.add_argument("--allow-untrained", action="store_true",
                    help="trace a task or cue lag the policy was not trained on (a warning says so)")
    ap.add_argument("--num-inference-steps", type=cli_checks.int_range(1, 1000), nargs="+", default=None,
                    help="Euler steps at inference (default: the policy's own)")
    ap.add_argument("--n-action-steps", type=cli_checks.int_range(1), nargs="+", default=None,
                    help="replan interval r at inference, at most the chunk size (default: the policy's own)")
    ap.add_argument("--show", type=cli_checks.int_range(0), default=3, help="failed episodes to print in full")
    ap.add_argument("--threads", type=cli_checks.int_range(1), default=2)
    args = ap.parse_args(argv)
    cli_checks.check_folder(args.policy, "policy", "a saved policy folder, e.g. runs/default/intent")
    torch.set_num_threads(args.threads)
    policy, task_id, cue_lag = cli_checks.load_policy_for_task(args.policy, args.task, args.cue_lag,
                                                               args.allow_untrained)
    chunk = policy.config.chunk_size
    too_long = [r for r in args.n_action_steps or [] if r > chunk]
    if too_long:
        raise cli_checks.UsageError(f"--n-action-steps {' '.join(map(str, too_long))}: longer than the policy's "
                                    f"chunk of {chunk} actions; accepted: integers in [1, {chunk}]")
    seed = args.seed if args.seed is not None else (cli_checks.run_settings(args.policy) or {}).get("seed", 0)
    steps = args.num_inference_steps or [policy.config.num_inference_steps]
    rs = args.n_action_steps or [policy.config.n_action_steps]
    seeds = toy_env.episode_seeds(seed, args.episodes, split="eval")
    print(f"{toy_env.TASKS[task_id].name} at cue lag {cue_lag}, seed {seed}, {len(seeds)} episodes", flush=True)
    shown = None
    for k, r in itertools.product(steps, rs):
        policy.config.num_inference_steps, policy.config.n_action_steps = k, r
        eps = [traced_episode(policy, task_id, s, cue_lag) for s in seeds]
        failed = [e for e in eps if not e["success"]]
        modes = Counter(failure_mode(e) for e in failed)
        rel = [e for ep in eps for e in events(ep) if e["kind"] == "release"]
        off = np.array([e["off_centre"] for e in rel])
        toff = np.array([e["target_off"] for e in rel])
        moved = np.array([e["moved"] for e in rel])
        print(f"Euler steps {k}, r {r}: success {1 - len(failed) / len(eps):.2f}; releases "
              f"{np.median(off):.3f} from a place centre (median), {np.mean(off > toy_env.REST_TOL):.0%} "
              f"off every place, commanded target {np.median(toff):.3f} off, last move {np.median(moved):.3f}; failures: "
              + ", ".join(f"{m} {modes[m]}" for m in FAILURE_MODES if modes[m]), flush=True)
        shown = failed if shown is None else shown
    for ep in (shown or [])[: args.show]:
        print(describe(ep))


if __name__ == "__main__":
    main()

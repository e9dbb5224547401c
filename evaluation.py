"""Closed-loop evaluation and the consistency metrics of the paper's appendix.

What lives here
    * The metrics: ``icc_l2`` (Eq. icc_l2), ``p_switch`` (P_switch = 1 - sum_z p_t(z) p_{t+r}(z)),
      ``p_switch_theory`` (1 - 1/M), ``intent_distribution``, ``switch_rate``, ``wilson_interval``.
    * ``run_episodes``: closed-loop episodes, stepped together, that record, at every decision inside an
      ambiguity window, ICC-L2 and both P_switch estimates (rollout and model).
    * ``evaluate``: success with a Wilson interval and those metrics over held-out seeds.
    * The history ablations (``HISTORY_ABLATIONS``): the history a policy reads at evaluation,
      kept, shuffled (``shuffle_history``) or blanked (``blank_history``); ``history_transform``
      gives the one a rollout applies (``IntentVLAPolicy.new_rollout``).
    * The result figures and table of a run: ``plot_results``, ``plot_rollouts``, ``format_table``,
      and ``animate_rollouts`` (the README's GIF), which the command line draws from a run folder:

        python evaluation.py runs/default --task MoveBlockOutAndBack --out docs/rollouts.gif

What does not live here: training (train_toy.py), the model (intentvla_mini.py) and its
policy wrapper (intentvla_policy.py), the tasks
(toy_env.py), the notebooks' analyses (notebooks/lesson_helpers.py).
"""
from __future__ import annotations

import math
import os
import time
from typing import Iterable

import numpy as np
import torch

import intentvla_mini as ivm
import intentvla_policy as ivp
import toy_env
from run_utils import ProgressBar, read_json

# Functions that only present numbers (left out of the code version, see train_toy.code_version).
POLICY_LABELS = {"frame": "frame-only", "intent": "IntentVLA-mini", "oracle": "oracle"}
PRESENTATION = ("plot_results", "plot_rollouts", "animate_rollouts", "format_table", "main")


# ----------------------------------------------------------------------------- metrics
def icc_l2(chunk_t: np.ndarray, chunk_next: np.ndarray, r: int, dims=None) -> float:
    """Inter-chunk consistency error of two chunks planned r steps apart (paper Eq. icc_l2):

        ICC_t = 1 / (H - r) * sum_{j=r}^{H-1} || a_{t+j}^{(t)} - a_{t+j}^{(t+r)} ||_2^2

    ``chunk_t[j]`` is the action for time t + j planned at t, and ``chunk_next[j - r]`` the
    action for the same time planned at t + r. Lower is more consistent. ``dims`` keeps only
    those action values (e.g. the targets x, y without the gripper, ``xy_dims``)."""
    chunk_t = np.asarray(chunk_t, dtype=np.float64)
    chunk_next = np.asarray(chunk_next, dtype=np.float64)
    if chunk_t.shape != chunk_next.shape or chunk_t.ndim != 2:
        raise ValueError(f"chunks have shapes {chunk_t.shape} and {chunk_next.shape}; "
                         "accepted: two arrays of the same shape (H, d_a)")
    h = chunk_t.shape[0]
    if not 1 <= r < h:
        raise ValueError(f"r={r}; accepted: 1 <= r < H = {h}")
    diff = chunk_t[r:] - chunk_next[: h - r]
    if dims is not None:
        diff = diff[:, list(dims)]
    return float((diff ** 2).sum(axis=1).mean())


def xy_dims(action_dim: int) -> list[int]:
    """The target-position values of an action [x, y, grip] per gripper: every value but the grips."""
    return [i for i in range(action_dim) if i % 3 != 2]


def p_switch(p_t: Iterable[float], p_next: Iterable[float]) -> float:
    """Probability that two independently sampled chunks head for different intents
    (appendix, mode switching):  P_switch(t, r) = 1 - sum_z p_t(z) p_{t+r}(z)."""
    p_t = np.asarray(p_t, dtype=np.float64)
    p_next = np.asarray(p_next, dtype=np.float64)
    return float(1.0 - (p_t * p_next).sum())


def p_switch_theory(m: int) -> float:
    """P_switch when p_t = p_{t+r} is uniform over M plausible intents: 1 - 1/M."""
    return 1.0 - 1.0 / m


def intent_distribution(chunk_intents: Iterable[int], num_intents: int) -> np.ndarray:
    """Empirical p(z) over ``num_intents`` ids from the intents of sampled chunks.

    Chunks that head nowhere (``chunk_intent`` -1) are left out; all NaN if none is left."""
    ids = np.asarray(list(chunk_intents), dtype=np.int64)
    ids = ids[ids >= 0]
    if ids.size == 0:
        return np.full(num_intents, np.nan)
    return np.bincount(ids, minlength=num_intents)[:num_intents] / ids.size


def switch_rate(pairs: Iterable[tuple[int, int]]) -> float:
    """Fraction of consecutive decisions (intent at t, intent at t + r) whose chunks head for
    different intents; pairs with an undecided chunk (-1) are skipped. NaN if none is left."""
    kept = [(a, b) for a, b in pairs if a >= 0 and b >= 0]
    if not kept:
        return float("nan")
    return float(np.mean([a != b for a, b in kept]))


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for z = 1.96)."""
    if n <= 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


# ----------------------------------------------------------------------------- history ablations
HISTORY_ABLATIONS = ("none", "shuffle", "blank")  # keep / permute / blank the history a policy reads


def shuffle_history(entries: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
    """The 'shuffle' ablation: the history entries (n, ...) in a random order (a fresh
    permutation from torch's global RNG at every decision): what the order told is lost."""
    return entries[torch.randperm(len(entries))]


def blank_history(entries: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
    """The 'blank' ablation: every history entry replaced by the current frame's, as a window
    holds at the episode start: what the past told is lost."""
    return current[None].expand_as(entries)


def history_transform(history_ablation: str):
    """The transform a rollout applies to the history the model reads (``Rollout``) for one of
    HISTORY_ABLATIONS; None for 'none'. Training batches are never affected."""
    if history_ablation not in HISTORY_ABLATIONS:
        raise ivm.bad_value("history_ablation", history_ablation, HISTORY_ABLATIONS)
    return {"none": None, "shuffle": shuffle_history, "blank": blank_history}[history_ablation]


# ----------------------------------------------------------------------------- closed loop
def policy_obs(obs: dict, info: dict, instruction: str) -> dict:
    """The env observation plus what the policy API reads besides it: the task's instruction
    and (for the oracle variant only) the true intent, as the destination place the frame can
    ground (``AliasedTableEnv.destination_id``; see ``train_toy.DemoBatches``)."""
    return {**obs, "instruction": instruction, "intent": info["destination"]}


@torch.no_grad()
def run_episodes(policy: ivp.IntentVLAPolicy, task_id: str, seeds: list[int], model_samples: int = 0,
                 frames: bool = False, render_size: int = 96, on_done=None, cue_lag: int = 1,
                 history_ablation: str = "none") -> list[dict]:
    """Closed-loop episodes of ``seeds``, stepped together: at each step the episodes that
    replan share one forward pass (``IntentVLAPolicy.select_actions``), and so do the model
    samples. At every decision (a new chunk) it records the chunk and, inside ambiguity
    windows, the pieces of ICC-L2 and of both P_switch estimates:

    * rollout: at decision t + r, is the rest of the chunk planned at t heading for another
      intent than the new chunk? (both judged by ``chunk_intent`` from the state at t + r, so
      a planned, committed change of leg is not a switch);
    * model: ``model_samples`` chunks drawn at t (their rest judged at t + r) and at t + r
      give p_t(z) and p_{t+r}(z), and P_switch = 1 - sum_z p_t(z) p_{t+r}(z).

    The random stream is seeded with the first seed, so one episode alone is reproducible;
    in a batch an episode's noise depends on its companions (same statistics, other draws).
    ``on_done(episode)`` is called as each episode ends. Each decision pair also records
    the xy-only ICC-L2 and M (``info["num_intents"]``), so P_switch can be grouped by M.
    The envs mark the windows for a learned policy (``closed_loop_windows``): on multi-goal
    and bimanual tasks the wait up to the policy's drift around the expert's pose
    (``toy_env.WAIT_ALIAS_RADIUS``), on multi-goal tasks only after the cue. Each episode reads
    its history damaged by ``history_ablation`` (``history_transform``). It is one loop on
    purpose: every metric is read at the same decision of the same batched step."""
    transform = history_transform(history_ablation)
    if not seeds:
        return []
    spec = toy_env.TASKS[toy_env.resolve_task(task_id)]
    r = policy.config.n_action_steps
    torch.manual_seed(seeds[0])
    eps = []
    for seed in seeds:
        env = toy_env.make_env(task_id, render_mode="rgb_array" if frames else None, render_size=render_size,
                               cue_lag=cue_lag, closed_loop_windows=True)
        obs, info = env.reset(seed=seed)
        eps.append({"env": env, "obs": obs, "info": info, "rollout": policy.new_rollout(transform),
                    "prev": None,  # (chunk, samples, t) of the previous decision, if it was in a window
                    "icc": [], "icc_xy": [], "switches": [], "p_model": [], "m": [], "m_model": [],
                    "frames": []})
    running, t = list(eps), 0
    while running:
        pobs = [policy_obs(e["obs"], e["info"], spec.instruction) for e in running]
        decisions = [not e["rollout"].queue for e in running]
        measured = [i for i, e in enumerate(running) if decisions[i] and e["info"]["ambiguous"]] if model_samples else []
        samples = [None] * len(running)
        if measured:
            # On a forked RNG, so that measuring does not change the episodes being measured.
            with torch.random.fork_rng():
                torch.manual_seed(seeds[0] * 1000 + t)
                drawn = policy.sample_chunks_batch([pobs[i] for i in measured],
                                                   [running[i]["rollout"] for i in measured], model_samples)
            for i, chunks in zip(measured, drawn):
                samples[i] = chunks
        actions = policy.select_actions(pobs, [e["rollout"] for e in running])
        for e, decision, sampled, action in zip(running, decisions, samples, actions):
            info, u = e["info"], e["env"].unwrapped
            if frames:
                e["frames"].append((e["env"].render(), bool(info["ambiguous"]), t))
            if decision:
                chunk, prev = e["rollout"].last_chunk, e["prev"]
                if info["ambiguous"] and prev is not None and prev[2] == t - r:
                    old_chunk, old_samples, _ = prev
                    e["icc"].append(icc_l2(old_chunk, chunk, r))
                    e["icc_xy"].append(icc_l2(old_chunk, chunk, r, xy_dims(chunk.shape[-1])))
                    e["switches"].append((u.chunk_intent(old_chunk[r:]), u.chunk_intent(chunk)))
                    e["m"].append(int(info["num_intents"]))
                    if sampled is not None and old_samples is not None:
                        n_z = spec.num_intents
                        p_old = intent_distribution([u.chunk_intent(c[r:]) for c in old_samples], n_z)
                        p_new = intent_distribution([u.chunk_intent(c) for c in sampled], n_z)
                        if not (np.isnan(p_old).any() or np.isnan(p_new).any()):
                            e["p_model"].append(p_switch(p_old, p_new))
                            e["m_model"].append(int(info["num_intents"]))
                e["prev"] = (chunk, sampled, t) if info["ambiguous"] else None
            e["obs"], _, terminated, truncated, e["info"] = e["env"].step(action)
            e["steps"] = t + 1
            e["done"] = terminated or truncated
        t += 1
        for e in [e for e in running if e["done"]]:
            e["env"].close()
            e["success"] = bool(e["info"]["is_success"])
            if on_done is not None:
                on_done(e)
        running = [e for e in running if not e["done"]]
    keys = ("success", "steps", "icc", "icc_xy", "switches", "p_model", "m", "m_model", "frames")
    return [{k: e[k] for k in keys} for e in eps]


def run_episode(policy: ivp.IntentVLAPolicy, task_id: str, seed: int, model_samples: int = 0,
                frames: bool = False, render_size: int = 96, cue_lag: int = 1, history_ablation: str = "none") -> dict:
    """One closed-loop episode (``run_episodes`` of one seed)."""
    return run_episodes(policy, task_id, [seed], model_samples, frames, render_size, cue_lag=cue_lag,
                        history_ablation=history_ablation)[0]


def evaluate(policy: ivp.IntentVLAPolicy, task_id: str, seed: int, n_episodes: int,
             model_samples: int = 16, history_ablation: str = "none", cue_lag: int = 1) -> dict:
    """Closed-loop evaluation on ``n_episodes`` held-out seeds (``toy_env.episode_seeds(seed,
    n, "eval")``, disjoint from the demos'), run together (``run_episodes``) at ``cue_lag``,
    with the history damaged by ``history_ablation``.

    Besides success and the ICC-L2 / P_switch summaries, the record keeps, grouped by M (the
    intents one frame aliases at that decision), each P_switch estimate beside 1 - 1/M
    (``p_switch_by_m``), and the mean ICC-L2 of decision pairs whose chunks switched intent
    against those that did not (``icc_l2_by_switch``): the link between the two metrics."""
    policy.eval()
    t0 = time.time()
    seeds = toy_env.episode_seeds(seed, n_episodes, split="eval")
    bar = ProgressBar(max(1, len(seeds)), f"  eval {toy_env.TASKS[task_id].name}")
    done = []

    def progress(episode):
        done.append(episode["success"])
        bar.update(len(done), success=float(np.mean(done)))

    eps = run_episodes(policy, task_id, seeds, model_samples, on_done=progress, cue_lag=cue_lag,
                       history_ablation=history_ablation)
    wins = sum(e["success"] for e in eps)
    icc = np.array([x for e in eps for x in e["icc"]])
    icc_xy = np.array([x for e in eps for x in e["icc_xy"]])
    pm = [x for e in eps for x in e["p_model"]]
    th = [p_switch_theory(m) for e in eps for m in e["m"]]
    pairs = [(x, a, b, m) for e in eps for x, (a, b), m in zip(e["icc"], e["switches"], e["m"])]
    model_by_m = [(x, m) for e in eps for x, m in zip(e["p_model"], e["m_model"])]

    def stat(values, fn):
        return float(fn(values)) if len(values) else float("nan")

    by_m = {}
    for m in sorted({p[3] for p in pairs} | {m for _, m in model_by_m}):
        switches = [(a, b) for _, a, b, mm in pairs if mm == m]
        model = [x for x, mm in model_by_m if mm == m]
        by_m[str(m)] = {"p_switch_rollout": switch_rate(switches), "p_switch_model": stat(model, np.mean),
                        "p_switch_theory": p_switch_theory(m), "n_pairs": len(switches), "n_model": len(model)}
    decided = [(x, a != b) for x, a, b, _ in pairs if a >= 0 and b >= 0]
    by_switch = {name: {"icc_l2_mean": stat([x for x, sw in decided if sw == flag], np.mean),
                        "n": sum(sw == flag for _, sw in decided)}
                 for name, flag in (("switch", True), ("no_switch", False))}

    return {
        "task": task_id, "n_episodes": len(eps),
        "success_rate": wins / max(1, len(eps)), "success_ci": list(wilson_interval(wins, len(eps))),
        "icc_l2_mean": stat(icc, np.mean), "icc_l2_p90": stat(icc, lambda v: np.percentile(v, 90)),
        "icc_l2_std": stat(icc, np.std), "n_icc_pairs": int(len(icc)),
        "icc_l2_xy_mean": stat(icc_xy, np.mean), "icc_l2_xy_p90": stat(icc_xy, lambda v: np.percentile(v, 90)),
        "icc_l2_xy_std": stat(icc_xy, np.std),
        "p_switch_by_m": by_m, "icc_l2_by_switch": by_switch, "cue_lag": cue_lag,
        "p_switch_rollout": switch_rate([p for e in eps for p in e["switches"]]),
        "p_switch_model": stat(pm, np.mean), "p_switch_theory": stat(th, np.mean),
        "mean_steps": float(np.mean([e["steps"] for e in eps])) if eps else float("nan"),
        "eval_seconds": time.time() - t0,
    }


# ----------------------------------------------------------------------------- figures
def plot_results(records: list[dict], logs: dict[str, dict], out: str,
                 suffix: str = "") -> list[str]:
    """Success bars with 95% intervals, and held-out loss curves. Returns the files written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    tasks = list(dict.fromkeys(r["task"] for r in records))
    policies = list(dict.fromkeys(r["policy"] for r in records))
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * len(tasks), 3))
    width = 0.8 / len(policies)
    for j, pol in enumerate(policies):
        rows = [next(r for r in records if r["task"] == t and r["policy"] == pol) for t in tasks]
        x = np.arange(len(tasks)) + (j - (len(policies) - 1) / 2) * width
        y = [r["success_rate"] for r in rows]
        err = [[r["success_rate"] - r["success_ci"][0] for r in rows],
               [r["success_ci"][1] - r["success_rate"] for r in rows]]
        ax.bar(x, y, width, yerr=err, capsize=3, label=pol)
    ax.set_xticks(np.arange(len(tasks)), [toy_env.TASKS[t].name for t in tasks], fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("closed-loop success")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = os.path.join(out, f"success{suffix}.png")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(path)
    if logs:
        fig, ax = plt.subplots(figsize=(4.5, 3))
        for pol, log in logs.items():
            if log["step"]:
                ax.plot(log["step"], log["held_out_loss"], marker="o", ms=3, label=pol)
        ax.set_xlabel("training step")
        ax.set_ylabel("held-out flow loss")
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = os.path.join(out, "held_out_loss.png")
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written


def plot_rollouts(policies: dict[str, ivp.IntentVLAPolicy], task_id: str, seed: int, out: str,
                  model_samples: int = 0, history_ablation: str = "none", suffix: str = "",
                  every: int = 4, max_frames: int = 14, cue_lag: int = 1) -> str:
    """One episode of each policy from the same seed (run alone, so reproducible; ``evaluate``
    runs it among the other seeds' episodes, with other noise), side by side; frames inside an
    ambiguity window have red borders."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    for name, policy in policies.items():
        ep = run_episode(policy, task_id, seed, model_samples, frames=True, cue_lag=cue_lag,
                         history_ablation=history_ablation)
        rows.append((name, ep))
    ncols = min(max_frames, max(len(range(0, len(ep["frames"]), every)) for _, ep in rows))
    fig, axes = plt.subplots(len(rows), ncols, figsize=(1.1 * ncols, 1.35 * len(rows)),
                             squeeze=False)
    for i, (name, ep) in enumerate(rows):
        picks = list(range(0, len(ep["frames"]), every))[:ncols]
        for j in range(ncols):
            ax = axes[i][j]
            ax.set_xticks([])
            ax.set_yticks([])
            if j >= len(picks):
                ax.axis("off")
                continue
            img, amb, t = ep["frames"][picks[j]]
            toy_env.draw_strip_cell(ax, img, amb, f"t={t}")
        axes[i][0].set_ylabel(f"{name}\n{'success' if ep['success'] else 'failure'}", fontsize=7)
    fig.suptitle(f"{toy_env.TASKS[task_id].name}, seed {seed}: every {every}th step "
                 "(red: ambiguity window)", fontsize=7)
    fig.tight_layout()
    path = os.path.join(out, f"rollouts_{toy_env.TASKS[task_id].name}{suffix}.png")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def animate_rollouts(policies: dict[str, ivp.IntentVLAPolicy], task_id: str, seed: int, out: str,
                     fps: int = 8, size: int = 112, cue_lag: int = 1) -> str:
    """The episodes of ``plot_rollouts`` (one per policy, same seed, same start, at ``cue_lag``)
    as one GIF, side by side and step by step; inside an ambiguity window a panel has a red
    border and says so. A policy that finishes early keeps showing its last frame. Written with
    matplotlib's Pillow writer; returns ``out``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    rows = []
    for name, policy in policies.items():
        rows.append((name, run_episode(policy, task_id, seed, frames=True, render_size=size, cue_lag=cue_lag)))
    n = max(len(ep["frames"]) for _, ep in rows)
    fig, axes = plt.subplots(1, len(rows), figsize=(2.3 * len(rows), 2.7), squeeze=False)
    images = []
    for ax, (_, ep) in zip(axes[0], rows):
        ax.set_xticks([])
        ax.set_yticks([])
        images.append(ax.imshow(ep["frames"][0][0]))
    fig.suptitle(f"{toy_env.TASKS[task_id].name}, same start (seed {seed})", fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.95))

    def draw(i):
        for ax, im, (name, ep) in zip(axes[0], images, rows):
            img, amb, t = ep["frames"][min(i, len(ep["frames"]) - 1)]
            im.set_data(img)
            end = i >= len(ep["frames"]) - 1
            verdict = (" success" if ep["success"] else " failed") if end else ""
            ax.set_title(f"{POLICY_LABELS.get(name, name)}  t={t}{verdict}\n"
                         f"{'ambiguity window' if amb else ''}",
                         fontsize=7, color="red" if amb else "black")
            for spine in ax.spines.values():
                spine.set_edgecolor("red" if amb else "0.7")
                spine.set_linewidth(3 if amb else 0.5)
        return images

    # The last frame is held one second longer, so the verdict can be read before the loop.
    FuncAnimation(fig, draw, frames=list(range(n)) + [n - 1] * fps).save(
        out, writer=PillowWriter(fps=fps), dpi=80)
    plt.close(fig)
    return out


# ----------------------------------------------------------------------------- main
def format_table(records: list[dict]) -> str:
    head = (f"{'task':<26}{'policy':<9}{'success':>8}{'95% CI':>14}{'ICC mean':>10}{'ICC p90':>9}"
            f"{'Psw roll':>9}{'Psw model':>10}{'1-1/M':>7}")
    lines = [head, "-" * len(head)]
    for r in records:
        ci = f"[{r['success_ci'][0]:.2f},{r['success_ci'][1]:.2f}]"
        lines.append(f"{toy_env.TASKS[r['task']].name:<26}{r['policy']:<9}"
                     f"{r['success_rate']:>8.2f}{ci:>14}{r['icc_l2_mean']:>10.3f}"
                     f"{r['icc_l2_p90']:>9.3f}{r['p_switch_rollout']:>9.2f}"
                     f"{r['p_switch_model']:>10.2f}{r['p_switch_theory']:>7.2f}")
    return "\n".join(lines)


def main(argv=None) -> None:
    """Draw the side-by-side GIF of a trained run's policies on one task."""
    import cli_checks

    def draw(argv):
        ap = cli_checks.ArgumentParser(
            description="Draw one held-out episode of each policy of a run folder side by side, as a "
                        "GIF: same task, same start, same cue lag, the ambiguity window marked in red.")
        ap.add_argument("run", help="a run folder of train_toy.py (with one sub-folder per policy)")
        ap.add_argument("--policies", default="frame,intent", type=cli_checks.comma_list(ivm.VARIANTS),
                        help="comma-separated sub-folders, in panel order")
        ap.add_argument("--task", default=None, type=cli_checks.task_name,
                        help="task id or bare name (default: the run's first task)")
        ap.add_argument("--cue-lag", type=cli_checks.cue_lag, default=None,
                        help="cue lag of the episode (0: the task's benchmark lag; default: the one the run "
                             "trained the task at)")
        ap.add_argument("--allow-untrained", action="store_true",
                        help="draw a task or cue lag the policies were not trained on (a warning says so)")
        ap.add_argument("--seed", type=cli_checks.int_range(0), default=None,
                        help="episode seed (default: the first evaluation episode of the run's seed)")
        ap.add_argument("--out", default=None,
                        help="GIF to write (default: <run>/rollouts_<task>.gif)")
        ap.add_argument("--fps", type=cli_checks.int_range(1, 50), default=8, help="frames per second")
        args = ap.parse_args(argv)
        cli_checks.check_folder(args.run, "run", "a run folder of train_toy.py")
        settings = cli_checks.run_settings(os.path.join(args.run, "policy"))
        if args.task is None and not settings:
            raise cli_checks.UsageError(f"{args.run} has no run.json that names its tasks; accepted: --task")
        task_id = args.task or cli_checks.default_task(settings)
        out = cli_checks.check_output(args.out or os.path.join(args.run, f"rollouts_{toy_env.TASKS[task_id].name}.gif"),
                                      ("gif",))
        seed = args.seed
        if seed is None:  # the run's seed: in its run record, else in its results records
            seed = settings.get("seed") if settings else None
            if not isinstance(seed, int):
                seed = cli_checks.results_seed(args.run)
            seed = toy_env.episode_seeds(seed, 1, "eval")[0]
        policies, cue_lag = {}, None
        for name in args.policies.split(","):
            folder = os.path.join(args.run, name)
            if not os.path.isdir(folder):
                raise cli_checks.UsageError(f"{folder!r} is not a folder; accepted: a policy sub-folder of {args.run!r}")
            policies[name], _, cue_lag = cli_checks.load_policy_for_task(folder, task_id, args.cue_lag,
                                                                         args.allow_untrained)
        print(animate_rollouts(policies, task_id, seed, out, fps=args.fps, cue_lag=cue_lag))

    cli_checks.command(draw)(argv)


if __name__ == "__main__":
    main()

"""Helpers of the three teaching notebooks: run budgets, stored runs, analyses and their plots.

The notebooks import this module as ``lh`` (it sits beside them). What lives here
    * FAST mode (``fast_mode``, ``FAST_BUDGETS``, ``analysis_budget``), the notebooks' jobs
      (``default_job``, ``opposite_grid_job``, ``aliasing_job``) and ``load_or_train``, which
      reuses a finished run folder when it was made by this code with these settings.
    * Notebook 1: ``aliased_frames``, ``context_embeddings``, ``history_embeddings``,
      ``nearest_neighbours``, ``aliasing_diagnostic`` and their tables and plots.
    * Notebook 2: ``plot_training``, ``capture_fusion_attention``, ``fusion_attention``.
    * Notebook 3: ``teacher_forced_intents`` (p_t(z) by teacher-forced sampling),
      ``p_switch_pairs`` and the tables, ``icc_values``, ``planned_path``, temporal ensembling.
What does not: anything the main job needs (the core modules never import this one), and
the lessons' central computations, which the notebooks write out in their own cells.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import evaluation  # noqa: E402
import intentvla_mini as ivm  # noqa: E402
import intentvla_policy as ivp  # noqa: E402
import toy_env  # noqa: E402
import train_plumbing  # noqa: E402
import train_toy as tt  # noqa: E402
from evaluation import intent_distribution, p_switch, p_switch_theory  # noqa: E402
from run_utils import read_json, seed_everything  # noqa: E402
from train_toy import TrainConfig  # noqa: E402

Tensor = torch.Tensor


FAST_ENV_VAR = "INTENTVLA_FAST"
FAST_BUDGETS = dict(steps=30, n_demos=20, eval_every=10, eval_episodes=2, model_samples=4,
                    context_pretrain_steps=20, history_pretrain_frame_steps=20,
                    history_pretrain_window_steps=10, threads=1)
"""What FAST mode changes in a TrainConfig: a few optimiser steps on 20 demos per task, two
evaluation episodes, one torch thread. The numbers it gives only show that the code runs."""
OPPOSITE_GRID_TASK = "IntentVLAMini/MoveBlockToOppositeGrid-v0"


def fast_mode() -> bool:
    """True when the environment variable INTENTVLA_FAST is 1 (or true / yes): the notebooks
    then shrink every budget (``FAST_BUDGETS``, ``analysis_budget``) so that all three run in a
    few minutes; CI executes them so (tests/test_notebooks.py)."""
    return os.environ.get(FAST_ENV_VAR, "").strip().lower() in ("1", "true", "yes")


def notebook_setup(seed: int = 0) -> bool:
    """The first cell of every notebook: in FAST mode one torch thread (CI's machine is
    shared); python, numpy and torch seeded. Returns ``fast_mode()``."""
    fast = fast_mode()
    if fast:
        torch.set_num_threads(1)
    seed_everything(seed)
    return fast


def _job(fast: bool | None, out: str, **settings) -> TrainConfig:
    fast = fast_mode() if fast is None else fast
    if fast:
        return TrainConfig(**{**settings, **FAST_BUDGETS, "out": "runs/fast_" + out.split("/")[-1]})
    return TrainConfig(out=out, **settings)


def default_job(fast: bool | None = None) -> TrainConfig:
    """The main job: exactly ``TrainConfig()`` (what ``python train_toy.py`` runs, the table of
    docs/results.md: seed 0, MoveBlockOutAndBack + MoveBlockToOtherGrid, runs/default). In FAST
    mode the same with ``FAST_BUDGETS`` in its own folder (runs/fast_default), so a FAST run
    never overwrites the real one."""
    return _job(fast, "runs/default")


def opposite_grid_job(fast: bool | None = None) -> TrainConfig:
    """Both policies on MoveBlockToOppositeGrid alone, the task with the 4-way alias at the
    centre, which the default job leaves out. Every other setting is the default one (1,000
    steps per policy, batch 64 all of this task, 200 demos, the same pretrainings, 50
    evaluation episodes): on the 2-core machine about 4 minutes. Folder runs/opposite_grid
    (FAST: runs/fast_opposite_grid)."""
    return _job(fast, "runs/opposite_grid", tasks=OPPOSITE_GRID_TASK)


def aliasing_job(fast: bool | None = None) -> TrainConfig:
    """Settings of the aliasing diagnostic (notebook 1): all four tasks, 200 demos each and the
    default geometry pretrainings of both encoders (FAST: 20 demos, a few steps). Nothing is
    trained on actions."""
    return _job(fast, "runs/aliasing", tasks="back_and_forth,crossing_path")


def analysis_budget(fast: bool | None = None) -> dict:
    """How much the analyses of notebooks 1 and 3 measure (FAST: just enough to run).

    queries: ambiguous frames per task used as nearest-neighbour queries; episodes: expert
    episodes replayed per task to measure p_t(z); samples: chunks drawn per policy and step;
    icc_episodes: closed-loop episodes per task for the ICC-L2 distributions (50 = the
    evaluation's, so the mean and p90 equal results.json's); ensemble_episodes: closed-loop
    episodes of the temporal-ensembling experiment."""
    fast = fast_mode() if fast is None else fast
    if fast:
        return dict(queries=60, episodes=2, samples=8, icc_episodes=2, ensemble_episodes=1)
    return dict(queries=500, episodes=20, samples=32, icc_episodes=50, ensemble_episodes=20)


# ---- loading the runs the notebooks share
@dataclasses.dataclass
class TrainedRun:
    """What ``load_or_train`` returns: the config, the policies by variant (in eval mode), the
    results records (one per policy and task, as in results.json)."""

    cfg: TrainConfig
    policies: dict
    records: list
    trained: bool  # False: loaded from the run folder


def _null_to_nan(obj):
    """results.json's null (a metric without samples) back to NaN."""
    if obj is None:
        return float("nan")
    if isinstance(obj, dict):
        return {k: (_null_to_nan(v) if k != "config" else v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_null_to_nan(v) for v in obj]
    return obj


def _results(path: str) -> list:
    """The records of a results file, checked: a list of JSON objects, else ValueError naming it."""
    records = read_json(path)
    if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
        raise ValueError(f"{path}: not a results file; accepted: a JSON list of records (objects)")
    return records


def stored_run_mismatch(cfg: TrainConfig) -> str:
    """Why ``cfg.out`` does not hold the finished run of ``cfg`` ('' if it does): results.json
    with one record per (variant, task), no history ablation, made by this code
    (``code_version``: the task and model code) with the same model config, training settings
    (``training_fields``), evaluation episodes and model samples, and every policy folder;
    and the folder's run record (``train_toy.run_folder_mismatch``) says it finished."""
    why = tt.run_folder_mismatch(cfg)
    if why:
        return why
    path = os.path.join(cfg.out, tt.RESULTS_FILE)
    if not os.path.exists(path):
        return f"{path} is missing"
    records = _results(path)
    want = {(v, t) for v in cfg.variants() for t in cfg.task_ids()}
    have = {(r.get("policy"), r.get("task")) for r in records}
    if have != want:
        return f"{path} holds {sorted(have)}; this config makes {sorted(want)}"
    fields = {**tt.training_fields(cfg), "eval_episodes": cfg.eval_episodes,
              "model_samples": cfg.model_samples, "history_ablation": "none"}
    for r in records:
        if r.get("code_version") != tt.code_version():
            return f"{path}: made by other task or model code (code_version {r.get('code_version')})"
        changed = train_plumbing.settings_diff(r.get("config", {}).get("train", {}), fields)
        if changed:
            return f"{path}: made with other settings (stored, wanted): {changed}"
        model = json.loads(json.dumps(tt.model_settings(cfg.model_config(r["policy"]))))
        try:  # fields added later compare as the training settings do (intentvla_mini.FIELDS_ADDED_LATER)
            stored = json.loads(json.dumps(tt.model_settings(ivm.IntentVLAConfig.from_dict(r["config"]["model"]))))
        except (KeyError, TypeError, ValueError):
            stored = None
        if stored != model:
            return f"{path}: the {r['policy']} policy was made with another model config"
    for v in cfg.variants():
        folder = os.path.join(cfg.out, v)
        missing = [n for n in (ivp.CONFIG_FILE, ivp.NORM_FILE, ivp.WEIGHTS_FILE)
                   if not os.path.isfile(os.path.join(folder, n))]
        if missing:
            return f"{folder}: {', '.join(missing)} missing"
    return ""


def load_or_train(cfg: TrainConfig) -> TrainedRun:
    """The policies and results of ``cfg``'s run: loaded from ``cfg.out`` when it holds the
    finished run of this very config (``stored_run_mismatch`` says why not otherwise), else
    made by ``tt.run(cfg)`` (training, evaluation, results.json, figures) and then returned.

    Notebook 3 calls it with ``default_job()``, so it reuses what notebook 2 (or ``python
    train_toy.py``) wrote to runs/default instead of training again."""
    why = stored_run_mismatch(cfg)
    trained = bool(why)
    if why:
        print(f"training {cfg.out}: {why}")
        tt.run(cfg)
    else:
        print(f"loaded the finished run in {cfg.out} (same settings; delete it to retrain)")
    records = [_null_to_nan(r) for r in _results(os.path.join(cfg.out, tt.RESULTS_FILE))]
    policies = {v: ivp.IntentVLAPolicy.from_pretrained(os.path.join(cfg.out, v)).eval()
                for v in cfg.variants()}
    return TrainedRun(cfg, policies, records, trained)


# ---- notebook 1: the observation-aliasing diagnostic
def pretrained_encoders(cfg: TrainConfig, demos: dict) -> dict:
    """The two perception modules of IntentVLA-mini after their geometry pretraining only (no
    actions, no intent labels): {"context": a frame policy whose q_psi is the shared
    geometry-pretrained context encoder of ``pretrained_context_encoder``, "history": an intent
    policy whose g_phi went through ``train_toy.pretrain_history_encoder`` with cfg's step counts}."""
    table = tt.concat_demos(demos)
    stats = tt.normalization_from_demos(table["proprio"], table["actions"])
    weights = tt.pretrained_context_encoder(cfg, table)[0]
    seed_everything(cfg.seed)
    frame = ivp.IntentVLAPolicy(cfg.model_config("frame"))
    frame.set_normalization(stats)
    frame.model.context_encoder.load_state_dict(weights)
    intent = ivp.IntentVLAPolicy(cfg.model_config("intent"))
    intent.set_normalization(stats)
    out = tt.pretrain_history_encoder(intent, table["images"], table["geometry"], table["episode"],
                                       table["step"], seed=cfg.seed,
                                       frame_steps=cfg.history_pretrain_frame_steps,
                                       window_steps=cfg.history_pretrain_window_steps)
    print(f"history encoder pretrained on geometry in {out['seconds']:.1f}s")
    return {"context": frame.eval(), "history": intent.eval()}


def nearest_neighbours(features, episode, step, intent, queries, k: int = 5,
                       protocol: str = "cross", min_gap: int = 8) -> dict:
    """Top-k nearest neighbours by cosine distance, the retrieval of the paper's
    observation-aliasing diagnostic.

    features (N, D): one vector per candidate frame (all frames inside ambiguity windows),
    centred on their mean before the cosine (else the part every frame shares, the table and
    the walls in pixels or a constant direction in an embedding, puts every distance near 0);
    episode, step, intent (N,); queries: indices of the query frames among them.
    protocol "cross": neighbours come from other episodes only. Without that, the frame one
    step earlier in the same episode, which has the same intent and almost the same pixels,
    would win every time and the diagnostic would measure nothing. "intra" (the paper's
    protocol for back-and-forth tasks): neighbours come from the same episode, at least
    ``min_gap`` steps away (the paper: 20 frames at 30 FPS; here 8 steps at 10 Hz, one chunk).

    Returns per query: "different" (fraction of the k neighbours with another intent),
    "chance" (the fraction of all allowed candidates with another intent: what a feature that
    knows nothing about the intent gets), "d_same" / "d_diff" (cosine distance to the nearest
    allowed candidate of the same / another intent; NaN if none). A query with fewer than k
    allowed candidates gets NaN everywhere, so all four average over the same queries."""
    x = torch.as_tensor(np.asarray(features), dtype=torch.float32)
    x = x - x.mean(0)  # centred: otherwise what every frame shares (the table) sets the cosine
    x = x / x.norm(dim=1, keepdim=True).clamp_min(1e-12)
    episode, step, intent = (torch.as_tensor(np.asarray(a)).long() for a in (episode, step, intent))
    if protocol not in ("cross", "intra"):
        raise ValueError(f"protocol={protocol!r}; accepted: 'cross' or 'intra'")
    out = {name: [] for name in ("different", "chance", "d_same", "d_diff")}
    for q in torch.as_tensor(np.asarray(queries)).long().split(256):
        dist = (1.0 - x[q] @ x.T).clamp_min(0.0)  # (Q, N) cosine distances
        same_ep = episode[q, None] == episode[None]
        allowed = ~same_ep if protocol == "cross" else \
            same_ep & ((step[q, None] - step[None]).abs() >= min_gap)
        other = intent[q, None] != intent[None]
        dist = dist.masked_fill(~allowed, float("inf"))
        n_allowed = allowed.sum(1)
        kk = min(k, int(dist.shape[1]))
        top = dist.topk(kk, dim=1, largest=False).indices
        valid = n_allowed >= kk
        diff = other.gather(1, top).float().mean(1)
        out["different"] += torch.where(valid, diff, torch.nan).tolist()
        chance = (other & allowed).sum(1) / n_allowed.clamp_min(1)
        out["chance"] += torch.where(valid, chance, torch.nan).tolist()
        for name, mask in (("d_same", ~other), ("d_diff", other)):
            d = dist.masked_fill(~mask, float("inf")).min(1).values
            out[name] += torch.where(valid & torch.isfinite(d), d, torch.nan).tolist()
    return {name: np.array(v) for name, v in out.items()}


def aliasing_diagnostic(demos: dict, encoders: dict, k: int = 5, n_queries: int = 500,
                        seed: int = 0, min_gap: int = 8) -> list[dict]:
    """The paper's observation-aliasing diagnostic on the toy tasks, in three spaces: raw
    pixels, the geometry-pretrained context encoder q_psi (one frame, what a frame-only policy
    sees) and the geometry-pretrained history encoder g_phi (Pool(U_t) over the K frames before
    the frame). Candidates and queries are frames inside ambiguity windows (info["ambiguous"]);
    up to ``n_queries`` queries per task, drawn with ``seed``. Protocol "cross" for every task,
    and "intra" as well for the back-and-forth ones (see ``nearest_neighbours``).

    One row per (task, space, protocol): different-intent fraction of the top-k neighbours
    (mean over queries), its chance level, the median nearest-neighbour cosine distance to a
    same-intent and to a different-intent frame, and the number of queries."""
    rng = np.random.default_rng(seed)
    rows = []
    for task_id, d in demos.items():
        window = np.flatnonzero(d.ambiguous)
        queries = np.sort(rng.choice(len(window), min(n_queries, len(window)), replace=False))
        spaces = {
            "pixels": d.images[window].reshape(len(window), -1).astype(np.float32) / 255.0,
            "q_psi (frame)": context_embeddings(encoders["context"], d.images[window]).numpy(),
            "g_phi (window)": history_embeddings(encoders["history"], d.images, d.episode,
                                                     d.step, rows=window).numpy(),
        }
        protocols = ["cross"] + (["intra"] if toy_env.TASKS[task_id].family == "back_and_forth" else [])
        for protocol in protocols:
            for space, feats in spaces.items():
                nn_ = nearest_neighbours(feats, d.episode[window], d.step[window], d.intent[window],
                                         queries, k, protocol, min_gap)
                rows.append({"task": toy_env.TASKS[task_id].name, "space": space, "protocol": protocol,
                             "different": float(np.nanmean(nn_["different"])),
                             "chance": float(np.nanmean(nn_["chance"])),
                             "median_d_same": float(np.nanmedian(nn_["d_same"])),
                             "median_d_diff": float(np.nanmedian(nn_["d_diff"])),
                             "n_queries": int(np.isfinite(nn_["different"]).sum())})
    return rows


def format_aliasing_table(rows: list[dict]) -> str:
    """The diagnostic's rows as a text table (distances x 10^3, as in the paper's figure)."""
    head = (f"{'task':<25}{'protocol':<9}{'space':<16}{'diff. intent':>13}{'chance':>8}"
            f"{'NN dist same':>14}{'NN dist diff':>14}{'queries':>9}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['task']:<25}{r['protocol']:<9}{r['space']:<16}{r['different']:>13.1%}"
                     f"{r['chance']:>8.1%}{1e3 * r['median_d_same']:>14.3f}"
                     f"{1e3 * r['median_d_diff']:>14.3f}{r['n_queries']:>9}")
    return "\n".join(lines) + "\n(cosine distances of centred features, x 10^3)"


def plot_aliasing_diagnostic(rows: list[dict], protocol: str = "cross"):
    """The paper's diagnostic figure for one protocol: left, the different-intent fraction of
    the top-k neighbours per task and space (chance level as a tick, the paper's 49.7% as a
    dashed line); right, median nearest-neighbour cosine distances, same intent (open circle)
    and different intent (filled diamond). Returns the (closed) figure."""
    import matplotlib.pyplot as plt

    rows = [r for r in rows if r["protocol"] == protocol]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    spaces = list(dict.fromkeys(r["space"] for r in rows))
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.2))
    width = 0.8 / len(spaces)
    for j, space in enumerate(spaces):
        sel = [next(r for r in rows if r["task"] == t and r["space"] == space) for t in tasks]
        x = np.arange(len(tasks)) + (j - (len(spaces) - 1) / 2) * width
        ax.bar(x, [r["different"] for r in sel], width, label=space)
        ax.scatter(x, [r["chance"] for r in sel], marker="_", color="k", s=80, zorder=3)
        floor = lambda v: max(v, 1e-6)  # noqa: E731  (log axis; exact twins are at 0)
        bx.scatter(x - width / 5, [floor(r["median_d_same"]) for r in sel], marker="o",
                   facecolors="none", edgecolors=f"C{j}", label=f"{space}, same")
        bx.scatter(x + width / 5, [floor(r["median_d_diff"]) for r in sel], marker="D",
                   color=f"C{j}", label=f"{space}, different")
    ax.axhline(0.497, ls="--", color="0.4", lw=1, label="paper (Qwen3-VL-8B): 49.7%")
    for a in (ax, bx):
        a.set_xticks(np.arange(len(tasks)), tasks, fontsize=7, rotation=12)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("different-intent share of top-k")
    ax.legend(fontsize=6, loc="upper left")
    bx.set_yscale("log")
    bx.set_ylabel("median NN cosine distance")
    bx.legend(fontsize=5, ncol=3, loc="upper left")
    fig.suptitle(f"Observation-aliasing diagnostic ({protocol}-episode retrieval; black ticks: "
                 "chance)", fontsize=8)
    fig.tight_layout()
    plt.close(fig)
    return fig


def plot_aliased_frames(pair: dict, title: str = ""):
    """The frames of ``aliased_frames`` side by side as the policy sees them (48 px),
    with their absolute difference amplified 50x in the last panel. Returns the (closed)
    figure."""
    import matplotlib.pyplot as plt

    images = pair["images"]
    n = len(images)
    fig, axes = plt.subplots(1, n + 1, figsize=(1.9 * (n + 1), 2.2))
    for i in range(n):
        axes[i].imshow(images[i], interpolation="nearest")
        axes[i].set_title(f"t={pair['steps'][i]}, intent z={pair['intents'][i]}", fontsize=7)
    diff = np.abs(images.astype(np.int16)[:, None] - images.astype(np.int16)[None]).max(axis=(0, 1))
    axes[n].imshow(np.clip(diff * 50, 0, 255).astype(np.uint8), interpolation="nearest")
    axes[n].set_title(f"|difference| x 50 (max {pair['max_abs_diff']}/255)", fontsize=7)
    for a in axes:
        a.set_xticks([])
        a.set_yticks([])
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    plt.close(fig)
    return fig


# ---- notebook 2: training curves and what the fusion looks at
def plot_training(logs: dict, gate_init: float = 0.0):
    """Left: held-out flow loss over training per policy. Right: the fusion gate sigma(alpha)
    of the intent policy at the same evaluations (train_log.json's "gate"), starting from
    sigma(gate_init) = 0.5 at step 0. Returns the (closed) figure."""
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(8, 2.8))
    for name, log in logs.items():
        if log.get("step"):
            ax.plot(log["step"], log["held_out_loss"], marker="o", ms=3, label=name)
        if log.get("gate"):
            bx.plot([0] + list(log["step"]), [1 / (1 + math.exp(-gate_init))] + list(log["gate"]),
                    marker="o", ms=3, color="C1", label=f"{name}: sigma(alpha)")
    ax.set_xlabel("training step")
    ax.set_ylabel("held-out flow loss")
    ax.legend(fontsize=7)
    bx.set_xlabel("training step")
    bx.set_ylabel("gate sigma(alpha)")
    bx.legend(fontsize=7)
    fig.tight_layout()
    plt.close(fig)
    return fig


def _expert_replay(task_id: str, seed: int, policies: dict, options: dict | None = None):
    """Teacher forcing: yield (t, env, policy_obs, info) along one expert episode. After each
    yield every policy is fed the observation (``select_action``, its action discarded, so its
    frame buffer advances exactly as in a rollout) and the env executes the expert's action.
    All policies thus see the same frames: the expert's."""
    task_id = toy_env.resolve_task(task_id)
    spec = toy_env.TASKS[task_id]
    env = toy_env.make_env(task_id)
    obs, info = env.reset(seed=seed, options=options)
    for p in policies.values():
        p.eval()
        p.reset()
    try:
        for step in toy_env.expert_steps(env, obs, info):
            pobs = evaluation.policy_obs(step.obs, step.info, spec.instruction)
            yield step.t, env, pobs, step.info
            for p in policies.values():
                with torch.random.fork_rng():
                    p.select_action(pobs)
    finally:
        env.close()


@torch.no_grad()
def fusion_attention(policy: ivp.IntentVLAPolicy, task_id: str, seed: int, steps: list[int],
                     n_samples: int = 16, options: dict | None = None) -> list[dict]:
    """What the gated cross-attention looks at, at chosen steps of one expert episode (teacher
    forced, see ``_expert_replay``).

    For each step in ``steps``: "weights" (K', 5): the attention from F_t to the history tokens
    U~_t, averaged over heads and over the current-context tokens (the queries), one row per
    window frame (oldest first), columns camera, register 1-4 (``ivm.capture_fusion_attention``);
    "by_query" (N, K'): per query token, summed over a frame's five tokens; "window_images"
    (K', S, S, 3) and "window_steps"; "image" (the current frame); "intent" (the true one);
    "chunk_intents": what ``n_samples`` chunks drawn there head for."""
    wanted, found, frames = sorted(set(steps)), {}, []
    k_spec = policy.config.encoder_window()
    for t, env, pobs, info in _expert_replay(task_id, seed, {"p": policy}, options):
        frames.append(pobs["image"])
        if t in wanted:
            with capture_fusion_attention(policy) as caught, torch.random.fork_rng():
                torch.manual_seed(seed * 1000 + t)
                chunks = policy.sample_chunks(pobs, n_samples)
            w = caught[-1][0]  # (heads, N, 5K')
            k = w.shape[-1] // ivm.N_SPECIAL
            win = k_spec.steps(t)[0]
            found[t] = {"step": t, "weights": w.mean(dim=(0, 1)).view(k, ivm.N_SPECIAL).numpy(),
                        "by_query": w.mean(0).view(w.shape[1], k, ivm.N_SPECIAL).sum(-1).numpy(),
                        "window_steps": win, "window_images": np.stack([frames[s] for s in win]),
                        "image": pobs["image"], "intent": int(info["intent"]),
                        "ambiguous": bool(info["ambiguous"]),
                        "chunk_intents": [env.unwrapped.chunk_intent(c) for c in chunks]}
        if len(found) == len(wanted):
            break
    missing = [t for t in wanted if t not in found]
    if missing:
        raise ValueError(f"steps {missing}: the expert episode ended at step {len(frames) - 1}")
    return [found[t] for t in steps]


def plot_fusion_attention(results: list[dict], titles: list[str] | None = None):
    """One block per result of ``fusion_attention``: the K window frames (oldest left) and the
    current frame (right), above a heatmap of the attention weight on each window frame's 5
    tokens (camera, registers 1-4). Returns the (closed) figure."""
    import matplotlib.pyplot as plt

    k = len(results[0]["window_steps"])
    n = len(results)
    fig = plt.figure(figsize=(0.6 * (k + 1) + 0.6, 2.3 * n))
    grid = fig.add_gridspec(3 * n, k + 2, height_ratios=[1.0, 1.1, 0.45] * n,
                            width_ratios=[1] * (k + 1) + [0.12], hspace=0.15, wspace=0.08,
                            left=0.05, right=0.95, top=0.95, bottom=0.03)
    vmax = max(float(r["weights"].max()) for r in results)
    for i, r in enumerate(results):
        for j in range(k + 1):
            ax = fig.add_subplot(grid[3 * i, j])
            ax.imshow(r["window_images"][j] if j < k else r["image"], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"t-{r['step'] - r['window_steps'][j]}" if j < k else f"now t={r['step']}",
                         fontsize=6, color="red" if j == k else "black")
        hm = fig.add_subplot(grid[3 * i + 1, :k])
        im = hm.imshow(r["weights"].T, aspect="auto", cmap="magma", vmin=0, vmax=vmax)
        hm.set_yticks(range(ivm.N_SPECIAL), ["cam", "reg1", "reg2", "reg3", "reg4"], fontsize=6)
        hm.set_xticks(range(k), [str(s) for s in r["window_steps"]], fontsize=6)
        hm.set_xlabel("window frame (episode step)", fontsize=6, labelpad=1)
        name = titles[i] if titles else f"step {r['step']}"
        hm.set_title(f"{name}: true intent {r['intent']}; its sampled chunks head for "
                     f"{count_intents(r['chunk_intents'])} (-1: nowhere)", fontsize=7)
        cb = fig.colorbar(im, cax=fig.add_subplot(grid[3 * i + 1, k + 1]))
        cb.ax.tick_params(labelsize=5)
    plt.close(fig)
    return fig


def count_intents(ids) -> dict:
    """{intent id: how many} of a list of ``chunk_intent`` results, as plain ints."""
    values, counts = np.unique(np.asarray(ids), return_counts=True)
    return {int(v): int(c) for v, c in zip(values, counts)}


# ---- notebook 3: mode switching
def plot_p_switch_theory(max_m: int = 8):
    """P_switch = 1 - sum_z p_t(z) p_{t+r}(z) in two pictures: left, p_t = p_{t+r} uniform
    over M intents gives 1 - 1/M; right, p = (1 - eps) onehot(z*) + eps uniform over M (a
    policy that commits except with probability eps) interpolates from 0 (eps = 0: committed)
    to 1 - 1/M (eps = 1). Returns the (closed) figure."""
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(8, 2.8))
    ms = np.arange(1, max_m + 1)
    ax.plot(ms, [p_switch(np.full(m, 1 / m), np.full(m, 1 / m)) for m in ms], "o-")
    ax.set_xlabel("M, plausible intents")
    ax.set_ylabel("P_switch, uniform p")
    ax.set_ylim(0, 1)
    eps = np.linspace(0, 1, 21)
    for m in (2, 4):
        vals = []
        for e in eps:
            p = np.full(m, e / m)
            p[0] += 1 - e
            vals.append(p_switch(p, p))
        bx.plot(eps, vals, label=f"M = {m}")
    bx.set_xlabel("eps (probability of not committing)")
    bx.set_ylabel("P_switch")
    bx.legend(fontsize=7)
    fig.tight_layout()
    plt.close(fig)
    return fig


@torch.no_grad()
def teacher_forced_intents(policies: dict, task_id: str, seed: int, n_samples: int = 32,
                           options: dict | None = None) -> dict:
    """Measure p_t(z) along one expert episode for every policy: the policies are fed the same
    observations (the expert's, teacher-forced: see ``_expert_replay``), and at each step inside
    an ambiguity window each draws ``n_samples`` chunks (``sample_chunks``, seeded by the step,
    so the policies get the same noise) which ``env.unwrapped.chunk_intent`` classifies from
    the true state. The mean of the drawn chunks is classified too (temporal ensembling's
    average).

    Returns {"task", "seed", "steps", "ambiguous", "num_intents", "intent" (the true intent),
    "agent" (T, 2) gripper positions, "places", "destinations" (intent id -> place),
    "chunk_intents": {name: (T, n) int, -2 outside the windows}, "mean_intent": {name: (T,)},
    "chunks": {name: (T, n, H, 3), NaN outside the windows}}."""
    task_id = toy_env.resolve_task(task_id)
    out = {"task": task_id, "seed": seed, "steps": [], "ambiguous": [], "num_intents": [],
           "intent": [], "agent": []}
    per = {name: {"ids": [], "mean": [], "chunks": []} for name in policies}
    h = next(iter(policies.values())).config.chunk_size
    for t, env, pobs, info in _expert_replay(task_id, seed, policies, options):
        u = env.unwrapped
        if t == 0:
            out["places"] = u.places.copy()
            out["destinations"] = u.intent_destinations().copy()
        for key in ("ambiguous", "num_intents", "intent"):
            out[key].append(info[key])
        out["steps"].append(t)
        out["agent"].append(np.array(u.agent.position))
        for name, policy in policies.items():
            if info["ambiguous"]:
                with torch.random.fork_rng():
                    torch.manual_seed(seed * 1000 + t)
                    chunks = policy.sample_chunks(pobs, n_samples)
                per[name]["ids"].append([u.chunk_intent(c) for c in chunks])
                per[name]["mean"].append(u.chunk_intent(chunks.mean(0)))
                per[name]["chunks"].append(chunks)
            else:
                per[name]["ids"].append([-2] * n_samples)
                per[name]["mean"].append(-2)
                per[name]["chunks"].append(np.full((n_samples, h, 3), np.nan, np.float32))
    out = {k: (np.asarray(v) if isinstance(v, list) else v) for k, v in out.items()}
    out["chunk_intents"] = {n: np.asarray(v["ids"]) for n, v in per.items()}
    out["mean_intent"] = {n: np.asarray(v["mean"]) for n, v in per.items()}
    out["chunks"] = {n: np.stack(v["chunks"]) for n, v in per.items()}
    return out


def intent_probabilities(result: dict, name: str) -> np.ndarray:
    """p_t(z) of policy ``name`` at every step of a ``teacher_forced_intents`` result, (T, M)
    over the task's M intent ids; chunks heading nowhere (-1) are left out, rows outside the
    windows (or with no decided chunk) are NaN."""
    m = toy_env.TASKS[result["task"]].num_intents
    return np.stack([intent_distribution(ids, m) if ids[0] != -2 else np.full(m, np.nan)
                     for ids in result["chunk_intents"][name]])


def window_segments(result: dict) -> list[tuple[int, int]]:
    """The ambiguity windows of a replayed episode as (first, last) steps: maximal runs of
    ambiguous steps with one true intent (a back-and-forth episode has two: out and back)."""
    amb, intent = result["ambiguous"], result["intent"]
    segs, start = [], None
    for t in range(len(amb) + 1):
        inside = t < len(amb) and amb[t] and (start is None or intent[t] == intent[start])
        if start is not None and not inside:
            segs.append((start, t - 1))
            start = None
        if start is None and t < len(amb) and amb[t]:
            start = t
    return segs


def p_switch_pairs(result: dict, name: str, r: int, m: int | None = None) -> np.ndarray:
    """P_switch(t, r) = 1 - sum_z p_t(z) p_{t+r}(z) of policy ``name`` for every t such that t
    and t + r lie in the same ambiguity window (and, if ``m`` is given, num_intents at t is m:
    m = 4 picks the centre crossing of MoveBlockToOppositeGrid)."""
    p = intent_probabilities(result, name)
    vals = []
    for a, b in window_segments(result):
        for t in range(a, b - r + 1):
            if (m is None or result["num_intents"][t] == m) and not (
                    np.isnan(p[t]).any() or np.isnan(p[t + r]).any()):
                vals.append(p_switch(p[t], p[t + r]))
    return np.array(vals)


def measure_mode_switching(policies: dict, task_id: str, seeds: list[int], n_samples: int = 32) -> list[dict]:
    """``teacher_forced_intents`` on each of ``seeds`` (one expert episode each)."""
    return [teacher_forced_intents(policies, task_id, s, n_samples) for s in seeds]


def mode_switch_rows(results: list[dict], names: dict, r: int = 4) -> list[dict]:
    """Rows of notebook 3's table from the ``teacher_forced_intents`` results of one task: one
    row per alias count M found in its windows, with the theory 1 - 1/M and, per policy in
    ``names`` ({column label: policy name}), the mean measured P_switch(t, r) over all in-window
    pairs whose first step has that M, and under ``"pairs"`` the number of those pairs per
    label (a pair counts only if both steps drew at least one decided chunk)."""
    task = results[0]["task"]
    ms = sorted({int(m) for res in results for m, a in zip(res["num_intents"], res["ambiguous"]) if a})
    rows = []
    for m in ms:
        row = {"task": toy_env.TASKS[task].name, "M": m, "theory": p_switch_theory(m), "pairs": {}}
        for label, name in names.items():
            vals = np.concatenate([p_switch_pairs(res, name, r, m) for res in results])
            row[label] = float(vals.mean()) if len(vals) else float("nan")
            row["pairs"][label] = int(len(vals))
        rows.append(row)
    return rows


def format_mode_switch_table(rows: list[dict]) -> str:
    """Notebook 3's table: task, M, theory 1 - 1/M, measured frame-only P_switch, measured
    IntentVLA-mini P_switch (and the in-window pairs each mean is over, frame-only / intent)."""
    head = (f"{'task':<26}{'M':>3}{'theory 1-1/M':>14}{'frame-only P_switch':>21}"
            f"{'IntentVLA-mini P_switch':>25}{'pairs':>11}")
    lines = [head, "-" * len(head)]
    for r in rows:
        pairs = f"{r['pairs']['frame-only']}/{r['pairs']['IntentVLA-mini']}"
        lines.append(f"{r['task']:<26}{r['M']:>3}{r['theory']:>14.2f}{r['frame-only']:>21.2f}"
                     f"{r['IntentVLA-mini']:>25.2f}{pairs:>11}")
    return "\n".join(lines)


def p_switch_by_r(results: list[dict], name: str, rs=(1, 2, 4, 8), m: int | None = None) -> dict:
    """Mean measured P_switch(t, r) of policy ``name`` for each replan interval r (pairs as in
    ``p_switch_pairs``), over all ``results``: {r: (mean, pairs)}."""
    out = {}
    for r in rs:
        vals = np.concatenate([p_switch_pairs(res, name, r, m) for res in results])
        out[r] = (float(vals.mean()) if len(vals) else float("nan"), int(len(vals)))
    return out


def plot_intent_probabilities(result: dict, names: dict, title: str = ""):
    """p_t(z) along one replayed episode, one panel per policy ({label: name}): stacked bars of
    the share of sampled chunks heading for each intent (grey: heading nowhere), the true
    intent as a black line, the steps with M = 4 (the centre crossing) marked. Returns the
    (closed) figure."""
    import matplotlib.pyplot as plt

    m = toy_env.TASKS[result["task"]].num_intents
    t = result["steps"]
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 1.6 * len(names) + 0.4), sharex=True, squeeze=False)
    for ax, (label, name) in zip(axes[:, 0], names.items()):
        ids = result["chunk_intents"][name]
        inside = ids[:, 0] != -2
        bottom = np.zeros(len(t))
        for z in list(range(m)) + [-1]:
            share = np.where(inside, (ids == z).mean(1), 0.0)
            ax.bar(t, share, bottom=bottom, width=1.0, color="0.75" if z < 0 else f"C{z}",
                   label="heading nowhere" if z < 0 else f"z = {z}")
            bottom += share
        true = np.where(inside, result["intent"], np.nan)
        ax.plot(t, (true + 0.5) / m, "k.", ms=3, label="true intent (height: z)")
        for s in np.flatnonzero(result["num_intents"] == 4):
            ax.axvline(s, color="red", lw=1)
        ax.set_ylabel(f"{label}\np_t(z)", fontsize=7)
        ax.set_ylim(0, 1)
    axes[0, 0].legend(fontsize=6, ncol=m + 2, loc="upper left", bbox_to_anchor=(0, 1.35))
    axes[-1, 0].set_xlabel("episode step (bars only inside ambiguity windows" +
                           ("; red: the centre crossing, M = 4)" if (result["num_intents"] == 4).any() else ")"))
    fig.suptitle(title, fontsize=8, y=1.0)
    fig.tight_layout()
    plt.close(fig)
    return fig


@torch.no_grad()
def icc_values(policy: ivp.IntentVLAPolicy, task_id: str, seeds: list[int]) -> dict:
    """Closed-loop episodes of ``policy`` on ``seeds`` (seeded exactly as ``evaluate`` seeds
    them, so on the evaluation seeds they are the evaluation's episodes): every in-window
    ICC-L2 value of consecutive decisions, and the successes. {"icc": (pairs,), "success": (n,)}"""
    task_id = toy_env.resolve_task(task_id)
    icc, success = [], []
    for s in seeds:
        torch.manual_seed(s)
        ep = evaluation.run_episode(policy, task_id, s, 0)
        icc += ep["icc"]
        success.append(ep["success"])
    return {"icc": np.array(icc), "success": np.array(success)}


def format_icc_table(values: dict, records: list[dict] | None = None) -> str:
    """ICC-L2 per (policy, task) from ``icc_values`` ({(policy, task name): array}): pairs,
    mean, p90, and beside them the evaluation's (results.json) mean and p90 if ``records`` are
    given: on the evaluation seeds the two agree, as these are the same episodes."""
    head = f"{'task':<26}{'policy':<9}{'pairs':>7}{'mean':>8}{'p90':>8}{'eval mean':>11}{'eval p90':>10}"
    lines = [head, "-" * len(head)]
    for (policy, task), v in values.items():
        rec = next((r for r in records or [] if r["policy"] == policy
                    and toy_env.TASKS[r["task"]].name == task), None)
        mean, p90 = (float(np.mean(v)), float(np.percentile(v, 90))) if len(v) else (math.nan, math.nan)
        ev = (rec["icc_l2_mean"], rec["icc_l2_p90"]) if rec else (math.nan, math.nan)
        lines.append(f"{task:<26}{policy:<9}{len(v):>7}{mean:>8.3f}{p90:>8.3f}{ev[0]:>11.3f}{ev[1]:>10.3f}")
    return "\n".join(lines)


def plot_icc(values: dict, title: str = ""):
    """Histograms of in-window ICC-L2 per policy ({label: array}), mean and p90 marked.
    Returns the (closed) figure."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 2.6))
    top = max([float(np.max(v)) for v in values.values() if len(v)] + [1.0])
    bins = np.linspace(0, top, 30)
    for j, (label, v) in enumerate(values.items()):
        if not len(v):
            continue
        ax.hist(v, bins=bins, alpha=0.5, color=f"C{j}", density=True,
                label=f"{label}: mean {np.mean(v):.2f}, p90 {np.percentile(v, 90):.2f}")
        ax.axvline(np.mean(v), color=f"C{j}", lw=1)
        ax.axvline(np.percentile(v, 90), color=f"C{j}", lw=1, ls="--")
    ax.set_xlabel("ICC-L2 of consecutive in-window chunks (solid: mean, dashed: p90)")
    ax.set_ylabel("density")
    if ax.get_legend_handles_labels()[0]:  # (no in-window pair: nothing to label)
        ax.legend(fontsize=7)
    ax.set_title(title, fontsize=8)
    fig.tight_layout()
    plt.close(fig)
    return fig


def most_mixed_step(result: dict, name: str) -> int:
    """The in-window step where policy ``name``'s p_t(z) is closest to uniform over its
    decided chunks (largest 1 - sum_z p_t(z)^2; the earliest among ties)."""
    p = intent_probabilities(result, name)
    inside = result["chunk_intents"][name][:, 0] != -2
    if not inside.any():
        raise ValueError(f"seed {result['seed']}: the replayed episode has no ambiguity window")
    mixed = np.where(np.isnan(p).any(1), 0.0, 1.0 - np.nansum(p * p, 1))
    return int(np.argmax(np.where(inside, mixed, -1.0)))


def averaged_chunk(result: dict, name: str, t: int) -> dict:
    """Temporal ensembling in one picture: at step t of a replayed episode, the chunks policy
    ``name`` drew, what each heads for, and their average. Returns {"ids" (n,), "mean_intent"
    (what the averaged chunk heads for; -1 = none), "paths" (n, H+1, 2) and "mean_path"
    (H+1, 2) (``planned_path`` from the gripper's position), "midpoint" of the two
    destinations, "end_to_destinations" (n_intents,) distance of the averaged path's end to each
    destination, "mean_travel" and "sample_travel" (median) path lengths}."""
    chunks = result["chunks"][name][t]
    start = result["agent"][t]
    paths = np.stack([planned_path(start, c) for c in chunks])
    mean_path = planned_path(start, chunks.mean(0))
    dests = result["destinations"]
    travel = lambda p: float(np.hypot(*np.diff(p, axis=0).T).sum())  # noqa: E731
    return {"step": t, "ids": result["chunk_intents"][name][t], "mean_intent": int(result["mean_intent"][name][t]),
            "paths": paths, "mean_path": mean_path, "midpoint": dests[:2].mean(0),
            "end_to_destinations": np.hypot(*(mean_path[-1] - dests).T),
            "mean_travel": travel(mean_path), "sample_travel": float(np.median([travel(p) for p in paths]))}


def plot_averaged_chunk(avg: dict, result: dict, title: str = ""):
    """The planned paths of ``averaged_chunk``: every sampled chunk (coloured by the intent it
    heads for), their average (black), the places and the gripper. Returns the (closed) figure."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(3.6, 3.6))
    for z, (x, y) in enumerate(result["destinations"]):
        ax.add_patch(plt.Rectangle((x - toy_env.PLACE_HALF, y - toy_env.PLACE_HALF),
                                   2 * toy_env.PLACE_HALF, 2 * toy_env.PLACE_HALF,
                                   fill=False, ec=f"C{z}", lw=1.5))
        ax.text(x, y, f"z={z}", ha="center", va="center", fontsize=7, color=f"C{z}")
    for path, z in zip(avg["paths"], avg["ids"]):
        ax.plot(*path.T, color="0.7" if z < 0 else f"C{z}", lw=0.8, alpha=0.7)
    ax.plot(*avg["mean_path"].T, "k-", lw=2.5, label=f"average of the chunks (heads for {avg['mean_intent']})")
    ax.plot(*avg["mean_path"][-1], "kx", ms=8)
    ax.plot(*avg["midpoint"], "k+", ms=10, label="midpoint of the two places")
    ax.plot(*avg["paths"][0, 0], "o", color="purple", ms=6, label="gripper now")
    ax.set_aspect("equal")
    ax.set_xlim(-1, 1)
    ax.set_ylim(-1, 1)
    ax.legend(fontsize=5, loc="lower left")
    ax.set_title(title, fontsize=7)
    fig.tight_layout()
    plt.close(fig)
    return fig


@torch.no_grad()
def run_ensembled_episode(policy: ivp.IntentVLAPolicy, task_id: str, seed: int, m: float = 0.01) -> dict:
    """One closed-loop episode with ACT-style temporal ensembling: a new chunk at every step,
    and the executed action for step t is the weighted mean of every stored chunk's prediction
    for t, weights exp(-m * i) with i = 0 for the oldest (ACT's rule; the gripper command is
    averaged too). Returns {"success", "steps", "final_block" (x, y), "places",
    "window_steps" (steps spent inside ambiguity windows)}."""
    task_id = toy_env.resolve_task(task_id)
    spec = toy_env.TASKS[task_id]
    env = toy_env.make_env(task_id)
    obs, info = env.reset(seed=seed)
    policy.eval()
    policy.reset()
    saved, policy.config = policy.config, dataclasses.replace(policy.config, n_action_steps=1)
    torch.manual_seed(seed)
    plans: list[tuple[int, np.ndarray]] = []  # (step planned, chunk)
    t, in_window = 0, 0
    try:
        while True:
            policy.select_action(evaluation.policy_obs(obs, info, spec.instruction))  # replans every step
            plans.append((t, policy.last_chunk.copy()))
            plans = [(s, c) for s, c in plans if t - s < len(c)]
            preds = np.stack([c[t - s] for s, c in plans])  # oldest first
            w = np.exp(-m * np.arange(len(preds)))
            action = (w[:, None] * preds).sum(0) / w.sum()
            in_window += bool(info["ambiguous"])
            obs, _, terminated, truncated, info = env.step(action.astype(np.float32))
            t += 1
            if terminated or truncated:
                break
    finally:
        policy.config = saved
        policy.reset()
    u = env.unwrapped
    out = {"success": bool(info["is_success"]), "steps": t, "final_block": np.array(u.obj.position),
           "places": u.places.copy(), "window_steps": in_window}
    env.close()
    return out


def ensembling_experiment(policies: dict, task_id: str, seeds: list[int], m: float = 0.01) -> list[dict]:
    """Success with and without temporal ensembling, per policy, on ``seeds``: one row per
    policy with "plain" (replan every r steps, the evaluation's rollouts) and "ensembled"
    (``run_ensembled_episode``) success rates, and where the ensembled episodes leave the
    block: the median distance from its final position to the nearest place and to the
    midpoint between the places."""
    rows = []
    for name, policy in policies.items():
        plain = icc_values(policy, task_id, seeds)["success"]
        ens = [run_ensembled_episode(policy, task_id, s, m) for s in seeds]
        to_place = [np.hypot(*(e["final_block"] - e["places"]).T).min() for e in ens]
        to_mid = [np.hypot(*(e["final_block"] - e["places"][:2].mean(0))) for e in ens]
        rows.append({"policy": name, "plain": float(np.mean(plain)),
                     "ensembled": float(np.mean([e["success"] for e in ens])),
                     "block_to_nearest_place": float(np.median(to_place)),
                     "block_to_midpoint": float(np.median(to_mid)), "episodes": len(seeds)})
    return rows




@contextlib.contextmanager
def capture_fusion_attention(policy: ivp.IntentVLAPolicy):
    """Record what the gated cross-attention of Eq. 6 looks at.

        F'_t = F_t + sigma(alpha) MHA(Q = LN(F_t), K = U~_t, V = U~_t)

    Inside the ``with`` block every forward pass through ``policy.model.fusion`` appends its
    attention weights to the yielded list: one float tensor (B, n_heads, N, 5K') per call,
    where N is the number of current-context tokens F_t (the queries) and 5K' the history
    tokens U~_t (the keys: per window frame, oldest first, its camera token and then its 4
    register tokens, as g_phi emits them). Each row sums to 1 over the keys.

    ``Attention.forward`` uses torch's fused scaled_dot_product_attention, which never
    materialises the weights; here the same projections are applied and
    softmax(Q K^T / sqrt(d_head)) is formed explicitly, so the fusion's output is unchanged
    (up to float rounding). Only the intent variant has this fusion.

        with capture_fusion_attention(policy) as weights:
            policy.sample_chunks(obs, 1)
        w = weights[-1][0].mean(dim=(0, 1)).view(K, 5)   # per (frame, token), all heads / queries
    """
    if getattr(policy.model, "fusion", None) is None:
        raise ivm.bad_value("policy.config.variant", policy.config.variant, "'intent' (the variant with the gated fusion)")
    attn = policy.model.fusion.attn
    weights: list[Tensor] = []

    def forward(x: Tensor, keys: Tensor | None = None, values: Tensor | None = None,
                key_padding_mask: Tensor | None = None) -> Tensor:
        q, k, v = attn.split_heads(x, keys, values)
        logits = q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])
        if key_padding_mask is not None:
            logits = logits.masked_fill(key_padding_mask[:, None, None, :], float("-inf"))
        w = logits.softmax(-1)
        weights.append(w.detach().float().cpu())
        return attn.out((w @ v).transpose(1, 2).flatten(2))

    attn.forward = forward  # an instance attribute shadows the class's forward
    try:
        yield weights
    finally:
        del attn.forward


@torch.no_grad()
def context_embeddings(policy: ivp.IntentVLAPolicy, images, proprio=None, batch_size: int = 256) -> Tensor:
    """One vector per frame from q_psi: the mean of the frame's image and keypoint tokens of
    F_t (the readout ``train_toy.pretrain_context_encoder`` trains), (N, d).

    This is what a frame-only policy knows about the current frame. The instruction is the
    default one and proprio is zero unless given (N, P), as in the geometry pretraining, so
    the image alone decides. images: uint8 (N,S,S,3) or float (N,3,S,S)."""
    enc = policy.model.context_encoder
    if not isinstance(enc, ivm.CurrentContextEncoder):
        raise ivm.bad_value("context_encoder", policy.config.context_encoder, "'toy' (ivm.CurrentContextEncoder)")
    frames = policy.prepare_images(images, "images")
    n, cfg = len(frames), policy.config
    p = torch.zeros(n, cfg.proprio_dim, device=policy.device) if proprio is None else \
        policy.normalize_proprio(ivp.check_finite(proprio, "proprio", (n, cfg.proprio_dim)).to(policy.device))
    out = []
    for i in range(0, n, batch_size):
        rows = slice(i, i + batch_size)
        text = policy.tokenize([policy.instruction]).expand(len(frames[rows]), -1)
        feats, _ = enc(frames[rows], text, p[rows])
        out.append(feats[:, : enc.tokens_per_frame].mean(1).float().cpu())
    return torch.cat(out) if out else torch.zeros(0, cfg.d_model)


@torch.no_grad()
def history_embeddings(policy: ivp.IntentVLAPolicy, images, episode, step, rows=None,
                       batch_size: int = 256) -> Tensor:
    """One vector per dataset row from g_phi: Pool(U_t) = the mean of the 5K history tokens of
    the row's window h_t^K (the quantity e_t = W_e Pool(U_t) projects), (len(rows), d_h).

    Where ``context_embeddings`` sees one frame, this sees the K frames before it (the window
    rule of the config, padded at the episode start), so it can tell the way out from the way
    back. images, episode, step: the whole demo arrays (windows index into them); rows: the
    rows to embed (default all). Needs a per-frame history encoder (the toys)."""
    enc = policy.model.history_encoder
    if enc is None or not ivm.is_per_frame(enc):
        raise ivm.bad_value("policy", policy.config.variant, "an intent / memory policy with a per-frame history encoder")
    tokens = tt.history_frame_tokens(policy, images)  # (N, 5, d_h), once per frame
    window = torch.from_numpy(ivm.history_indices(episode, step, policy.config.encoder_window()))
    rows = torch.arange(len(window)) if rows is None else torch.as_tensor(np.asarray(rows), dtype=torch.long)
    out = []
    with policy.autocast():
        for i in range(0, len(rows), batch_size):
            u = enc.mix(tokens[window[rows[i: i + batch_size]]].to(policy.device))
            out.append(u.mean(1).float().cpu())
    return torch.cat(out) if out else torch.zeros(0, policy.config.history_dim)



def planned_path(start, actions) -> np.ndarray:
    """Where the gripper would go if it executed ``actions`` (H, 3) from position ``start``
    (x, y), e.g. ``env.unwrapped.agent.position``: positions (H + 1, 2), row 0 = ``start``.

    An action's first two numbers are a *target*, not a step: each control step the
    controller (``toy_env.move_toward``) moves straight toward the (clipped) target by at most
    MAX_SPEED, exactly as ``step`` does (physics is not needed: the gripper is kinematic). So a chunk whose targets
    lie far away is a path of H steps of length MAX_SPEED, and a chunk whose targets sit on
    the gripper stays put. The expert's carry targets are the destination itself, so the mean
    of a chunk toward A and one toward B targets the midpoint between A and B: a path toward
    a place that is neither destination, where it stops."""
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 2 or actions.shape[1] != 3 or not np.all(np.isfinite(actions)):
        raise ValueError(f"actions have shape {actions.shape}; accepted: finite (H, 3)")
    pos = np.array(tuple(start), dtype=np.float64).reshape(2)
    path = [pos.copy()]
    for a in np.clip(actions, -1.0, 1.0):
        pos = pos + toy_env.move_toward(pos, a[:2])
        path.append(pos.copy())
    return np.stack(path)


def aliased_frames(task: str, seed: int = 0, image_size: int = toy_env.DEFAULT_IMAGE_SIZE,
                   centre: bool = False) -> dict:
    """Frames of different intents that look the same: why the current frame is not enough.

    Back-and-forth tasks: one expert episode (reset ``seed``); among its frames inside the
    ambiguity windows, the pair with different intents (one on the way out, one on the way
    back) whose pixels differ least, preferring, among equally close pairs, the one whose
    gripper is farthest from both places (mid-carry). Crossing-path tasks: the expert episodes
    of one layout (``seed``) from every start place (``options={"start_place": k}``), and the
    same choice among frames of different episodes. ``centre=True`` (MoveBlockToOppositeGrid
    only): the four frames at the centre crossing (num_intents 4), one per start place.

    Returns {"images": (n, S, S, 3) uint8, "intents", "steps", "starts" (start place of each
    frame's episode), "proprio" (n, 3), "num_intents", "max_abs_diff": the largest difference
    of any pixel channel between any two of the frames, in 0..255 units}."""
    env_id = toy_env.resolve_task(task)
    spec = toy_env.TASKS[env_id]
    env = toy_env.make_env(env_id, image_size=image_size)
    starts = [None] if spec.family == "back_and_forth" else None
    if starts is None:
        env.reset(seed=seed)
        starts = list(range(len(env.unwrapped.places)))
    if centre and spec.name != "MoveBlockToOppositeGrid":
        raise ValueError(f"centre=True on {spec.name}; accepted only on MoveBlockToOppositeGrid")
    env.reset(seed=seed)
    places = env.unwrapped.places.copy()
    env.close()
    frames = []  # (image, intent, step, start, proprio, num_intents)
    for k in starts:
        records, _ = toy_env.run_expert_episode(env_id, seed, image_size,
                                        options=None if k is None else {"start_place": k})
        for t, rec in enumerate(records):
            info = rec["info"]
            if info["ambiguous"] and (not centre or info["num_intents"] == 4):
                frames.append((rec["obs"]["image"], info["intent"], t, k, rec["obs"]["proprio"],
                               info["num_intents"]))
    if centre:
        picked = frames
    else:
        imgs = np.stack([f[0] for f in frames]).astype(np.int16)
        intents = np.array([f[1] for f in frames])
        starts_arr = np.array([-1 if f[3] is None else f[3] for f in frames])
        flat = imgs.reshape(len(imgs), -1)
        diff = np.stack([np.abs(flat - row).max(1) for row in flat])  # L-inf, one row at a time
        valid = (intents[:, None] != intents[None]) & (spec.family == "back_and_forth"
                                                       or starts_arr[:, None] != starts_arr[None])
        if not valid.any():
            raise ValueError(f"{spec.name}, seed {seed}: no two window frames of different intents")
        best = diff[valid].min()
        xy = np.stack([f[4][:2] for f in frames])
        clearance = np.min(np.hypot(*(xy[:, None] - places[None]).transpose(2, 0, 1)), axis=1)
        score = np.where(valid & (diff <= best), np.minimum(clearance[:, None], clearance[None]), -np.inf)
        i, j = np.unravel_index(int(np.argmax(score)), score.shape)
        picked = [frames[i], frames[j]]
    images = np.stack([f[0] for f in picked])
    wide = images.astype(np.int16).reshape(len(images), -1)
    return {"images": images, "intents": [int(f[1]) for f in picked], "steps": [f[2] for f in picked],
            "starts": [f[3] for f in picked], "proprio": np.stack([f[4] for f in picked]),
            "num_intents": [int(f[5]) for f in picked],
            "max_abs_diff": int(max(np.abs(wide - row).max() for row in wide))}

"""What a trained policy's frozen history encoder keeps of the cue: linear probes of the intent.

At each decision of expert demos (the last step of an episode's last ambiguity window,
where the frame alone cannot tell the intents apart), a linear classifier is fitted to predict the episode's
intent from one input at a time, on three quarters of the episodes, and scored on the rest:

    current frame, g_phi tokens   the 5 per-frame tokens of o_t alone (a control: chance level)
    window, pixels g_phi sees     the K window frames, downsampled to g_phi's input size
    window, g_phi per-frame       the K frames' 5 tokens each, before the cross-frame stage
    window, U_t                   g_phi's output, what the fusion attends to

A probe near 1 on the pixels and near chance on U_t says the cue is in the window but the
encoder drops it; near 1 on U_t says the code holds the cue, and the policy's own stages say
whether it reaches the action:

    e_t                           the history-evidence token W_e Pool(U_t) (Eq. 5), a probe
    fusion's addition             sigma(alpha) MHA(LN(F_t), U~_t, U~_t) of Eq. 6, pooled over
                                  the context tokens, a probe
    chunk toward the intent       the share of sampled chunks (8 per decision) whose mean
                                  planar motion (the first two action values) is nearest the
                                  expert's mean motion for the episode's intent: no fitting
    chunk, swapped history        the same with the window of a decision of another episode
                                  with another intent: the share nearest *that* intent's
                                  motion (same noise). A chunk that follows the history scores
                                  the first share in both; one that follows only the current
                                  frame scores below it here. At chance in both, the intent in
                                  U_t does not steer the chunk
The probes read only where the control sits at chance: across episodes the layout varies, and
where it correlates with the intent the current frame predicts it without any history (the
script says so for such a task). Probes are linear and fitted on about 150 decisions, so a
miss of the pixel probe means "not linearly in the raw pixels", not "not in the window".

    python -m benchmarks.probe_history runs/paper_tables/seed10/multi_goal-lagbench-r4/intent \
        --json results/paper_tables/probe_history_multi_goal.json

The argument is a run folder of ``train_toy.py`` (its ``run.json`` names the tasks, seed and
cue lag; the policy is read from its ``intent/`` folder). The probes are fitted and scored on
fresh expert demos made as the run's were, from seed PROBE_DEMO_SEED (neither the policy nor
its g_phi saw them; no run trains on that seed). This file only measures; nothing in it
trains a policy.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import cli_checks  # noqa: E402
import intentvla_mini as ivm  # noqa: E402
import intentvla_policy as ivp  # noqa: E402
import toy_env  # noqa: E402
import train_toy  # noqa: E402
from run_utils import write_json  # noqa: E402


# The probes' demos, for every run: a seed set aside for them, so that a probe never reads the episodes
# of a seed some run trains on, nor of the seeds kept for independent checks (17 and 30 and above).
PROBE_DEMO_SEED = 29


def decision_rows(demos) -> np.ndarray:
    """One row per episode: the last row of its last ambiguity window, the decision that a
    history must resolve. (A transient-cue episode's first window, before the cue, cannot be
    resolved by any history: the cue is still to come.)"""
    amb = np.flatnonzero(np.asarray(demos.ambiguous, bool))
    last = {}
    for r in amb:
        last[int(demos.episode[r])] = r
    return np.asarray(sorted(last.values()), dtype=np.int64)


def probe_accuracy(x: np.ndarray, y: np.ndarray, train: np.ndarray, weight_decay: float = 1e-2,
                   iters: int = 200) -> float:
    """Held-out accuracy of a multinomial logistic regression (L2 ``weight_decay``) fitted on the
    ``train`` rows of standardised features x (N, D) to labels y (N,)."""
    x = torch.as_tensor(x, dtype=torch.float32).flatten(1)
    mu, sd = x[train].mean(0), x[train].std(0) + 1e-6
    x = (x - mu) / sd
    y = torch.as_tensor(y, dtype=torch.long)
    n_cls = int(y.max()) + 1
    w = torch.zeros(x.shape[1], n_cls, requires_grad=True)
    b = torch.zeros(n_cls, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=iters, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = F.cross_entropy(x[train] @ w + b, y[train]) + weight_decay * (w ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    test = ~train
    with torch.no_grad():
        return float(((x[test] @ w + b).argmax(1) == y[test]).float().mean())


def probe_task(policy: ivp.IntentVLAPolicy, demos) -> dict:
    """The probes' held-out accuracies and the chunk shares on one task's demos, with chance,
    counts and the fusion gate."""
    cfg, enc = policy.config, policy.model.history_encoder
    rows = decision_rows(demos)
    if len(rows) == 0:
        raise ValueError(f"{demos.task_id}: the demos have no ambiguity window to probe")
    spec = cfg.encoder_window()
    window = ivm.history_indices(demos.episode, demos.step, spec)[rows]  # (N, K) dataset rows
    frames = policy.prepare_images(demos.images[np.unique(np.concatenate([window.ravel(), rows]))], "images")
    index = {r: i for i, r in enumerate(np.unique(np.concatenate([window.ravel(), rows])))}
    with torch.no_grad():
        tokens = train_toy.history_frame_tokens(policy, frames)  # (n, 5, d_h)
        pixels = enc.downsample(frames)  # what g_phi's per-frame stage reads
        w = torch.as_tensor(np.vectorize(index.get)(window))
        cur = torch.as_tensor([index[r] for r in rows])
        u = enc.mix(tokens[w])
    y = np.asarray(demos.intent)[rows]
    episodes = demos.episode[rows]
    train = torch.as_tensor(episodes < np.quantile(np.unique(episodes), 0.75))
    feats = {"current frame, g_phi tokens": tokens[cur], "window, pixels g_phi sees": pixels[w],
             "window, g_phi per-frame": tokens[w], "window, U_t": u}
    test_y = y[~train.numpy()]
    return {"task": demos.task_id, "n_decisions": len(rows), "n_test": int((~train).sum()),
            "window_frames": int(spec.n_frames), "pixels_side": int(pixels.shape[-1]),
            "chance": float(np.bincount(test_y).max() / len(test_y)),
            **{name: probe_accuracy(f.numpy(), y, train) for name, f in feats.items()},
            **policy_reads(policy, demos, rows, y, train)}


def swap_partners(y: np.ndarray) -> np.ndarray:
    """For each decision i, a decision j with another intent (y[j] != y[i]), spread over all of
    them: the window swapped in by the 'chunk, swapped history' measure."""
    return np.array([np.flatnonzero(y != y[i])[i % int((y != y[i]).sum())] for i in range(len(y))])


def policy_reads(policy: ivp.IntentVLAPolicy, demos, rows: np.ndarray, y: np.ndarray, train) -> dict:
    """Where the intent goes after U_t: probes of e_t and of the fusion's addition, and whether
    the sampled chunks move toward the intent, with the decision's own window and with the
    window of a decision with another intent swapped in (see the module docstring)."""
    data = train_toy.DemoBatches(policy, [demos], batch_size=len(rows))
    model = policy.model
    batch = data.batch(torch.as_tensor(rows))
    with torch.no_grad():
        inputs = policy.model_batch(batch)
        feats, _ = model.context_encoder(inputs["image"], inputs["instruction_ids"], inputs["proprio"])
        u_tilde, e = model.history_projection(model.encode_history(inputs))
        added = model.fusion(feats, u_tilde) - feats
    expert = batch["actions"][..., :2].mean(-2)  # (N, 2) the expert chunk's mean planar motion
    classes = np.unique(y)
    means = torch.stack([expert[torch.as_tensor(y == c)].mean(0) for c in classes])  # (M, 2)
    if len(classes) < 2:
        raise ValueError(f"{demos.task_id}: every decision has intent {classes.tolist()}; accepted: a task "
                         "whose last ambiguity windows end in two or more intents (e.g. the multi-goal family)")
    other = swap_partners(y)
    swapped = {k: (v[torch.as_tensor(other)] if k in ("history_tokens", "history_images") else v)
               for k, v in batch.items()}

    def toward(b, labels) -> float:
        with torch.random.fork_rng():  # the same noise for both windows; the caller's RNG untouched
            torch.manual_seed(0)
            motion = policy.generate_chunks(b, 8)[..., :2].mean(-2)  # (N, 8, 2)
        nearest = classes[torch.cdist(motion, means.expand(len(motion), -1, -1)).argmin(-1).numpy()]
        return float((nearest == labels[:, None]).mean())

    return {"gate sigma(alpha)": float(torch.sigmoid(model.fusion.alpha.detach())),
            "e_t": probe_accuracy(e.numpy(), y, train),
            "fusion's addition": probe_accuracy(added.mean(1).numpy(), y, train),
            "chunk toward the intent": toward(batch, y),
            "chunk, swapped history": toward(swapped, y[other])}


@cli_checks.command
def main(argv=None) -> None:
    ap = cli_checks.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="a train_toy.py run folder with run.json and an intent/ policy folder")
    ap.add_argument("--threads", type=cli_checks.int_range(1), default=1, help="torch threads (default 1)")
    ap.add_argument("--json", default="", help="also write the results to this JSON file")
    args = ap.parse_args(argv)
    if args.json:
        cli_checks.check_output(args.json, ("json",), "--json")
    policy_dir, run_json = os.path.join(args.run, "intent"), os.path.join(args.run, "run.json")
    for path in (policy_dir, run_json):
        if not os.path.exists(path):
            ap.error(f"{path} does not exist; accepted: a train_toy.py run folder of an intent policy")
    torch.set_num_threads(args.threads)
    settings = cli_checks.run_settings(policy_dir)
    cfg = train_toy.TrainConfig(**{k: v for k, v in settings.items() if k != "model"})
    if cfg.seed == PROBE_DEMO_SEED:
        ap.error(f"{args.run} was trained with seed {cfg.seed}, the seed of the probes' demos; accepted: "
                 f"a run of any other seed")
    policy = ivp.IntentVLAPolicy.from_pretrained(policy_dir)
    policy.model.eval()
    # Fresh expert episodes, as the run's demos were made but from another seed: the policy and
    # its g_phi never saw them, so the probes measure the trained code, not its memory of them.
    demos = [toy_env.collect_demos(t, cfg.n_demos, PROBE_DEMO_SEED, policy.config.image_size,
                                   perturb=cfg.demo_perturb, cue_lag=cfg.task_cue_lag(t)) for t in cfg.task_ids()]
    try:
        results = [probe_task(policy, d) for d in demos]
    except ValueError as err:  # a task these probes cannot read (one intent at every decision)
        ap.error(str(err))
    if args.json:
        write_json(args.json, {"command": "python -m benchmarks.probe_history " + " ".join(
            argv if argv is not None else sys.argv[1:]), "results": results})
    names = [k for k in results[0] if k.startswith(("current", "window,", "e_t", "fusion", "chunk"))]
    print(f"Held-out accuracy of linear probes of the intent at the demos' decisions ({args.run}):\n")
    print("| task | decisions (test) | chance | " + " | ".join(names) + " |")
    print("|" + " --- |" * (len(names) + 3))
    for r in results:
        print(f"| {r['task'].split('/')[-1]} | {r['n_decisions']} ({r['n_test']}) | {r['chance']:.2f} | "
              + " | ".join(f"{r[n]:.2f}" for n in names) + " |")
    print(f"\nwindow: {results[0]['window_frames']} frames; pixels at {results[0]['pixels_side']} px; "
          f"fusion gate sigma(alpha) = {results[0]['gate sigma(alpha)']:.2f}")
    for r in results:  # the control must sit at chance for the window probes to isolate the history
        if r["current frame, g_phi tokens"] > r["chance"] + 2 * np.sqrt(r["chance"] * (1 - r["chance"]) / r["n_test"]):
            print(f"note: on {r['task']} the current frame alone predicts the intent above chance (the layout "
                  "differs between episodes and correlates with it), so these probes do not isolate what "
                  "the history adds there")


if __name__ == "__main__":
    main()

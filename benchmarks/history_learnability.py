"""Which history-encoder recipe lets IntentVLA-mini learn to use its history, fast and reliably?

Trains, one run at a time on the CPU, the ``intent`` policy with
    (a) a geometry-pretrained, frozen history encoder (its per-frame tokens cached once), and
    (b) a jointly trained one from random initialisation,
for each encoder kind asked for, next to the ``frame`` baseline, on the same demos of
IntentVLAMini/MoveBlockOutAndBack-v0, and prints the held-out flow loss against training
steps, on all held-out rows and on the ambiguous ones (where only the history tells the phase
apart). A run "uses the history" once its ambiguous-row loss falls clearly below frame-only's.

The held-out loss uses fixed noise and flow times (the same for every run and step), so curves
are comparable. The learning rate is constant (an early decay stopped the history pathway from
being learnt in a prototype). Wall times include the pretraining and the token caching.

    python benchmarks/history_learnability.py                       # defaults below
    python benchmarks/history_learnability.py --runs frame intent-vggt_mini-frozen --steps 600
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import cli_checks  # noqa: E402
import intentvla_mini as ivm  # noqa: E402
import intentvla_policy as ivp  # noqa: E402
import train_toy as tt  # noqa: E402
import toy_env  # noqa: E402

TASK = "IntentVLAMini/MoveBlockOutAndBack-v0"
RUNS = ("frame", "intent-vggt_mini-frozen", "intent-cnn-frozen", "intent-vggt_mini-joint", "intent-cnn-joint")


def held_out_loss(policy, batch, seed: int = 1234, repeats: int = 4) -> float:
    """Mean flow loss over ``repeats`` fixed (noise, s) draws (the RNG is restored after)."""
    state = torch.get_rng_state()
    torch.manual_seed(seed)
    with torch.no_grad():
        loss = float(np.mean([policy.compute_loss(batch).item() for _ in range(repeats)]))
    torch.set_rng_state(state)
    return loss


def run(name: str, demos, train_eps, test_eps, args) -> dict:
    parts = name.split("-")
    variant = parts[0]
    kw = dict(variant=variant, instructions=(demos.instruction,), history_k=args.k)
    if variant == "intent":
        kw.update(history_encoder=parts[1], freeze_history_encoder=parts[2] == "frozen")
    torch.manual_seed(args.seed)
    policy = ivp.IntentVLAPolicy(ivm.IntentVLAConfig(**kw))
    policy.set_normalization(tt.normalization_from_demos(demos.proprio, demos.actions))
    t0 = time.time()
    note = ""
    if variant == "intent" and parts[2] == "frozen":
        train_rows = np.isin(demos.episode, train_eps)
        pre = tt.pretrain_history_encoder(policy, demos.images[train_rows], demos.geometry[train_rows],
                                         demos.episode[train_rows], demos.step[train_rows],
                                         frame_steps=args.frame_steps, window_steps=args.window_steps,
                                         seed=args.seed)
        fl, wl = pre["frame_loss"], pre["window_loss"]
        note = (f"pretrain {args.frame_steps} + {args.window_steps} steps in {pre['seconds']:.0f}s: frame loss "
                f"{fl[0]:.3f} -> {np.mean(fl[-50:]):.3f}, window loss {wl[0]:.3f} -> {np.mean(wl[-50:]):.3f}")
    data = tt.DemoBatches(policy, [demos], args.batch_size)
    train_rows = torch.from_numpy(np.flatnonzero(np.isin(demos.episode, train_eps)))
    test_rows = torch.from_numpy(np.flatnonzero(np.isin(demos.episode, test_eps)))
    gen = torch.Generator().manual_seed(args.seed + 1)
    test_rows = test_rows[torch.randperm(len(test_rows), generator=gen)[: args.eval_rows]]
    amb = torch.as_tensor(np.asarray(demos.ambiguous)[test_rows.numpy()])
    test_all, test_amb = data.batch(test_rows), data.batch(test_rows[amb])
    opt = tt.make_optimizer(policy.parameters(), args.lr)
    curve = []
    steps = args.steps if policy.config.freeze_history_encoder or variant != "intent" else args.joint_steps
    for it in range(1, steps + 1):
        rows = train_rows[torch.randint(len(train_rows), (args.batch_size,), generator=gen)]
        loss = policy.compute_loss(data.batch(rows))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        if it % args.eval_every == 0 or it == steps:
            curve.append((it, held_out_loss(policy, test_all), held_out_loss(policy, test_amb), time.time() - t0))
            print(f"  {name:26s} step {it:5d}  held-out {curve[-1][1]:.4f}  ambiguous {curve[-1][2]:.4f}"
                  f"  {curve[-1][3]:6.0f}s", flush=True)
    return {"name": name, "curve": curve, "note": note, "seconds": time.time() - t0}


@cli_checks.command
def main(argv=None) -> None:
    ap = cli_checks.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", nargs="+", default=list(RUNS), choices=RUNS, metavar="RUN", help=f"any of {RUNS}")
    ap.add_argument("--episodes", type=cli_checks.int_range(2, 10**6 - 1), default=200)
    ap.add_argument("--held-out", type=cli_checks.int_range(1), default=20, help="episodes kept out of training")
    ap.add_argument("--steps", type=cli_checks.int_range(1), default=1500, help="training steps (frame, frozen encoders)")
    ap.add_argument("--joint-steps", type=cli_checks.int_range(1), default=600,
                    help="training steps of jointly trained encoders")
    ap.add_argument("--frame-steps", type=cli_checks.int_range(0), default=400, help="pretraining phase 1 (single frames)")
    ap.add_argument("--window-steps", type=cli_checks.int_range(0), default=300, help="pretraining phase 2 (windows)")
    ap.add_argument("--k", type=cli_checks.int_range(1, 64), default=16)
    ap.add_argument("--batch-size", type=cli_checks.int_range(1), default=64)
    ap.add_argument("--lr", type=cli_checks.number(0, lo_open=True), default=1e-3)
    ap.add_argument("--eval-every", type=cli_checks.int_range(1), default=100)
    ap.add_argument("--eval-rows", type=cli_checks.int_range(1), default=1024)
    ap.add_argument("--seed", type=cli_checks.int_range(0, 2**32 - 1), default=0)
    ap.add_argument("--threads", type=cli_checks.int_range(1), default=2)
    args = ap.parse_args(argv)
    if args.held_out >= args.episodes:
        raise cli_checks.UsageError(f"--held-out={args.held_out} with --episodes={args.episodes}; accepted: "
                                    "fewer held-out episodes than episodes")
    torch.set_num_threads(args.threads)
    cache = cli_checks.project_path("demos_cache")
    os.makedirs(cache, exist_ok=True)
    demos = toy_env.collect_demos(TASK, args.episodes, seed=0,
                                  path=os.path.join(cache, f"{TASK.split('/')[1]}_{args.episodes}.npz"))
    eps = np.arange(demos.n_episodes)
    train_eps, test_eps = eps[: -args.held_out], eps[-args.held_out:]
    print(f"{TASK}: {len(demos)} rows, {len(train_eps)} train / {len(test_eps)} held-out episodes, "
          f"{int(np.asarray(demos.ambiguous).sum())} ambiguous rows; K = {args.k}, batch {args.batch_size}, lr {args.lr}")
    results = []
    for name in args.runs:
        print(f"== {name}", flush=True)
        results.append(run(name, demos, train_eps, test_eps, args))
        if results[-1]["note"]:
            print("  " + results[-1]["note"])
    print("\nheld-out flow loss (all rows / ambiguous rows) against training steps")
    steps = sorted({s for r in results for s, *_ in r["curve"]})
    print("step   " + "".join(f"{r['name']:>28s}" for r in results))
    for s in steps:
        cells = []
        for r in results:
            row = [c for c in r["curve"] if c[0] == s]
            cells.append(f"{row[0][1]:.3f} / {row[0][2]:.3f}".rjust(28) if row else " " * 28)
        print(f"{s:<7d}" + "".join(cells))
    print("wall s " + "".join(f"{r['seconds']:28.0f}" for r in results))


if __name__ == "__main__":
    main()

"""Which history windows can in principle recover the continuation, per task, at its
benchmark cue lag or at a given one (measured on expert episodes, no training).

For every layout (seed) the expert runs once per intent (``toy_env.intent_options``), so the
episodes of one layout hold every intent. A row is one step inside an ambiguity window; its
continuation is ``info["destination"]``, the visible place (or block) the next chunk must head
for. A history rule sees the frames at the steps it names (the project's window rules,
``intentvla_mini.WindowSpec``, padded at the episode start with the first frame) plus the
current frame and proprio. Frames count as the same when they match within 1 level per pixel
channel with proprio equal within 1e-5 (aliased frames differ only by float rounding).

Measure: the fraction of window rows whose group (all rows, of any intent, whose rule sees the
same frames) has a single continuation; 1.00 means the rule can in principle recover every
window row, 1 - 1/M-ish values mean no better than the frame. Rows before a transient cue
has shown cannot be recovered by any rule (the cue is still to come); they count too, so
"full" is below 1.00 there.

    python benchmarks/window_coverage.py [--layouts 20] [--cue-lag L] [--out docs/window_coverage.png]
"""
from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import cli_checks  # noqa: E402
import intentvla_mini as ivm  # noqa: E402
import toy_env  # noqa: E402

PIXEL_TOL = 1.0  # levels (0..255): float rounding of identical states, as in the tests
PROPRIO_TOL = 1e-5
RULES = {  # name -> window (the current frame is always seen); None: the whole episode so far
    "frame": ivm.WindowSpec(1, "current"),
    "last1": ivm.WindowSpec(1, "last", include_current=True),
    "last4": ivm.WindowSpec(4, "last", include_current=True),
    "last8": ivm.WindowSpec(8, "last", include_current=True),
    "last16": ivm.WindowSpec(16, "last", include_current=True),
    "last24": ivm.WindowSpec(24, "last", include_current=True),
    "4of16": ivm.WindowSpec(4, "uniform", span=16, include_current=True),
    "full": None,
}


def layout_episodes(task_id: str, n_layouts: int, cue_lag: int) -> dict[str, np.ndarray]:
    """Expert episodes of every intent for ``n_layouts`` seeds, concatenated row-wise."""
    cols = {k: [] for k in ("images", "proprio", "destination", "ambiguous", "episode", "step")}
    ep = 0
    for seed in toy_env.episode_seeds(0, n_layouts):
        for options in toy_env.intent_options(task_id):
            records, _ = toy_env.run_expert_episode(task_id, seed, options=options, cue_lag=cue_lag)
            for t, r in enumerate(records):
                cols["images"].append(r["obs"]["image"])
                cols["proprio"].append(r["obs"]["proprio"])
                cols["destination"].append(r["info"]["destination"])
                cols["ambiguous"].append(r["info"]["ambiguous"])
                cols["episode"].append(ep)
                cols["step"].append(t)
            ep += 1
    return {k: np.asarray(v) for k, v in cols.items()}


def frame_classes(images: np.ndarray, proprio: np.ndarray) -> np.ndarray:
    """One id per row; rows get the same id when frame and proprio match within tolerance
    (greedy: a frame joins the first earlier class representative it matches)."""
    ids = np.empty(len(images), np.int64)
    reps: dict[bytes, list[tuple[int, int]]] = {}  # proprio bucket -> (class id, row)
    coarse = np.round(proprio.astype(np.float64) / (10 * PROPRIO_TOL)).astype(np.int64)
    n_classes = 0
    for i in range(len(images)):
        bucket = reps.setdefault(coarse[i].tobytes(), [])
        img = images[i].astype(np.int16)
        for cid, j in bucket:
            if (np.abs(img - images[j]).max() <= PIXEL_TOL
                    and np.abs(proprio[i] - proprio[j]).max() <= PROPRIO_TOL):
                ids[i] = cid
                break
        else:
            ids[i] = n_classes
            bucket.append((n_classes, i))
            n_classes += 1
    return ids


def coverage(data: dict[str, np.ndarray]) -> dict[str, float]:
    """Per rule, the fraction of window rows whose key has a single continuation."""
    cls = frame_classes(data["images"], data["proprio"])
    rows = np.flatnonzero(data["ambiguous"])
    out = {}
    for name, spec in RULES.items():
        if spec is None:
            starts = np.flatnonzero(data["step"] == 0)
            first = starts[np.searchsorted(starts, np.arange(len(cls)), side="right") - 1]
            keys = [tuple(cls[first[i]:i + 1]) for i in range(len(cls))]
        else:
            idx = ivm.history_indices(data["episode"], data["step"], spec)
            keys = [tuple(k) for k in cls[idx]]
        seen: dict[tuple, set] = {}
        for key, dest in zip(keys, data["destination"]):
            seen.setdefault(key, set()).add(int(dest))
        out[name] = float(np.mean([len(seen[keys[i]]) == 1 for i in rows]))
    return out


def plot(table: dict[str, dict[str, float]], lags: dict[str, int], out: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(table)
    values = np.array([[table[t][r] for r in RULES] for t in names])
    fig, ax = plt.subplots(figsize=(1.0 + 0.75 * len(RULES), 0.9 + 0.42 * len(names)))
    im = ax.imshow(values, vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
    for i in range(len(names)):
        for j in range(len(RULES)):
            ax.text(j, i, f"{values[i, j]:.2f}", ha="center", va="center", fontsize=7,
                    color="black" if values[i, j] > 0.6 else "white")
    ax.set_xticks(np.arange(len(RULES)), list(RULES), fontsize=7)
    ax.set_yticks(np.arange(len(names)), [f"{toy_env.TASKS[t].name} (L={lags[t]})" for t in names],
                  fontsize=7)
    ax.set_title("Window rows whose continuation the rule's frames determine", fontsize=8)
    fig.colorbar(im, ax=ax, fraction=0.03)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out, dpi=150)
    plt.close(fig)


@cli_checks.command
def main(argv=None) -> None:
    parser = cli_checks.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--layouts", type=cli_checks.int_range(1, 10**6 - 1), default=20, help="seeds (layouts) per task")
    parser.add_argument("--out", default=None,
                        help="figure file, " + " or ".join(f".{f}" for f in cli_checks.IMAGE_FORMATS)
                             + " (none if left out)")
    parser.add_argument("--tasks", default="all", type=cli_checks.tasks_or_all,
                        help="comma-separated task names, or 'all'")
    parser.add_argument("--cue-lag", type=cli_checks.cue_lag, default=0,
                        help="the cue lag L of every task's episodes (0: each task's benchmark lag)")
    args = parser.parse_args(argv)
    tasks = args.tasks
    if args.out:
        cli_checks.check_output(args.out, cli_checks.IMAGE_FORMATS)
    table, lags = {}, {}
    print(f"fraction of ambiguity-window rows whose continuation (info['destination']) the rule's "
          f"frames determine; {args.layouts} layouts x every intent, expert episodes at the "
          f"{'benchmark ' if not args.cue_lag else ''}cue lag L")
    print(f"{'task':24s} {'L':>3s} {'rows':>6s} " + " ".join(f"{r:>6s}" for r in RULES))
    for task_id in tasks:
        lags[task_id] = args.cue_lag or toy_env.TASKS[task_id].benchmark_cue_lag
        data = layout_episodes(task_id, args.layouts, lags[task_id])
        table[task_id] = coverage(data)
        print(f"{toy_env.TASKS[task_id].name:24s} {lags[task_id]:3d} {int(data['ambiguous'].sum()):6d} "
              + " ".join(f"{table[task_id][r]:6.2f}" for r in RULES))
    if args.out:
        plot(table, lags, args.out)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

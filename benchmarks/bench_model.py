"""The paper's inference-efficiency table (Appendix, "Inference Efficiency") in CPU form.

For each model it prints the median per-chunk latency over ``--calls`` (>= 50) calls, the peak
memory of those calls, and the number of context tokens the action head reads; then the
parameter counts of every variant at the default config. The rows:

    frame            Qwen3-VL-GR00T stand-in: current frame only
    raw_last (4/8/16) the current frame plus the last 4 / 8 / 16 raw frames as image tokens
    intent (K = 16)  IntentVLA-mini: 16 history frames through the compact history pathway,
                     cached: each past frame's per-frame tokens reused (what select_action does)
                     uncached: g_phi run on the whole window for every chunk (the paper's VGGT
                     caches nothing: this is the row to set beside its 7.53 vs 6.45 Hz)

One call = ``policy.sample_chunks(obs, 1)`` after 20 ``select_action`` calls (the frame buffer
full, 5 chunks planned as a warm-up): everything one replanning step costs (image conversion,
the history encoder's per-frame stage for the new frame, the cross-frame stage, the
current-context encoder, 4 Euler steps of the DiT). The intent policy reuses each past
frame's per-frame tokens, computed once when the frame arrived (what select_action does);
raw_last re-encodes its raw frames every chunk, as feeding raw frames to the VLM does.
Weights are random (speed does not depend on them).

Memory, honestly: on CPU there is no allocator counter like torch.cuda.max_memory_allocated,
and tracemalloc does not see torch's buffers. Each model runs in a fresh subprocess with glibc's
mmap threshold pinned at 64 KiB (so every tensor of 64 KiB or more is mapped on allocation and
unmapped on free, and the resident set follows the live tensors). After the warm-up (which
grows the heap arenas and the math libraries' scratch once), the kernel's peak-RSS mark is reset
(writing 5 to /proc/self/clear_refs) and the figure is the peak resident set during the timed
calls (VmHWM) minus the resident set just before them: the extra memory one forward pass needs,
to within allocator slack of a few hundred KiB. Weights, the frame buffer and the interpreter
are excluded (weights are in the parameter counts). Where clear_refs cannot be written the
script says so and falls back to getrusage's ru_maxrss, which then includes the warm-up.
Latency medians vary run to run on this shared 2-core machine (we saw up to 2x between runs);
compare rows of one run only.

    python benchmarks/bench_model.py [--calls 60] [--threads 2] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROWS = (
    ("frame", dict(variant="frame")),
    ("raw_last (4 frames)", dict(variant="raw_last", raw_k=4)),
    ("raw_last (8 frames)", dict(variant="raw_last", raw_k=8)),
    ("raw_last (16 frames)", dict(variant="raw_last", raw_k=16)),
    ("intent (K = 16), cached", dict(variant="intent", history_k=16)),
    ("intent (K = 16), uncached", dict(variant="intent", history_k=16, uncached=True)),
)


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark (VmHWM) to the current RSS; False if not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def worker(spec: dict, calls: int, threads: int) -> dict:
    """Runs in a fresh process: build one policy, fill its buffer, time sample_chunks."""
    sys.path.insert(0, ROOT)
    import numpy as np
    import torch
    import intentvla_mini as ivm
    import intentvla_policy as ivp
    import train_toy

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    spec = dict(spec)
    uncached = spec.pop("uncached", False)
    policy = ivp.IntentVLAPolicy(ivm.IntentVLAConfig(instructions=train_toy.TOY_INSTRUCTIONS, **spec)).eval()
    rng = np.random.default_rng(0)
    S = policy.config.image_size
    obs = [{"image": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
            "proprio": rng.uniform(-1, 1, 3).astype(np.float32)} for _ in range(21)]
    policy.reset()
    cold_rss = _status_kib("VmRSS")
    for o in obs[:20]:  # fill the frame buffer; also the warm-up (5 of these plan a chunk)
        policy.select_action(o)
    if uncached:  # from here on g_phi looks unsplit: every chunk encodes the whole window
        ivm.is_per_frame = ivp.is_per_frame = lambda encoder: False
    reset = _reset_peak_rss()
    base_rss = _status_kib("VmRSS") if reset else cold_rss
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        policy.sample_chunks(obs[20], 1)
        times.append(time.perf_counter() - t0)
    peak = _status_kib("VmHWM") if reset else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with torch.no_grad():  # the context C_t the action head reads, for the table
        context_tokens = policy.model.encode_context(policy.model_batch(policy._inference_batch(policy._observe([obs[20]])[0], policy.rollout)))[0].shape[1]
    return {"median_ms": 1000 * float(np.median(times)), "p10_ms": 1000 * float(np.percentile(times, 10)),
            "p90_ms": 1000 * float(np.percentile(times, 90)), "peak_mib": (peak - base_rss) / 1024,
            "peak_reset": reset, "context_tokens": context_tokens,
            "params": policy.parameter_counts()["total"]}


def main(argv=None) -> None:
    sys.path.insert(0, ROOT)
    import cli_checks
    cli_checks.command(measure)(argv)


def measure(argv=None) -> None:
    import cli_checks
    ap = cli_checks.ArgumentParser(description="IntentVLA-mini inference efficiency (CPU)")
    ap.add_argument("--calls", type=cli_checks.int_range(1), default=60, help="timed calls per model (medians want >= 50)")
    ap.add_argument("--threads", type=cli_checks.int_range(1), default=2)
    ap.add_argument("--json", action="store_true", help="also print the rows as one JSON line, last")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker), args.calls, args.threads)))
        return
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"}
    results = {}
    for name, spec in ROWS:
        out = subprocess.run([sys.executable, os.path.abspath(__file__), "--worker", json.dumps(spec),
                              "--calls", str(args.calls), "--threads", str(args.threads)],
                             capture_output=True, text=True, env=env, check=True)
        results[name] = json.loads(out.stdout.strip().splitlines()[-1])
    raw16, intent = results["raw_last (16 frames)"], results["intent (K = 16), uncached"]
    if not all(r["peak_reset"] for r in results.values()):
        print("NOTE: /proc/self/clear_refs not writable: peak memory falls back to ru_maxrss "
              "and includes the warm-up calls")
    print(f"Per-chunk inference, batch 1, {args.threads} CPU threads, median of {args.calls} calls "
          f"(p10-p90), 48 px frames, H = 8, 4 Euler steps")
    print(f"{'model':22s} {'latency ms':>20s} {'chunks/s':>9s} {'peak MiB':>9s} {'ctx tokens':>11s} {'params':>9s}")
    for name, r in results.items():
        print(f"{name:22s} {r['median_ms']:8.2f} ({r['p10_ms']:5.2f}-{r['p90_ms']:5.2f}) {1000 / r['median_ms']:9.1f} "
              f"{r['peak_mib']:9.2f} {r['context_tokens']:11d} {r['params']:9,d}")
    print(f"intent (uncached, as the paper's) vs raw_last (16 frames): {raw16['median_ms'] / intent['median_ms']:.2f}x faster "
          f"(target >= 1.3x), peak memory {intent['peak_mib']:.2f} vs {raw16['peak_mib']:.2f} MiB "
          f"({'lower' if intent['peak_mib'] < raw16['peak_mib'] else 'NOT lower'})")
    sys.path.insert(0, ROOT)
    import intentvla_mini as ivm
    import intentvla_policy as ivp
    import train_toy
    print("\nParameters per variant (default config; frozen history encoder included):")
    for variant in ivm.VARIANTS:
        c = ivp.IntentVLAPolicy(ivm.IntentVLAConfig(variant=variant, instructions=train_toy.TOY_INSTRUCTIONS)).parameter_counts()
        parts = ", ".join(f"{k} {v:,d}" for k, v in c.items() if k not in ("total", "trainable"))
        print(f"  {variant:12s} total {c['total']:9,d}  trainable {c['trainable']:9,d}   ({parts})")
    if args.json:
        print(json.dumps([{"name": name, **r} for name, r in results.items()]))


if __name__ == "__main__":
    main()

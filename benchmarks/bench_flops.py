"""The training step against the machine's limit: FLOPs per step, FLOP/s reached, fraction of peak.

    python benchmarks/bench_flops.py                     # every paper-tables row, the defaults (a few
                                                         # minutes on 2 idle cores, 15 with other jobs on them)
    python benchmarks/bench_flops.py --rows frame,intent --steps 5 --json
    python benchmarks/bench_flops.py --help              # every flag

What it prints, in one run:
  1. Peak: this CPU's float32 matmul rate (``torch.mm`` of two ``--matmul-size`` square matrices,
     median of ``--matmul-reps`` products after a warm-up) at each thread count of ``--threads``.
  2. Against the limit: for each row of the paper-tables suite (``paper_tables.ROWS``) the FLOPs of
     one training step, forward and backward apart, the median step time and the FLOP/s it
     reaches, as a fraction of the peak at the same thread count.
  3. Variants of the step, side by side (none is adopted; they are only measured): fewer threads,
     ``channels_last`` images and conv weights, and ``torch.compile`` of the policy. For each,
     the median step time and whether the loss, every gradient and every weight after one step
     are bit-identical to the baseline's (same weights, batch and flow noise): a setting marked
     'diff' would change the suite's numbers.

A step is the body of ``train_toy.train_policy``'s loop: ``batch = data.sample(gen)``, the loss,
``zero_grad``, ``backward``, gradient clipping and the AdamW step, with ``data`` a
``train_toy.DemoBatches`` over the run's demos. Each row's config is the suite's own
(``paper_tables.job_config``) on the default tasks (MoveBlockOutAndBack and
MoveBlockToOtherGrid, cue lag 1, r = 4, batch 64); only what does not change a step's cost is
made small: 10 demos per task and 2 steps of each geometry pretraining (the weights do not
change the speed or the FLOPs). ``channels_last`` converts the conv weights and each batch's
image tensors (the raw rows concatenate their frames inside the model, so there the first conv
gets them contiguous and the later ones channels-last activations). The memory rows get their
banks built once, as ``DemoBatches`` builds them; ``train_policy``'s rebuild of the q_psi banks
every ``eval_every`` steps is not part of a step and is not timed.

FLOPs are counted by ``torch.utils.flop_counter.FlopCounterMode`` on a step of its own (under it
the backward pass gives some gradients that differ in the last bits, so that step is compared
with nothing): matrix products, convolutions and attention (torch's own attention formulas,
mapped here onto the CPU attention kernels, which FlopCounterMode does not list). Elementwise
ops, norms, softmax, the loss, the clipping and the optimiser are not counted, so the FLOP/s
column is a lower bound on the arithmetic done. The baseline runs at the largest ``--threads``
value (what ``train_toy`` uses by default: every core) in eager mode with contiguous images.

``torch.compile`` runs in a process of its own for the ``--compile`` rows (default: the first
row), with a fresh inductor cache (so the first step's time is a cold compile) and a time limit
(``--compile-timeout``); a compile that fails or runs past it is reported with the error's first
line or the limit. On the 2-core development machine the cold compile of the frame row alone
took about 150 s (and the compiled step was no faster): give it ``--compile-timeout 300`` to see
it end. Compiled, the flow noise comes from inductor's own random-number generator (unless
``torch._inductor.config.fallback_random``), so its loss differs from eager's by far more than
rounding. ``torch.set_num_interop_threads`` is not varied: it sizes the pool that runs inter-op
tasks (``torch.jit.fork``), which a step never starts, and it can be set only once per process.
Timings vary run to run on a shared machine: compare the rows of one run only. The peak and the
steps are measured at different moments, so under a changing load a row can show more than 100%.

What does not live here: the training loop (train_toy.py), the rows and their configs
(benchmarks/paper_tables.py), the inference latency (benchmarks/bench_model.py).
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch
from torch.utils import flop_counter

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import intentvla_policy as ivp  # noqa: E402
import toy_env  # noqa: E402
import train_toy  # noqa: E402
from benchmarks import paper_tables  # noqa: E402

GROUP = "default"  # the tasks every row trains on here (train_toy's default job)
N_DEMOS = 10  # demos per task: enough rows to sample batches from
PRETRAIN_STEPS = 2  # per geometry pretraining: the frozen g_phi must have been pretrained
NOT_COUNTED = ("FLOPs: matmul, conv and attention only (torch FlopCounterMode); elementwise ops, norms, "
               "softmax, the loss, clipping and the optimiser are not counted")
aten = torch.ops.aten


# ----------------------------------------------------------------------------- peak
@contextlib.contextmanager
def num_threads(n: int):
    """torch's intra-op thread count set to ``n`` inside the block, restored after it."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def matmul_peak(threads: list[int], size: int, reps: int, seed: int) -> dict[int, dict]:
    """{threads: median seconds and FLOP/s} of a float32 (size x size) @ (size x size) product."""
    gen = torch.Generator().manual_seed(seed)
    a, b = (torch.randn(size, size, generator=gen) for _ in range(2))
    out = torch.empty(size, size)
    peak = {}
    for n in threads:
        with num_threads(n):
            torch.mm(a, b, out=out)  # warm-up: the math library's buffers and threads
            times = []
            for _ in range(reps):
                t0 = time.perf_counter()
                torch.mm(a, b, out=out)
                times.append(time.perf_counter() - t0)
        median = float(np.median(times))
        peak[n] = {"median_s": median, "flops_per_s": 2 * size ** 3 / median}
    return peak


# ----------------------------------------------------------------------------- FLOP counting
def _cpu_attention_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    return flop_counter.sdpa_flop_count(query_shape, key_shape, value_shape)


def _cpu_attention_backward_flops(grad_out_shape, query_shape, key_shape, value_shape, *args,
                                  out_shape=None, **kwargs) -> int:
    return flop_counter.sdpa_backward_flop_count(grad_out_shape, query_shape, key_shape, value_shape)


# The CPU attention kernels F.scaled_dot_product_attention dispatches to, which FlopCounterMode
# does not list (their FLOPs would be missed): torch's formulas for the other attention kernels.
CPU_ATTENTION_FLOPS = {op: formula for op, formula in (
    (getattr(aten, "_scaled_dot_product_flash_attention_for_cpu", None), _cpu_attention_flops),
    (getattr(aten, "_scaled_dot_product_flash_attention_for_cpu_backward", None), _cpu_attention_backward_flops))
    if op is not None}


def flop_counter_mode() -> flop_counter.FlopCounterMode:
    return flop_counter.FlopCounterMode(display=False, custom_mapping=CPU_ATTENTION_FLOPS)


# ----------------------------------------------------------------------------- one row's step
@dataclasses.dataclass(frozen=True)
class Setting:
    """How a step runs: threads, memory format of images and conv weights, compiled or eager."""

    name: str
    threads: int
    channels_last: bool = False
    compile: bool = False


def settings_of(threads: list[int]) -> list[Setting]:
    """The baseline (the most threads), a setting per other thread count, channels_last."""
    top = max(threads)
    return ([Setting("baseline", top)] + [Setting(f"threads={n}", n) for n in sorted(threads, reverse=True) if n != top]
            + [Setting("channels_last", top, channels_last=True)])


def images_channels_last(batch: dict) -> dict:
    """The batch with every image tensor (..., 3, S, S) stored channels-last, so that the frames
    a model flattens to (N, 3, S, S) are torch.channels_last tensors."""
    out = dict(batch)
    for key in ("image", "history_images"):
        if key in out:
            out[key] = out[key].movedim(-3, -1).contiguous().movedim(-1, -3)
    return out


def demo_tables(seed: int) -> dict[str, toy_env.Demos]:
    """Small expert demos of the group's tasks (not cached on disk)."""
    cfg = train_toy.TrainConfig(tasks=GROUP, seed=seed)
    return {k: toy_env.collect_demos(k, N_DEMOS, seed, cfg.model.image_size, perturb=cfg.demo_perturb)
            for k in cfg.task_ids()}


def row_config(row: str, seed: int) -> train_toy.TrainConfig:
    """The suite's config of ``row`` on the group's tasks, with tiny pretrainings and demos."""
    job = paper_tables.Job(row, GROUP, cue_lag=1, replan=4, seed=seed)
    return dataclasses.replace(paper_tables.job_config(job, train_toy.TrainConfig.steps, 1, 0), n_demos=N_DEMOS,
                               context_pretrain_steps=PRETRAIN_STEPS, history_pretrain_frame_steps=PRETRAIN_STEPS,
                               history_pretrain_window_steps=PRETRAIN_STEPS)


def build_row(row: str, demos: dict, seed: int):
    """(policy, data, cfg) of one row as ``train_policy`` sets them up, seeded."""
    cfg = row_config(row, seed)
    variant = paper_tables.ROWS[row].variant
    train_toy.seed_everything(seed)
    table = train_toy.concat_demos(demos)
    policy = ivp.IntentVLAPolicy(cfg.model_config(variant))
    policy.set_normalization(train_toy.normalization_from_demos(table["proprio"], table["actions"]))
    with contextlib.redirect_stdout(io.StringIO()):  # the pretrainings' own report lines
        train_toy.pretrain_encoders(policy, variant, cfg, table, {})
    data = train_toy.DemoBatches(policy, list(demos.values()), cfg.batch_size)
    policy.train()
    return policy, data, cfg


class Stepper:
    """A copy of the row's fresh policy with its own optimiser and batch stream, stepping as
    ``train_policy`` does under one ``Setting``."""

    def __init__(self, policy: ivp.IntentVLAPolicy, data, cfg: train_toy.TrainConfig, setting: Setting, seed: int):
        self.policy, self.data, self.cfg, self.setting, self.seed = copy.deepcopy(policy), data, cfg, setting, seed
        if setting.channels_last:
            self.policy.to(memory_format=torch.channels_last)  # the conv weights (4-d parameters)
        self.model = torch.compile(self.policy) if setting.compile else self.policy
        self.opt = train_toy.make_optimizer(self.policy.parameters(), cfg.lr * train_toy.lr_factor(0.0, 0, cfg))
        self.gen = torch.Generator().manual_seed(seed)

    def step(self) -> torch.Tensor:
        batch = self.data.sample(self.gen)
        if self.setting.channels_last:
            batch = images_channels_last(batch)
        loss = self.model(batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.cfg.grad_clip)
        self.opt.step()
        return loss

    def first_step(self) -> dict:
        """The first step from the seeded state: its time, and loss, gradients and weights after it."""
        torch.manual_seed(self.seed)  # the flow noise and flow times
        with num_threads(self.setting.threads):
            t0 = time.perf_counter()
            loss = self.step()
            seconds = time.perf_counter() - t0
        params = list(self.policy.parameters())
        return {"seconds": seconds, "state": (loss.detach().clone(), [None if p.grad is None else p.grad.clone() for p in params],
                                              [p.detach().clone() for p in params])}

    def counted_step(self) -> dict:
        """The FLOPs of one step's forward pass and of the rest (backward, clipping, AdamW).
        A step of its own: under FlopCounterMode the backward pass gives some gradients that
        differ in the last bits from an uncounted step's, so a counted step is never compared."""
        torch.manual_seed(self.seed)
        batch = self.data.sample(self.gen)
        with num_threads(self.setting.threads):
            with flop_counter_mode() as forward:
                loss = self.model(batch)
            with flop_counter_mode() as backward:
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.cfg.grad_clip)
                self.opt.step()
        return {"flops_forward": forward.get_total_flops(), "flops_backward": backward.get_total_flops()}

    def timed_steps(self, steps: int) -> list[float]:
        times = []
        with num_threads(self.setting.threads):
            for _ in range(steps):
                t0 = time.perf_counter()
                self.step()
                times.append(time.perf_counter() - t0)
        return times


def compare(reference, state) -> dict:
    """Whether one step's (loss, gradients, weights) equal the reference's bit for bit, and the
    largest differences where they do not."""
    def same(x, y) -> bool:
        return (x is None) == (y is None) and (x is None or torch.equal(x, y))

    def max_diff(xs, ys) -> float:
        return max((0.0 if x is None and y is None else float("inf") if x is None or y is None
                    else float((x.float() - y.float()).abs().max()) for x, y in zip(xs, ys)), default=0.0)

    identical = same(reference[0], state[0]) and all(same(x, y) for i in (1, 2) for x, y in zip(reference[i], state[i]))
    return {"identical": identical, "loss_diff": float((reference[0] - state[0]).abs()),
            "grad_max_diff": max_diff(reference[1], state[1]), "weight_max_diff": max_diff(reference[2], state[2])}


def bench_row(row: str, demos: dict, settings: list[Setting], steps: int, seed: int, progress=None) -> dict:
    """One row: its FLOPs per step, then per setting the median step time and the comparison of
    its first step with a reference step of the first setting, the baseline (so the baseline's
    own comparison says whether a rerun reproduces it)."""
    policy, data, cfg = build_row(row, demos, seed)
    counted = Stepper(policy, data, cfg, settings[0], seed).counted_step()
    reference = Stepper(policy, data, cfg, settings[0], seed).first_step()
    out = {"label": paper_tables.ROWS[row].label, "variant": paper_tables.ROWS[row].variant,
           **counted, "flops": counted["flops_forward"] + counted["flops_backward"],
           "trainable_params": policy.parameter_counts()["trainable"], "settings": {}}
    for setting in settings:
        if progress:
            progress(setting.name)
        try:
            stepper = Stepper(policy, data, cfg, setting, seed)
            first = stepper.first_step()
            times = stepper.timed_steps(steps)
        except Exception as err:  # a setting this machine or torch cannot run is a finding, not a crash
            out["settings"][setting.name] = {"threads": setting.threads, "error": first_line(err)}
            continue
        out["settings"][setting.name] = {"threads": setting.threads, "first_step_s": first["seconds"],
                                         "median_s": float(np.median(times)), "times_s": times,
                                         **compare(reference["state"], first["state"])}
    return out


def first_line(err: BaseException) -> str:
    """'TypeName: the first line of its message'."""
    text = str(err).strip()
    return f"{type(err).__name__}: {text.splitlines()[0]}" if text else type(err).__name__


# ----------------------------------------------------------------------------- torch.compile
def compile_worker(row: str, steps: int, seed: int, threads: int) -> dict:
    """Runs in a process of its own: the eager baseline and torch.compile of one row."""
    settings = [Setting("baseline", threads), Setting("torch.compile", threads, compile=True)]
    return bench_row(row, demo_tables(seed), settings, steps, seed,
                     progress=lambda name: print(f"  {row}: {name}", file=sys.stderr, flush=True))


def run_compile(row: str, steps: int, seed: int, threads: int, timeout: float) -> dict:
    """``compile_worker`` in a fresh process with a fresh inductor cache and a time limit."""
    cache = tempfile.mkdtemp(prefix="bench_flops_inductor_")
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache}
    cmd = [sys.executable, os.path.abspath(__file__), "--compile-worker", row, "--steps", str(steps),
           "--seed", str(seed), "--threads", str(threads)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            cwd=ROOT, start_new_session=True)  # its own group: compile workers end with it
    t0 = time.time()
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return {"row": row, "error": f"did not finish within --compile-timeout={timeout:g} s "
                                     "(cold compile and the timed steps)"}
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    lines = stdout.strip().splitlines()
    if proc.returncode or not lines:
        errors = [ln for ln in stderr.splitlines() if "Error" in ln or "error" in ln] or stderr.strip().splitlines() or ["?"]
        return {"row": row, "error": f"the compile process exited with {proc.returncode}: {errors[-1].strip()}"}
    return {"row": row, "wall_s": time.time() - t0, **json.loads(lines[-1])}


# ----------------------------------------------------------------------------- report
def gflop(x: float) -> str:
    return f"{x / 1e9:.2f}"


def setting_cell(s: dict, base: dict) -> str:
    """'123.4 x1.05 same' (median ms, time over the baseline's, bit-identical?) or the error."""
    if "error" in s:
        return s["error"][:60]
    same = "same" if s["identical"] else f"diff {max(s['loss_diff'], s['grad_max_diff']):.0e}"
    ratio = f"x{s['median_s'] / base['median_s']:.2f}" if "median_s" in base else ""
    return f"{1000 * s['median_s']:8.1f} {ratio:>6s} {same}"


def render(result: dict) -> str:
    peak, rows, steps = result["peak"], result["rows"], result["steps"]
    lines = [f"{result['cores']} cores; load average (1 min) before the run: {result['load_before']:.2f} "
             "(other processes on the cores slow the multi-thread timings most)", "",
             f"Peak: float32 matmul {result['matmul_size']} x {result['matmul_size']} (torch.mm), median of "
             f"{result['matmul_reps']} after a warm-up", f"{'threads':>7s} {'GFLOP/s':>9s} {'ms':>8s}"]
    lines += [f"{n:7d} {p['flops_per_s'] / 1e9:9.1f} {1000 * p['median_s']:8.1f}" for n, p in peak.items()]
    top = max(peak)
    lines += ["", f"Training step against the peak: forward + backward + clip + AdamW, batch "
              f"{result['batch_size']}, tasks {result['tasks']}; median of {steps} steps at {top} threads",
              NOT_COUNTED,
              f"{'row':16s} {'fwd GFLOP':>9s} {'bwd GFLOP':>9s} {'GFLOP':>7s} {'ms/step':>8s} {'GFLOP/s':>8s} "
              f"{'% peak':>7s}"]
    for name, r in rows.items():
        base = r["settings"]["baseline"]
        if "error" in base:
            lines.append(f"{name:16s} {gflop(r['flops_forward']):>9s} {gflop(r['flops_backward']):>9s} "
                         f"{gflop(r['flops']):>7s} {base['error']}")
            continue
        rate = r["flops"] / base["median_s"]
        lines.append(f"{name:16s} {gflop(r['flops_forward']):>9s} {gflop(r['flops_backward']):>9s} "
                     f"{gflop(r['flops']):>7s} {1000 * base['median_s']:8.1f} {rate / 1e9:8.1f} "
                     f"{100 * rate / peak[top]['flops_per_s']:6.1f}%")
    names = [s for s in next(iter(rows.values()))["settings"]] if rows else []
    lines += ["", f"Variants of the step (adopted: none): median ms of {steps} steps, x time over the baseline, "
              "and whether loss, gradients and weights after one step are bit-identical to the baseline's "
              "('same'; else 'diff' and the largest loss or gradient difference). Baseline: a rerun of it.",
              f"{'row':16s} " + " ".join(f"{n:>22s}" for n in names)]
    for name, r in rows.items():
        base = r["settings"]["baseline"]
        lines.append(f"{name:16s} " + " ".join(f"{setting_cell(r['settings'][n], base):>22s}" for n in names))
    other = [n for n in names if n.startswith("threads=")]
    for n in other:
        t = rows[next(iter(rows))]["settings"][n]["threads"]
        rates = [r["flops"] / r["settings"][n]["median_s"] / peak[t]["flops_per_s"]
                 for r in rows.values() if "median_s" in r["settings"][n]]
        if rates:
            lines.append(f"{n}: {100 * min(rates):.1f}-{100 * max(rates):.1f}% of the {t}-thread peak over the rows")
    for c in result["compile"]:
        if "error" in c:
            lines.append(f"torch.compile ({c['row']}, own process, fresh inductor cache): {c['error']}")
            continue
        eager, comp = c["settings"]["baseline"], c["settings"]["torch.compile"]
        if "error" in comp:
            lines.append(f"torch.compile ({c['row']}): failed: {comp['error']}")
            continue
        lines.append(f"torch.compile ({c['row']}, own process, fresh inductor cache): first step (compile) "
                     f"{comp['first_step_s']:.1f} s; then {setting_cell(comp, eager).strip()} against eager "
                     f"{1000 * eager['median_s']:.1f} ms in that process (its flow noise: inductor's own random draws)")
    lines.append(f"torch.set_num_interop_threads: not varied ({torch.get_num_interop_threads()} here); it sizes the "
                 "inter-op pool (torch.jit.fork), which a step never uses, and can be set once per process")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- command line
def parse_rows(text: str, flag: str, first: str | None = None) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    if names == ["all"]:
        return list(paper_tables.ROWS)
    if names == ["none"] and flag == "--compile":
        return []
    if names == ["first"] and first is not None:
        return [first]
    extra = "; 'first' (the first of --rows) or 'none'" if flag == "--compile" else " or 'all'"
    bad = [n for n in names if n not in paper_tables.ROWS]
    if bad or not names:
        raise ValueError(f"{flag}={text!r}; accepted: comma-separated rows of {', '.join(paper_tables.ROWS)}{extra}")
    return list(dict.fromkeys(names))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0] + " Prints the CPU's matmul peak, each paper-tables row's "
                    "training-step FLOPs and FLOP/s as a fraction of it, and the step under other settings "
                    "(threads, channels_last, torch.compile) with whether each changes the numbers.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--rows", default="all", help="paper-tables rows, comma-separated, or 'all': "
                                                  + ", ".join(paper_tables.ROWS))
    ap.add_argument("--steps", type=int, default=3, help="timed steps per row and setting (after one untimed "
                                                         "first step, the one compared with the baseline)")
    ap.add_argument("--threads", type=int, nargs="+", default=sorted({1, os.cpu_count() or 1}),
                    help="thread counts for the peak and the step; the step's baseline runs at the largest")
    ap.add_argument("--compile", default="first", help="rows to run under torch.compile (own process each), "
                                                       "comma-separated; 'first': the first of --rows; 'none'")
    ap.add_argument("--compile-timeout", type=float, default=60.0,
                    help="seconds per torch.compile row, its cold compile included, before it is given up")
    ap.add_argument("--matmul-size", type=int, default=2048, help="side of the square matrices of the peak")
    ap.add_argument("--matmul-reps", type=int, default=5, help="timed products per thread count")
    ap.add_argument("--seed", type=int, default=0, help="seed of the weights, demos, batches and flow noise")
    ap.add_argument("--json", action="store_true", help="also print everything as one JSON line, last")
    ap.add_argument("--compile-worker", help=argparse.SUPPRESS)
    return ap


def check_args(args) -> None:
    for flag, value, low in (("--steps", args.steps, 1), ("--matmul-size", args.matmul_size, 16),
                             ("--matmul-reps", args.matmul_reps, 1)):
        if value < low:
            raise ValueError(f"{flag}={value}; accepted: an integer >= {low}")
    bad = [n for n in args.threads if n < 1]
    if bad:
        raise ValueError(f"--threads={bad[0]}; accepted: integers >= 1")
    if not args.compile_timeout > 0:
        raise ValueError(f"--compile-timeout={args.compile_timeout:g}; accepted: seconds > 0")


def main(argv=None) -> dict | None:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.compile_worker:
        print(json.dumps(compile_worker(args.compile_worker, args.steps, args.seed, max(args.threads))))
        return None
    try:
        check_args(args)
        rows = parse_rows(args.rows, "--rows")
        compile_rows = parse_rows(args.compile, "--compile", first=rows[0])
    except ValueError as err:
        ap.error(str(err))
    threads = sorted(set(args.threads))

    def say(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    say(f"peak: {args.matmul_size}^2 matmul at {threads} threads")
    peak = matmul_peak(threads, args.matmul_size, args.matmul_reps, args.seed)
    demos = demo_tables(args.seed)
    settings = settings_of(threads)
    results, t0 = {}, time.time()
    for i, row in enumerate(rows):
        say(f"[{i + 1}/{len(rows)}] {row} ({time.time() - t0:.0f}s so far)")
        results[row] = bench_row(row, demos, settings, args.steps, args.seed,
                                 progress=lambda name, row=row: say(f"  {row}: {name}"))
    compiled = []
    for row in compile_rows:
        say(f"torch.compile of {row} in its own process (up to {args.compile_timeout:g} s)")
        compiled.append(run_compile(row, args.steps, args.seed, max(threads), args.compile_timeout))
    cfg = row_config(rows[0], args.seed)
    result = {"peak": peak, "rows": results, "compile": compiled, "steps": args.steps,
              "matmul_size": args.matmul_size, "matmul_reps": args.matmul_reps, "batch_size": cfg.batch_size,
              "tasks": " + ".join(toy_env.TASKS[k].name for k in cfg.task_ids()), "seed": args.seed,
              "cores": os.cpu_count(), "load_before": load}
    print(render(result))
    if args.json:
        print(json.dumps(result, default=float))
    return result


if __name__ == "__main__":
    main()

"""Benchmark of the toy tasks: env steps per second with rendering, and demo collection time.

    python benchmarks/bench_env.py [--steps 20000] [--size 48] [--tasks all]

Prints, per task, the median over 5 repeats of env steps/s for one env on one core (random
actions, the 48 px observation rendered every step) and the wall time to collect 200 expert
demos. Targets: >= 2,000 steps/s and <= 30 s for 200 demos. This is a benchmark, not a
test: run it on a quiet machine.
"""
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as the target says
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

import cli_checks  # noqa: E402
import toy_env  # noqa: E402


def steps_per_second(task_id: str, steps: int, size: int) -> float:
    env = toy_env.make_env(task_id, image_size=size)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(steps, *env.action_space.shape)).astype(np.float32)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


@cli_checks.command
def main(argv=None) -> None:
    p = cli_checks.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=cli_checks.int_range(1), default=20000, help="env steps per repeat")
    p.add_argument("--size", type=cli_checks.int_range(16, 1024), default=toy_env.DEFAULT_IMAGE_SIZE, help="image size")
    p.add_argument("--repeats", type=cli_checks.int_range(1), default=5, help="repeats (the median is printed)")
    p.add_argument("--tasks", default="all", type=cli_checks.tasks_or_all, help="comma-separated task names, or 'all'")
    args = p.parse_args(argv)
    tasks = args.tasks
    print(f"{'task':<40} {'steps/s (median)':>17} {'200 demos (s)':>14} {'frames':>7}")
    for task_id in tasks:
        sps = statistics.median(steps_per_second(task_id, args.steps, args.size)
                                for _ in range(args.repeats))
        t0 = time.perf_counter()
        demos = toy_env.collect_demos(task_id, 200, seed=0, image_size=args.size)
        t_demo = time.perf_counter() - t0
        print(f"{task_id:<40} {sps:>17,.0f} {t_demo:>14.1f} {len(demos):>7}")


if __name__ == "__main__":
    main()

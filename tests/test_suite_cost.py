"""The README's benchmark numbers: suite_cost's lines and bench_flops's table are what they print (kept)."""
import os

from benchmarks import suite_cost

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_readme_cost_lines_are_what_the_benchmark_prints(capsys):
    readme = open(os.path.join(ROOT, "README.md")).read()
    for argv in ([], ["--seeds", "10", "--tables", "main", "window", "--workers", "2"]):
        suite_cost.main(argv)
        lines = capsys.readouterr().out.strip().splitlines()
        assert len(lines) == 5
        for line in lines:
            assert line in readme, line


def test_readme_flops_table_is_the_committed_benchmark_output():
    """The README's FLOP/s table is bench_flops.py's output kept in results/bench_flops.md, line for line."""
    readme = open(os.path.join(ROOT, "README.md")).read()
    kept = open(os.path.join(ROOT, "results", "bench_flops.md")).read()
    start = readme.index("The training step against this CPU's limit")
    block = readme[readme.index("```\n", start) + 4: readme.index("\n```", readme.index("```\n", start) + 4)]
    assert len(block.splitlines()) > 20
    for line in block.splitlines():
        assert line in kept, line

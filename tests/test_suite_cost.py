"""benchmarks/suite_cost.py: the README's cost lines are what it prints from the committed records."""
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

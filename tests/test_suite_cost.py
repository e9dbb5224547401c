"""The benchmark numbers of docs/benchmarks.md: suite_cost's lines are what it prints, the
targets it says are missed or met are, and bench_flops's claims are its kept output's
(results/bench_flops.md)."""
import os

from benchmarks import suite_cost

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAGE = os.path.join(ROOT, "docs", "benchmarks.md")
ARGVS = ([], ["--seeds", "10", "--tables", "main", "window", "--workers", "2"])


def printed(capsys, argv) -> list[str]:
    suite_cost.main(argv)
    return capsys.readouterr().out.strip().splitlines()


def test_docs_cost_lines_are_what_the_benchmark_prints(capsys):
    text = open(PAGE).read()
    for argv in ARGVS:
        lines = printed(capsys, argv)
        assert len(lines) == 5
        for line in lines:
            assert line in text, line


def test_the_targets_the_page_names_are_missed_and_met_as_it_says(capsys):
    """'misses the target of 1,800 min of jobs for the whole suite ... meets the one of 110 min
    of wall clock for one seed of the main and window tables on 2 workers'."""
    text = open(PAGE).read()
    assert "misses the target of 1,800 min" in text and "meets the one of 110 min" in text
    whole = printed(capsys, ARGVS[0])
    after = int(whole[3].split("after ")[1].split(" ")[0])
    assert after > 1800
    one_seed = printed(capsys, ARGVS[1])
    wall = int(one_seed[4].split(": ")[1].split(" min")[0])
    assert wall <= 110


def test_the_flops_output_is_linked_not_copied_and_every_variant_differs():
    """docs/benchmarks.md links bench_flops.py's kept output and says 'none is adopted: each
    changes numbers in the last bits (marked diff)': every variant cell of the kept output is
    'diff', the baseline's rerun 'same'."""
    text = open(PAGE).read()
    kept = open(os.path.join(ROOT, "results", "bench_flops.md")).read().splitlines()
    assert "(../results/bench_flops.md)" in text
    head = next(i for i, line in enumerate(kept) if line.startswith("row ") and "baseline" in line)
    rows = [line for line in kept[head + 1:] if line and not line.startswith(("threads=1:", "torch.", "```"))]
    rows = rows[:next((i for i, r in enumerate(rows) if r.startswith(("threads", "torch"))), len(rows))]
    assert len(rows) >= 10
    for row in rows:
        assert row.count(" same") == 1 and row.count(" diff ") == 2, row
    for row in rows:  # linked, not copied
        assert row not in text, row


def test_the_paper_tables_budget_misses_are_misses(capsys):
    """docs/paper_tables.md: the suite misses 'the main and window tables on three seeds within
    90 minutes and the whole suite within 4 hours on 2 cores'."""
    text = " ".join(open(os.path.join(ROOT, "docs", "paper_tables.md")).read().split())
    assert "misses the targets of the main and window tables on three seeds within 90 minutes" in text
    assert "the whole suite within 4 hours on 2 cores" in text
    wall = lambda lines: int(lines[4].split(": ")[1].split(" min")[0])  # noqa: E731
    assert wall(printed(capsys, ARGVS[0])) > 4 * 60
    assert wall(printed(capsys, ARGVS[1])) > 90  # one seed of the two tables already

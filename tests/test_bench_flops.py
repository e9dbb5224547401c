"""Tests of benchmarks/bench_flops.py: one row, one step, counted and tabled; bad flags are refused."""
import pytest

from benchmarks import bench_flops as bf


def test_one_row_one_step_has_flops_and_every_column(capsys):
    result = bf.main(["--rows", "frame", "--steps", "1", "--threads", "1", "--compile", "none",
                      "--matmul-size", "128", "--matmul-reps", "1"])
    row = result["rows"]["frame"]
    assert row["flops_forward"] > 0 and row["flops_backward"] > 0
    assert row["flops"] == row["flops_forward"] + row["flops_backward"]
    assert row["settings"]["baseline"]["identical"]  # a rerun of the baseline reproduces it
    out = capsys.readouterr().out
    for column in ("threads", "GFLOP/s", "fwd GFLOP", "bwd GFLOP", "ms/step", "% peak", "baseline",
                   "channels_last", "elementwise ops", "not counted"):
        assert column in out
    assert "\nframe " in out


def test_the_cpu_attention_kernels_are_counted():
    # FlopCounterMode does not list them: without the mapping a transformer's attention counts 0
    import torch
    q = torch.randn(2, 4, 8, 16, requires_grad=True)
    with bf.flop_counter_mode() as counter:
        torch.nn.functional.scaled_dot_product_attention(q, q, q).sum().backward()
    assert counter.get_total_flops() > 0


@pytest.mark.parametrize("flags, message", [
    (["--rows", "frame,nope"], "--rows='frame,nope'; accepted: comma-separated rows of frame, raw_last4"),
    (["--compile", "nope"], "--compile='nope'; accepted: comma-separated rows of frame"),
    (["--steps", "0"], "--steps=0; accepted: an integer >= 1"),
    (["--threads", "0"], "--threads=0; accepted: integers >= 1"),
])
def test_a_bad_flag_value_is_refused_with_what_is_accepted(capsys, flags, message):
    with pytest.raises(SystemExit):
        bf.main(flags)
    assert message in capsys.readouterr().err

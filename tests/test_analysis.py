"""Hand-computed checks of the consistency metrics: ICC-L2 (paper Eq. icc_l2), P_switch
(appendix, mode switching) and the binomial confidence interval."""
import numpy as np
import pytest

import evaluation


def test_icc_of_identical_overlap_is_zero():
    rng = np.random.default_rng(0)
    chunk = rng.normal(size=(8, 3))
    # The chunk planned at t + r, shifted by r, agrees with the first one on the overlap.
    nxt = np.concatenate([chunk[4:], rng.normal(size=(4, 3))])
    assert evaluation.icc_l2(chunk, nxt, r=4) == 0.0


def test_icc_by_hand():
    a = np.zeros((4, 2))
    b = np.zeros((4, 2))
    b[0] = [1.0, 0.0]  # overlaps a[2]: squared distance 1
    b[1] = [0.0, 2.0]  # overlaps a[3]: squared distance 4
    assert evaluation.icc_l2(a, b, r=2) == pytest.approx((1 + 4) / 2)


def test_icc_rejects_bad_r():
    with pytest.raises(ValueError, match="r=8.*accepted: 1 <= r < H = 8"):
        evaluation.icc_l2(np.zeros((8, 3)), np.zeros((8, 3)), r=8)


@pytest.mark.parametrize("m", [1, 2, 3, 4, 7])
def test_uniform_intents_switch_with_one_minus_one_over_m(m):
    p = np.full(m, 1.0 / m)
    assert evaluation.p_switch(p, p) == pytest.approx(1 - 1 / m)
    assert evaluation.p_switch_theory(m) == pytest.approx(1 - 1 / m)


def test_committed_intents_never_switch_and_opposite_ones_always_do():
    assert evaluation.p_switch([1, 0], [1, 0]) == 0.0
    assert evaluation.p_switch([1, 0], [0, 1]) == 1.0


def test_intent_distribution_from_chunk_intents():
    p = evaluation.intent_distribution([0, 0, 1, -1], num_intents=3)  # -1 (no heading) is left out
    np.testing.assert_allclose(p, [2 / 3, 1 / 3, 0])
    assert np.isnan(evaluation.intent_distribution([-1, -1], num_intents=2)).all()


def test_rollout_switch_rate_counts_changes_between_decisions():
    # two chunks toward different intents are one switch; undecided chunks are skipped
    assert evaluation.switch_rate([(0, 1), (1, 1), (1, -1), (0, 0)]) == pytest.approx(1 / 3)
    assert np.isnan(evaluation.switch_rate([]))


def test_wilson_interval():
    lo, hi = evaluation.wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert evaluation.wilson_interval(0, 10)[0] == 0.0

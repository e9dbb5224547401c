"""Training, closed-loop evaluation and the mode-switching analysis of IntentVLA-mini.

Written so far: the consistency metrics of the paper's appendix (ICC-L2, P_switch) and the
binomial confidence interval. The training loop, the closed-loop evaluation and the
command-line main job (issue "Training, closed-loop evaluation and the headline comparison")
are not written yet; until they are, the README's first command draws the toy tasks.
"""
from __future__ import annotations

import math
from typing import Iterable

import numpy as np


# ----------------------------------------------------------------------------- metrics
def icc_l2(chunk_t: np.ndarray, chunk_next: np.ndarray, r: int) -> float:
    """Inter-chunk consistency error of two chunks planned r steps apart (paper Eq. icc_l2):

        ICC_t = 1 / (H - r) * sum_{j=r}^{H-1} || a_{t+j}^{(t)} - a_{t+j}^{(t+r)} ||_2^2

    ``chunk_t[j]`` is the action for time t + j planned at t, and ``chunk_next[j - r]`` the
    action for the same time planned at t + r. Lower is more consistent."""
    chunk_t = np.asarray(chunk_t, dtype=np.float64)
    chunk_next = np.asarray(chunk_next, dtype=np.float64)
    if chunk_t.shape != chunk_next.shape or chunk_t.ndim != 2:
        raise ValueError(f"chunks have shapes {chunk_t.shape} and {chunk_next.shape}; "
                         "accepted: two arrays of the same shape (H, d_a)")
    h = chunk_t.shape[0]
    if not 1 <= r < h:
        raise ValueError(f"r={r}; accepted: 1 <= r < H = {h}")
    diff = chunk_t[r:] - chunk_next[: h - r]
    return float((diff ** 2).sum(axis=1).mean())


def p_switch(p_t: Iterable[float], p_next: Iterable[float]) -> float:
    """Probability that two independently sampled chunks head for different intents
    (appendix, mode switching):  P_switch(t, r) = 1 - sum_z p_t(z) p_{t+r}(z)."""
    p_t = np.asarray(p_t, dtype=np.float64)
    p_next = np.asarray(p_next, dtype=np.float64)
    return float(1.0 - (p_t * p_next).sum())


def p_switch_theory(m: int) -> float:
    """P_switch when p_t = p_{t+r} is uniform over M plausible intents: 1 - 1/M."""
    return 1.0 - 1.0 / m


def intent_distribution(chunk_intents: Iterable[int], num_intents: int) -> np.ndarray:
    """Empirical p(z) over ``num_intents`` ids from the intents of sampled chunks.

    Chunks that head nowhere (``chunk_intent`` -1) are left out; all NaN if none is left."""
    ids = np.asarray(list(chunk_intents), dtype=np.int64)
    ids = ids[ids >= 0]
    if ids.size == 0:
        return np.full(num_intents, np.nan)
    return np.bincount(ids, minlength=num_intents)[:num_intents] / ids.size


def switch_rate(pairs: Iterable[tuple[int, int]]) -> float:
    """Fraction of consecutive decisions (intent at t, intent at t + r) whose chunks head for
    different intents; pairs with an undecided chunk (-1) are skipped. NaN if none is left."""
    kept = [(a, b) for a, b in pairs if a >= 0 and b >= 0]
    if not kept:
        return float("nan")
    return float(np.mean([a != b for a, b in kept]))


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for z = 1.96)."""
    if n <= 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))

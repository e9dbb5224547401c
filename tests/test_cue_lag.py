"""Tests of the cue lag (toy_env.CUE_LAG_NOTE): cue lag 1 leaves the original tasks exactly
as they were, the step limit grows with the lag, and at lag L the L frames ending at every
decision that needs the cue are the same for every intent while frame t-L tells them apart."""
import hashlib

import gymnasium as gym
import numpy as np
import pytest

import toy_env

TASK_IDS = list(toy_env.TASKS)
ALIAS_TOL = 1.0  # as in test_toy_env.py: float rounding of identical states, in 0..255 levels

# Digests of expert episodes (seeds 0 and 1), a perturbed expert episode (seed 2, perturb 0.3)
# and a random-action episode run to its end (seed 3), computed with the code as it was before
# the cue lag existed: the default must reproduce frames, proprio, actions, geometry and infos
# bit for bit, and end (success or truncation) at the same step.
BEFORE_CUE_LAG = {
    "MoveBlockOutAndBack": ("276a3cd07ab80b84", "fc3737cd40c9bbe3", "8503b5823c5e0ee7", "e718b2a8d7415249"),
    "CookAndReturn": ("4447ce9e023977c1", "7d950f618d9df8fe", "06a0ee7047a3c205", "124a11b29c8783b6"),
    "MoveBlockToOtherGrid": ("b9cd513298cb50a4", "8329bd9282a9ffbc", "9dd6828c2980366c", "9b95af38af6c50c3"),
    "MoveBlockToOppositeGrid": ("d4fd3cd2dfa61a73", "ae469736d3c5aba3", "8c37b380151b5a13", "b8f532dd2483b44f"),
}


def _expert_digest(task, seed, perturb=0.0, **env_kwargs):
    records, success = toy_env.run_expert_episode(task, seed, perturb=perturb, **env_kwargs)
    h = hashlib.sha256()
    for r in records:
        for a in (r["obs"]["image"], r["obs"]["proprio"], r["action"], r["geometry"]):
            h.update(np.ascontiguousarray(a).tobytes())
        h.update(repr(sorted(r["info"].items())).encode())
    h.update(repr((len(records), success)).encode())
    return h.hexdigest()[:16]


def _random_digest(task, seed, **env_kwargs):
    env = toy_env.make_env(task, **env_kwargs)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    h, n = hashlib.sha256(), 0
    while True:
        obs, _, term, trunc, info = env.step(rng.uniform(-1, 1, 3))
        n += 1
        h.update(obs["image"].tobytes())
        h.update(obs["proprio"].tobytes())
        h.update(repr(sorted(info.items())).encode())
        if term or trunc:
            break
    h.update(repr((n, term, trunc)).encode())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("name", sorted(BEFORE_CUE_LAG))
@pytest.mark.parametrize("env_kwargs", [{}, {"cue_lag": None}, {"cue_lag": 1}])
def test_default_cue_lag_keeps_the_original_tasks_bit_for_bit(name, env_kwargs):
    got = (_expert_digest(name, 0, **env_kwargs), _expert_digest(name, 1, **env_kwargs),
           _expert_digest(name, 2, perturb=0.3, **env_kwargs), _random_digest(name, 3, **env_kwargs))
    assert got == BEFORE_CUE_LAG[name]


@pytest.mark.parametrize("bad", [-1, 0, 2.5, True, "8", 101])
def test_bad_cue_lag_is_refused_with_the_accepted_values(bad):
    with pytest.raises(ValueError, match=r"cue_lag=.*accepted: None or an int in \[1, 100\]"):
        toy_env.make_env("MoveBlockOutAndBack", cue_lag=bad)


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_benchmark_lag_is_longer_than_four_and_the_step_limit_grows_with_it(task_id):
    spec = toy_env.TASKS[task_id]
    assert spec.benchmark_cue_lag > 4
    assert spec.step_limit(1) == spec.max_episode_steps
    assert spec.step_limit(spec.benchmark_cue_lag) > spec.max_episode_steps
    for lag in (1, spec.benchmark_cue_lag):
        env = gym.make(task_id, cue_lag=lag)  # the gymnasium route, not only make_env
        env.reset(seed=0)
        n = 0
        while True:  # an open gripper that never moves: never succeeds, so it is truncated
            _, _, term, trunc, _ = env.step(np.concatenate(
                [np.r_[body.position, -1.0] for body in env.unwrapped.agents]))
            n += 1
            if term or trunc:
                break
        assert trunc and not term and n == spec.step_limit(lag)


def hold_rows(task_id, seed, cue_lag, options=None):
    """One expert episode at ``cue_lag``: per step the frame, proprio, info and how many frames
    of the cue-hiding stretch the frame closes (``hold_steps``)."""
    env = toy_env.make_env(task_id, cue_lag=cue_lag)
    obs, info = env.reset(seed=seed, options=options)
    u, rows = env.unwrapped, []
    while True:
        rows.append(dict(image=obs["image"].astype(np.float32), proprio=obs["proprio"], info=info,
                         hold_steps=u.hold_steps))
        obs, _, term, trunc, info = env.step(toy_env.expert_action(env))
        if term or trunc:
            return rows, bool(info["is_success"])


@pytest.mark.parametrize("task_id", TASK_IDS)
@pytest.mark.parametrize("which", ["benchmark", "short"])
def test_at_cue_lag_L_the_last_L_frames_before_a_decision_show_no_intent(task_id, which):
    """In one layout, every intent's decision after the cue-hiding stretch (the step at which
    the stretch reaches L frames) is preceded by L frames (the decision frame included) that
    are the same for all intents, pixels and proprio, and all marked ambiguous; the frame
    before them (t - L) differs between intents: the lag is L, not shorter, not longer."""
    spec = toy_env.TASKS[task_id]
    check_lag_hides_the_intent(task_id, spec.benchmark_cue_lag if which == "benchmark" else 3)


def suite_lags() -> list[tuple[str, int]]:
    """Every (task, cue lag) the paper-tables suite trains at, other than the benchmark lags."""
    from benchmarks.paper_tables import spec as suite
    pairs = {(task, lag) for table in suite.TABLES.values() for group in table.groups
             for task in suite.group_tasks(group) for lag in table.cue_lags
             if lag not in (0, toy_env.TASKS[task].benchmark_cue_lag)}
    return sorted(pairs)


@pytest.mark.parametrize("task_id, lag", suite_lags())
def test_at_every_lag_the_suite_runs_the_last_L_frames_show_no_intent(task_id, lag):
    """The same at the lags of the lag sweep, the window-reach table and the lag-1 table."""
    check_lag_hides_the_intent(task_id, lag)


def check_lag_hides_the_intent(task_id: str, lag: int) -> None:
    spec = toy_env.TASKS[task_id]
    for seed in range(2):
        decisions = []  # (destination, frames t-L .. t, proprio t-L .. t)
        for options in toy_env.intent_options(task_id):
            rows, success = hold_rows(task_id, seed, lag, options)
            assert success
            steps = [t for t, r in enumerate(rows) if r["hold_steps"] == lag]
            assert len(steps) == (spec.holds if options is None else 1)
            for t in steps:
                assert t >= lag
                window = rows[t - lag:t + 1]
                assert all(r["info"]["ambiguous"] for r in window[1:])
                decisions.append((rows[t]["info"]["destination"], np.stack([r["image"] for r in window]),
                                  np.stack([r["proprio"] for r in window])))
        assert len({d for d, _, _ in decisions}) >= 2
        for i, (dest_a, img_a, prop_a) in enumerate(decisions):
            for dest_b, img_b, prop_b in decisions[i + 1:]:
                if dest_a == dest_b:
                    continue
                assert np.abs(img_a[1:] - img_b[1:]).max() <= ALIAS_TOL
                assert np.abs(prop_a[1:] - prop_b[1:]).max() <= 1e-5
                assert np.abs(img_a[0] - img_b[0]).max() > ALIAS_TOL


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_expert_succeeds_at_the_benchmark_lag(task_id):
    """At the benchmark lag too (99% of 200 seeds at lag 1 is test_toy_env's test)."""
    lag = toy_env.TASKS[task_id].benchmark_cue_lag
    wins = sum(toy_env.run_expert_episode(task_id, s, cue_lag=lag)[1]
               for s in toy_env.episode_seeds(0, 100))
    assert wins >= 99


def test_window_coverage_shows_the_three_contrasts():
    """benchmarks/window_coverage.py on 3 layouts: at the benchmark lags, last-4 misses rows
    that 16 frames recover (MoveBlockOutAndBack), 4-of-16 misses the flash that 16 consecutive
    frames see (PickFlashedBlock), and only K = 24 reaches the cue 20 steps back
    (MoveBlockToOppositeGrid at L = 20); the frame alone recovers nothing."""
    import importlib.util
    import os
    path = os.path.join(os.path.dirname(os.path.dirname(__file__)), "benchmarks", "window_coverage.py")
    spec = importlib.util.spec_from_file_location("window_coverage", path)
    wc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(wc)
    lags = {"MoveBlockOutAndBack": 0, "PickFlashedBlock": 0, "MoveBlockToOppositeGrid": 20}  # 0: benchmark lag
    cov = {name: wc.coverage(wc.layout_episodes(name, 3, lag or toy_env.TASKS[toy_env.resolve_task(name)].benchmark_cue_lag))
           for name, lag in lags.items()}
    assert cov["MoveBlockOutAndBack"]["last4"] < 0.9 and cov["MoveBlockOutAndBack"]["last16"] == 1.0
    assert cov["PickFlashedBlock"]["4of16"] < cov["PickFlashedBlock"]["last16"] - 0.3
    assert cov["MoveBlockToOppositeGrid"]["last16"] < 1.0 == cov["MoveBlockToOppositeGrid"]["last24"]
    assert all(c["frame"] == 0.0 for c in cov.values())

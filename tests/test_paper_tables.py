"""Tests of benchmarks/paper_tables.py and of the switches its rows use.

* The renderer on fixed records: cells are mean +- sample sd over seeds of per-seed averages
  (hand-computed here), family columns average their tasks per seed first.
* The ablation switches change what they claim to: the fusion-only row has no evidence token,
  the current-frame-only row's history encoder sees one frame, the faithful memory bank holds
  q_psi's entries and follows q_psi as it trains.
* The suite's FAST mode runs every table's code path end to end, and a second call reads every
  finished job back instead of training it again.
"""
import dataclasses
import json
import math
import os
import re
import shutil
import time
import types

import numpy as np
import pytest
import torch

import intentvla_mini as ivm
import intentvla_policy as ivp
import run_utils
import toy_env
import train_toy as tt
from benchmarks import paper_tables as pt
from test_model import build, make_demos, obs_of, tiny

OUT_AND_BACK, COOK = "IntentVLAMini/MoveBlockOutAndBack-v0", "IntentVLAMini/CookAndReturn-v0"


def record(row, task, seed, success, group="back_and_forth", **kw):
    return {"row": row, "task": task, "seed": seed, "success_rate": success, "group": group, "cue_lag": 0,
            "replan": 4, "n_episodes": 50, "train_steps_per_s": 10.0, **kw}


def test_cell_is_mean_and_sample_sd_over_seeds():
    assert pt.cell([0.5, 0.7]) == "0.60 ± 0.14"  # sd = sqrt(((0.1)^2 + (0.1)^2) / 1) = 0.1414
    assert pt.cell([0.9]) == "0.90"  # one seed: the mean alone
    assert pt.cell([]) == "-" and pt.cell([float("nan")]) == "-"
    m, sd, n = pt.mean_sd([0.2, 0.4, 0.9])
    assert (round(m, 6), round(sd, 6), n) == (0.5, round(math.sqrt((0.09 + 0.01 + 0.16) / 2), 6), 3)


def test_family_cells_average_tasks_per_seed_then_over_seeds():
    records = [record("intent", OUT_AND_BACK, 10, 0.8), record("intent", COOK, 10, 0.6),
               record("intent", OUT_AND_BACK, 11, 1.0), record("intent", COOK, 11, 0.6),
               record("intent", OUT_AND_BACK, 12, 0.2)]  # seed 12 lacks CookAndReturn: left out
    assert pt.per_seed(records, "success_rate", [OUT_AND_BACK, COOK]) == [pytest.approx(0.7), pytest.approx(0.8)]
    table = pt.Table("t", ("intent",), groups=("back_and_forth",))
    family = pt.render_grid(records, dataclasses.replace(table, groups=("back_and_forth", "crossing_path")))
    # per-seed family means 0.7 and 0.8 -> 0.75 +- 0.07; crossing_path has no record
    assert family[2] == "| IntentVLA-mini (K = 16) | 0.75 ± 0.07 | - | - | 10.0 ± 0.0 |"
    by_task = pt.render_grid(records, table)
    assert by_task[0] == "| row | MoveBlockOutAndBack | CookAndReturn | mean | training steps/s |"
    # OutAndBack over three seeds: 0.8, 1.0, 0.2 -> 0.67 +- 0.42
    assert by_task[2].startswith("| IntentVLA-mini (K = 16) | 0.67 ± 0.42 | 0.60 ± 0.00 | 0.75 ± 0.07 |")


def test_a_table_averages_only_the_seeds_on_which_every_row_finished():
    table = pt.Table("t", ("frame", "intent"), groups=("back_and_forth",))
    both = [record(row, task, seed, 0.5) for row in ("frame", "intent") for task in (OUT_AND_BACK, COOK)
            for seed in (10, 11)]
    extra = [record("intent", OUT_AND_BACK, 12, 0.9), record("intent", COOK, 12, 0.9)]  # frame not run on 12
    assert pt.complete_seeds(both + extra, table) == [10, 11]
    other_jobs = [record("oracle", COOK, 10, 1.0), record("frame", COOK, 10, 1.0, replan=1),  # other row, other r,
                  record("frame", COOK, 10, 1.0, group="CookAndReturn")]  # the same task in another table's group
    recs, partly = pt.table_records(both + extra + other_jobs, table)
    assert sorted({(r["row"], r["seed"]) for r in recs}) == [(row, s) for row in ("frame", "intent") for s in (10, 11)]
    assert partly == []
    recs, partly = pt.table_records(extra, table)  # no seed complete: what there is, said so
    assert recs == extra and partly[0].startswith("Partly run")


def test_jobs_are_shared_between_tables_and_split_by_group_or_row():
    tables = {n: pt.TABLES[n] for n in ("main", "window", "encoder")}
    jobs = pt.jobs_to_run(tables, [10])
    assert len(jobs) == 4 * (7 + 2 + 1)  # window and encoder reuse main's K = 16 jobs
    assert {j.group for j in pt.jobs_to_run(tables, [10], groups=["bimanual"])} == {"bimanual"}
    some = pt.jobs_to_run(tables, [10, 11], rows=["frame", "intent_k8"])
    assert sorted({(j.row, j.seed) for j in some}) == [("frame", 10), ("frame", 11), ("intent_k8", 10), ("intent_k8", 11)]
    assert len(pt.jobs_to_run({"lag_sweep": pt.TABLES["lag_sweep"]}, [10], rows=["intent"])) == 7  # one per lag


def test_icc_families_average_only_the_cells_both_rows_measured():
    """A family's ICC-L2 compares the rows on the same (seed, task) cells: a task where
    4-of-16 has no decision pair is left out of both sides, and the pairs are counted."""
    icc = lambda mean, n: {k: mean for k in ("icc_l2_mean", "icc_l2_p90", "icc_l2_std", "icc_l2_xy_mean",  # noqa: E731
                                              "icc_l2_xy_p90")} | {"n_icc_pairs": n}
    nan = icc(float("nan"), 0)
    recs = [record("raw_uniform", OUT_AND_BACK, 10, 0.5, **icc(0.4, 10)), record("intent", OUT_AND_BACK, 10, 0.5, **icc(0.3, 20)),
            record("raw_uniform", COOK, 10, 0.5, **nan), record("intent", COOK, 10, 0.5, **icc(2.0, 5))]
    lines = pt.render_icc(recs)
    family = next(line for line in lines if line.startswith("| back_and_forth |"))
    assert family.startswith("| back_and_forth | 0.400 → 0.300 (-25%) |") and family.endswith("| 10 / 20 |")
    assert next(line for line in lines if line.startswith("| CookAndReturn |")) == "| CookAndReturn | - | - | - | - | - | 0 / 0 |"


def test_claims_say_reproduces_or_not_with_the_numbers():
    rows = {"frame": 0.1, "raw_last4": 0.12, "raw_uniform": 0.3, "memory": 0.2, "memory_gphi": 0.25,
            "intent": 0.6, "oracle": 0.7}
    records = [record(row, task, 10, value, group=toy_env.TASKS[task].family)
               for row, value in rows.items() for task in toy_env.TASKS]
    lines = pt.main_claims(records, pt.TABLES["main"])
    assert all("**reproduces**" in line for line in lines), lines
    records = [r if r["row"] != "oracle" else {**r, "success_rate": 0.5} for r in records]
    oracle_line = next(line for line in pt.main_claims(records, pt.TABLES["main"]) if line.startswith("- oracle"))
    assert "**does NOT reproduce**" in oracle_line and "oracle 0.50" in oracle_line and "0.60" in oracle_line
    assert "not measured yet" in pt.main_claims([], pt.TABLES["main"])[0]
    # partly run: a relation reads only the (seed, task) cells all its rows ran, so frame-only's
    # other families (here 0.9, far from last-4) do not enter the tie of frame-only and last-4
    partial = [r if r["row"] != "frame" or r["group"] == "back_and_forth" else {**r, "success_rate": 0.9}
               for r in records if r["row"] != "raw_last4" or r["group"] == "back_and_forth"]
    tie = pt.main_claims(partial, pt.TABLES["main"])[0]
    assert "**reproduces**" in tie and "(0.10 vs 0.12" in tie, tie


def test_the_targets_weigh_intentvla_mini_against_its_ceiling_and_the_baselines():
    """The targets table: within 0.08 of the oracle on every family, above 4-of-16 on every
    family, above both banks, and within 0.10 of the oracle at both lags of the lag sweep's
    task; each line says which and reads the main table's records beside its own."""
    other_grid = "IntentVLAMini/MoveBlockToOtherGrid-v0"
    main = {"raw_uniform": 0.3, "memory": 0.2, "memory_gphi": 0.25, "intent": 0.85, "oracle": 0.9}
    records = [record(row, task, seed, value, group=toy_env.TASKS[task].family)
               for row, value in main.items() for task in toy_env.TASKS for seed in (20, 21, 22)]
    lagged = [{**record(row, other_grid, seed, value, group="MoveBlockToOtherGrid"), "cue_lag": lag}
              for lag, values in ((8, {"intent": 0.86, "oracle": 0.9}), (12, {"intent": 0.6, "oracle": 0.9}))
              for row, value in values.items() for seed in (20, 21, 22)]
    section = pt.table_section("targets", pt.TABLES["targets"], records + lagged, pt.training_spreads(records + lagged))
    lines = {line.split(":")[0]: line for line in section if line.startswith("- ")}
    assert len(lines) == 4
    assert "**reproduces**" in lines["- IntentVLA-mini within 0.08 of the oracle on each family's mean"]
    assert "**reproduces**" in lines["- IntentVLA-mini above 4-of-16 on every family"]
    assert "0.85 vs 0.20 (q_psi bank), 0.85 vs 0.25 (g_phi bank)" in lines["- IntentVLA-mini above both memory banks on the mean"]
    lag_line = lines["- K = 16 within 0.10 of the oracle on MoveBlockToOtherGrid at L = 8 and L = 12"]
    assert "**does NOT reproduce**" in lag_line and "L = 8: 0.86 vs 0.90, L = 12: 0.60 vs 0.90" in lag_line
    assert "| IntentVLA-mini (K = 16) | 0.86 ± 0.00 | 0.60 ± 0.00 |" in section
    # a main-table row run on seed 20 alone leaves the main table one complete seed; the
    # target lines still read every seed, since they pair their cells themselves
    frame20 = [record("frame", task, 20, 0.1, group=toy_env.TASKS[task].family) for task in toy_env.TASKS]
    assert [r["seed"] for r in pt.table_records(records + frame20, pt.TABLES["main"])[0]] == [20] * (6 * 8)
    assert pt.table_section("targets", pt.TABLES["targets"], records + frame20 + lagged,
                            pt.training_spreads(records + lagged)) == section
    assert all("not measured yet" in line for line in pt.table_section("targets", pt.TABLES["targets"], [], {})
               if line.startswith("- "))
    # partly run: each relation pairs its rows on the (seed, task) cells both ran
    partial = [r for r in records if not (r["row"] == "oracle" and (r["seed"] != 20 or r["group"] != "bimanual"))]
    partial += [record("intent", "IntentVLAMini/HandOverRoller-v0", 23, 0.0, group="bimanual")]  # no oracle beside it
    line = next(c.line() for c in pt.target_claim_list(partial, pt.TABLES["main"], [], pt.TABLES["targets"])
                if c.words.startswith("IntentVLA-mini within"))
    assert "bimanual 0.85 vs 0.90" in line and "back_and_forth nan vs nan" in line
    reach = pt.family_claim(
        [{**record(row, "IntentVLAMini/MoveBlockToOppositeGrid-v0", s, v, group="MoveBlockToOppositeGrid"), "cue_lag": 20}
         for row, v in (("intent_k8", 0.3), ("intent", 0.35), ("intent_k24", 0.8)) for s in (20, 21, 22)],
        pt.TABLES["window_reach"], "window_reach")
    assert reach.startswith("- K = 24 above K = 16 and K = 8 where only 24 frames reach the cue: **reproduces**")


def side(p, episodes, seeds=1, spread=None, cells=1):
    return pt.Side((p,) * cells, seeds, episodes, spread)


def test_claims_weigh_each_gap_against_two_binomial_standard_errors():
    # 0.5 and 0.4 on 100 episodes each: band = 2 sqrt(0.25/100 + 0.24/100) = 0.14 > 0.1
    assert pt.noise(side(0.5, 100), side(0.4, 100)) == pytest.approx(0.14)
    assert pt.check_relations([(side(0.5, 100), ">", side(0.4, 100))])[0] == pt.NOISE
    assert pt.check_relations([(side(0.5, 400), ">", side(0.4, 400))]) == (True, "noise band ±0.07 (binomial)")
    assert pt.check_relations([(side(0.4, 400), ">", side(0.5, 400))])[0] is False
    assert pt.check_relations([(side(0.4, 400), ">=", side(0.45, 400))])[0] is True  # "at or above": a tie holds
    assert pt.check_relations([(side(0.4, 400), "~", side(0.5, 400))])[0] is False
    chain = [(side(0.5, 400), ">", side(0.2, 400)), (side(0.55, 400), ">", side(0.5, 400))]  # second within noise
    assert pt.check_relations(chain) == (pt.NOISE, "noise bands ±0.06 (binomial), ±0.07 (binomial)")
    assert pt.check_relations([(pt.Side((), 0, 0), ">", side(0.5, 400))])[0] is None
    assert "**within noise, not resolved**" in pt.verdict(pt.NOISE, "c", "n")


def test_a_within_d_target_holds_on_the_point_estimate_and_fails_only_beyond_its_band():
    """('within', d): a at most d below b. Band of 0.80 vs 0.90 on 400 episodes: 0.05."""
    within = ("within", 0.08)
    assert pt.check_relations([(side(0.85, 400), within, side(0.90, 400))])[0] is True
    assert pt.check_relations([(side(0.95, 400), within, side(0.90, 400))])[0] is True  # above b holds
    assert pt.check_relations([(side(0.80, 400), within, side(0.90, 400))])[0] == pt.NOISE  # 0.02 short, band 0.05
    assert pt.check_relations([(side(0.70, 400), within, side(0.90, 400))])[0] is False  # 0.04 past d
    assert pt.check_relations([(side(0.82, 400), within, side(0.90, 400))])[0] is True  # b - a == d exactly
    assert pt.check_relations([(side(0.85, 20), within, side(0.90, 20))])[0] is True  # a wide band does not
    # stop a point estimate within d from holding: the line prints the band beside it


def test_band_parts_add_the_binomial_and_the_seed_spread():
    # one side: T = 2 cells at p = 0.5, S = 4 seeds, E = 50 episodes, c = 0.06
    a = pt.Side((0.5, 0.5), 4, 50, 0.06)
    binomial, seeds, total = pt.band_parts(a)
    q_over = 2 * 0.25 / (2 ** 2 * 4)  # sum(q) / (T^2 S)
    assert binomial == pytest.approx(2 * math.sqrt(q_over / 50))
    assert seeds == pytest.approx(2 * math.sqrt(0.06 * q_over))
    assert total == pytest.approx(math.hypot(binomial, seeds))
    # more episodes shrink the binomial part only; more seeds shrink both as 1 / sqrt(S)
    more_episodes = pt.band_parts(dataclasses.replace(a, episodes=5000))
    assert more_episodes[1] == pytest.approx(seeds) and more_episodes[0] < binomial / 9
    four_times_seeds = pt.band_parts(dataclasses.replace(a, seeds=16))
    assert four_times_seeds == pytest.approx(tuple(x / 2 for x in (binomial, seeds, total)))
    assert pt.band_parts(dataclasses.replace(a, spread=None))[1] == 0.0  # no spread known: binomial only
    line = pt.check_relations([(a, ">", pt.Side((0.1, 0.1), 4, 50, 0.06))])[1]
    assert line.startswith("noise band ±") and "(binomial ±" in line and ", seeds ±" in line


def test_training_spread_recovers_a_known_spread_and_is_zero_for_pure_binomial_noise():
    rng = np.random.default_rng(0)
    def records(c):
        out = []
        for cell in range(300):
            p = rng.uniform(0.2, 0.8)
            for seed in range(3):
                policy_p = np.clip(p + rng.normal(0, math.sqrt(c * p * (1 - p))), 0, 1)
                out.append(record("intent", f"task{cell}", seed, rng.binomial(50, policy_p) / 50))
        return out
    assert pt.training_spread(records(0.0)) == pytest.approx(0.0, abs=0.01)
    assert pt.training_spread(records(0.06)) == pytest.approx(0.06, abs=0.015)
    assert pt.training_spread([record("intent", "t", 10, 0.5)]) is None  # one seed: not known
    spreads = pt.training_spreads(records(0.06) + [record("oracle", "t", s, 0.9) for s in (1, 2)])
    assert spreads["oracle"] == spreads[None]  # one cell of its own: the pooled spread stands in


def test_seeds_for_a_band_scale_as_its_square():
    a, b = pt.Side((0.5,) * 8, 3, 50, 0.06), pt.Side((0.3,) * 8, 3, 50, 0.06)
    claim = pt.Claim("a above b", ((a, ">", b),), "")
    band_at_one = pt.noise(*pt.resized(claim, 1, 50).relations[0][::2])
    assert pt.seeds_for_band(claim, 50, 0.05) == math.ceil((band_at_one / 0.05) ** 2)
    assert pt.seeds_for_band(claim, 50, band_at_one) == 1
    assert pt.noise(*pt.resized(claim, 12, 50).relations[0][::2]) == pytest.approx(band_at_one / math.sqrt(12))


def test_lag_sweep_claim_holds_a_window_above_frame_only_while_it_covers_the_lag_and_level_past_it():
    assert (pt.reach("raw_last4"), pt.reach("raw_uniform"), pt.reach("intent_k8"), pt.reach("intent_k24")) == (4, 16, 8, 24)
    assert pt.reach("frame") is None
    table = dataclasses.replace(pt.TABLES["lag_sweep"], rows=("frame", "raw_last4", "intent_k8"), cue_lags=(1, 4, 8, 12))
    success = {"frame": {1: 0.2, 4: 0.2, 8: 0.2, 12: 0.2},
               "raw_last4": {1: 0.8, 4: 0.8, 8: 0.2, 12: 0.2},  # falls to frame-only once L > 4
               "intent_k8": {1: 0.8, 4: 0.8, 8: 0.8, 12: 0.6}}  # stays above it at L = 12 > 8
    records = [record(row, "IntentVLAMini/MoveBlockToOtherGrid-v0", 10, value, group="MoveBlockToOtherGrid",
                      cue_lag=lag, n_episodes=400) for row, by_lag in success.items() for lag, value in by_lag.items()]
    head, last4, k8 = pt.lag_sweep_claims(records, table)
    assert "**does NOT reproduce**" in head and "1 of 2 rows reproduce" in head and "do not: IntentVLA-mini, K = 8" in head
    # level past the reach: 0.2 vs 0.2 over 800 episodes each, band 2 sqrt(2 * 0.16 / 800) = 0.04
    assert "**reproduces**" in last4 and "0.80 vs 0.20 at L <= 4, 0.20 vs 0.20 at L > 4" in last4
    assert "**does NOT reproduce**" in k8 and "0.80 vs 0.20 at L <= 8, 0.60 vs 0.20 at L > 8" in k8
    assert all("not measured yet" in line for line in pt.lag_sweep_claims([], table))


def test_a_tie_in_a_wide_band_is_not_evidence():
    assert pt.check_relations([(side(0.5, 400), "~", side(0.52, 400))])[0] is True  # band 0.07
    assert pt.check_relations([(side(0.5, 50), "~", side(0.52, 50))])[0] == pt.NOISE  # band 0.20


def test_component_claim_names_the_failing_relation_by_its_numbers():
    table = pt.TABLES["components"]
    means = {"frame": 0.2, "intent_current": 0.2, "intent_no_token": 0.5, "intent": 0.52}
    records = [record(row, task, 10, v, group=toy_env.TASKS[task].family)
               for row, v in means.items() for task in toy_env.TASKS]
    line = pt.family_claim(records, table, "components")
    assert "**within noise, not resolved**" in line  # full vs fusion-only: 0.02 < band
    records = [r if r["row"] != "intent_current" else {**r, "success_rate": 0.4} for r in records]
    assert "**does NOT reproduce**" in pt.family_claim(records, table, "components")  # frame vs current: 0.2 apart


def test_rows_left_out_do_not_mix_seeds_in_the_rows_that_ran():
    table = pt.Table("t", ("frame", "intent", "oracle"), groups=("back_and_forth",))
    recs = [record(row, task, seed, 0.5) for row in ("frame", "intent") for task in (OUT_AND_BACK, COOK)
            for seed in (10, 11)] + [record("intent", COOK, 12, 0.9)]  # seed 12 partial; oracle never ran
    kept, partly = pt.table_records(recs, table)
    assert {r["seed"] for r in kept} == {10, 11}
    assert partly[0] == "Partly run: no job of oracle intent (a ceiling) has finished yet."


# ----------------------------------------------------------------------------- the switches
def test_fusion_only_row_has_no_evidence_token():
    full, data, _ = build("intent")
    fusion_only, data_f, _ = build("intent", use_intent_token=False)
    batch = full.model_batch(data.batch(torch.arange(3)))
    with torch.no_grad():
        n_full = full.model.encode_context(batch)[0].shape[1]
        n_fusion = fusion_only.model.encode_context(fusion_only.model_batch(data_f.batch(torch.arange(3))))[0].shape[1]
        n_frame = ivp.IntentVLAPolicy(tiny("frame")).model.encode_context(batch)[0].shape[1]
    assert n_fusion == n_frame == n_full - 1  # F'_t alone: the context of frame-only, fused
    assert dict(pt.ROWS["intent_no_token"].model) == {"use_intent_token": False}


def test_current_frame_only_row_reads_one_frame_the_current_one():
    policy, data, demos = build("intent", history_window="current")
    tokens = data.batch(torch.tensor([5]))["history_tokens"]
    assert tokens.shape[1] == 1  # one frame: o_t itself
    torch.testing.assert_close(tokens[0, 0], data.frame_tokens[5])
    assert dict(pt.ROWS["intent_current"].model) == {"history_window": "current"}


def test_memory_bank_holds_q_psi_entries_that_follow_training():
    policy, data, demos = build("memory")  # memory_entries='context', the default
    assert policy.model.history_encoder is None  # no g_phi in the faithful MemoryVLA bank
    entries = tt.context_memory_entries(policy, demos["images"], demos["proprio"], data.instruction_ids)
    assert entries.shape == (len(demos["images"]), ivm.N_SPECIAL, policy.config.d_model)
    bank_before = data.memory[0].clone()
    torch.testing.assert_close(bank_before[3, 0], entries[0])  # row t = 3 holds steps 0, 1, 2
    opt = torch.optim.SGD(policy.parameters(), lr=0.5)
    policy.compute_loss(data.sample(torch.Generator().manual_seed(0))).backward()
    opt.step()
    data.refresh_memory(policy)
    assert not torch.allclose(data.memory[0], bank_before)
    gphi, data_g, _ = build("memory", memory_entries="history")
    assert data_g.memory[0].shape[-1] == gphi.config.history_dim and gphi.model.history_encoder is not None
    with pytest.raises(ValueError, match=r"memory_entries='intent/context'; accepted: a memory policy"):
        tt.context_memory_entries(build("intent")[0], demos["images"], demos["proprio"], data.instruction_ids)


def test_memory_bank_of_g_phi_tokens_matches_select_action():
    policy, data, demos = build("memory", memory_entries="history")
    policy.reset()
    for t in range(10):
        frame = policy._observe([obs_of(demos, t)])[0]
        live, train = policy._inference_batch(frame, policy.rollout), data.batch(torch.tensor([t]))
        for k in ("memory_tokens", "memory_age", "memory_mask"):
            torch.testing.assert_close(live[k].to(train[k].dtype), train[k], msg=f"{k} at t={t}")
        policy.select_action(obs_of(demos, t))


def test_training_at_the_benchmark_cue_lag(tmp_path):
    cfg = tt.TrainConfig(cue_lag=0)
    assert [cfg.task_cue_lag(t) for t in cfg.task_ids()] == [8, 8]
    for bad in (101, -1):
        with pytest.raises(ValueError, match=rf"cue_lag={bad}; accepted: 0 \(each task at its benchmark lag\) or an int in \[1, 100\]"):
            tt.TrainConfig(cue_lag=bad).validate()


# ----------------------------------------------------------------------------- the command
FAST_SUITE = dict(steps=2, episodes=50, threads=1, fast=True)


def no_work(*a, **k):
    raise AssertionError("a job was trained or evaluated again")


def test_fast_mode_runs_every_table_and_a_second_run_reruns_nothing(tmp_path, monkeypatch):
    """--fast --workers 2 runs every table's code path; run again into the same --out, it trains
    and evaluates nothing (and so takes seconds); --render into an empty folder shows no record."""
    out = str(tmp_path / "tables")
    pt.main(["--fast", "--out", out, "--workers", "2"])
    text = open(os.path.join(out, "tables.md")).read()
    for heading in ("AliasBench-mini", "cue lag 1", "History window K", "History encoder", "Components",
                    "Success against cue lag", "trained once, run at every r", "ICC-L2", "P_switch by M",
                    "Inference efficiency", "past K = 16", "Targets inside the window's reach"):
        assert heading in text, heading
    targets = [line for line in text.splitlines() if line.startswith("- IntentVLA-mini within 0.08 of the oracle")
               or line.startswith("- IntentVLA-mini above both memory banks")]
    assert len(targets) == 2 and not any("not measured yet" in line for line in targets)  # they read --fast's main
    records = json.load(open(os.path.join(out, "records.json")))
    assert {r["row"] for r in records} == {name for t in pt.TABLES.values() for name in t.rows}
    assert {r["replan"] for r in records} == {4, 6}
    assert {r["cue_lag"] for r in records} == {lag for t in pt.TABLES.values() for lag in t.cue_lags[:1]} == {0, 1, 8, 20}
    assert all(np.isfinite(r["success_rate"]) and "icc_l2_xy_mean" in r and "p_switch_by_m" in r for r in records)
    assert all(r["threads"] == 1 and r["eval_key"] == r["stage_keys"]["eval"] for r in records)
    assert all({"demos", "context", "train", "eval"} <= set(r["stage_keys"]) for r in records)
    assert {r["row"] for r in records if "history" in r["stage_keys"]} == {
        row for row in {r["row"] for r in records} if pt.ROWS[row].variant in ("intent", "oracle")
        or dict(pt.ROWS[row].model).get("memory_entries") == "history"}  # the rows that pretrain a g_phi
    # the replan table's r = 4 and r = 6 jobs read one training
    r4, r6 = (next(r for r in records if r["row"] == "intent" and r["group"] == pt.FAST_GROUP and r["cue_lag"] == 1
                   and r["replan"] == r_) for r_ in (4, 6))
    assert r4["stage_keys"]["train"] == r6["stage_keys"]["train"] and r4["eval_key"] != r6["eval_key"]
    assert "2 steps per policy, 1 evaluation episodes per task, 1 torch thread(s) per job" in text
    efficiency = json.load(open(os.path.join(out, "efficiency.json")))["rows"]
    assert {r["name"] for r in efficiency} >= {"intent (K = 16), cached", "intent (K = 16), uncached"}
    assert os.path.exists(os.path.join(out, "lag_sweep.png")) and os.path.exists(os.path.join(out, "p_switch_vs_r.png"))

    monkeypatch.setattr(pt.jobs, "run_unit", no_work)
    monkeypatch.setattr(pt.jobs, "run_efficiency", no_work)
    t0 = time.time()
    pt.main(["--fast", "--out", out, "--workers", "2"])
    assert time.time() - t0 < 30
    assert json.load(open(os.path.join(out, "records.json"))) == records
    pt.main(["--fast", "--out", out, "--tables", "main", "window", "icc"])
    assert "History window K" in open(os.path.join(out, "tables.md")).read()
    assert "History encoder" not in open(os.path.join(out, "tables.md")).read()
    assert json.load(open(os.path.join(out, "records.json"))) == records  # other tables' records stay
    empty = str(tmp_path / "empty")  # --render runs nothing: no record there, none shown
    pt.main(["--fast", "--render", "--out", empty, "--tables", "main"])
    assert not os.path.exists(os.path.join(empty, "records.json"))
    assert "| frame-only | - | - |" in open(os.path.join(empty, "tables.md")).read()


@pytest.fixture(scope="module")
def encoder_run(tmp_path_factory):
    """The encoder table in FAST mode, run once (two jobs): its results folder and records."""
    out = str(tmp_path_factory.mktemp("encoder") / "tables")
    pt.main(["--fast", "--out", out, "--tables", "encoder", "--workers", "1", "--threads", "1"])
    return out, json.load(open(os.path.join(out, "records.json")))


def fresh_copy(tmp_path, encoder_run) -> str:
    out = str(tmp_path / "tables")
    shutil.copytree(encoder_run[0], out, ignore=shutil.ignore_patterns("runs"))
    return out


def test_a_fresh_clone_trains_nothing_for_the_records_that_count(tmp_path, encoder_run, monkeypatch):
    """Run folders are not committed, the results folder is: without them, the jobs whose
    records count are not run again and render as before."""
    out = fresh_copy(tmp_path, encoder_run)
    table = open(os.path.join(out, "tables.md")).read()
    monkeypatch.setattr(pt.jobs, "run_unit", no_work)
    pt.main(["--fast", "--out", out, "--tables", "encoder", "--workers", "1", "--threads", "1"])
    assert json.load(open(os.path.join(out, "records.json"))) == encoder_run[1]
    assert open(os.path.join(out, "tables.md")).read().split("\n", 3)[3] == table.split("\n", 3)[3]


def test_a_record_counts_only_for_the_sizes_and_settings_it_was_made_with(tmp_path, encoder_run, monkeypatch):
    """Other episodes, steps, model samples or thread counts, or a changed row definition, give
    other keys: the stored records do not count for such a job (a --render after it shows
    none), and nothing is rewritten."""
    out = fresh_copy(tmp_path, encoder_run)
    monkeypatch.setattr(pt.keys, "MACHINE_LEDGER", str(tmp_path / "machine"))  # the fake digests below stay here
    suite = pt.Suite(out, str(tmp_path / "runs"), **FAST_SUITE)
    keys = pt.Keys(out)
    job = pt.Job("intent_cnn", pt.FAST_GROUP, 0, 4, pt.SUITE_SEEDS[0])
    records = encoder_run[1]
    assert len(pt.counted(job, suite, keys, records)) == 1
    for other in (dataclasses.replace(suite, threads=2), dataclasses.replace(suite, fast=False)):
        assert pt.counted(job, other, keys, records) == []
    for name, value in (("model_samples", 3), ("eval_episodes", 2), ("steps", 3)):
        with monkeypatch.context() as m:
            m.setitem(pt.FAST_SIZES, name, value)
            assert pt.counted(job, suite, keys, records) == [], name
    edited = [{**r, "n_episodes": 20} if r["row"] == "intent_cnn" else r for r in records]
    assert pt.counted(job, suite, keys, edited) == []  # a record's sizes are checked, not just its keys
    monkeypatch.setitem(pt.ROWS, "intent_cnn", pt.Row("cnn, another width", "intent",
                                                       (("history_encoder", "cnn"), ("history_dim", 48))))
    monkeypatch.setattr(pt.keys, "measure", lambda units, code=None: {
        pt.keys.unit_name(*u): dict.fromkeys(("demos", "context", "history", "train", "eval"), "x") for u in units})
    keys.ensure([job])
    assert pt.counted(job, suite, keys, records) == []
    for argv in (["--fast"], ["--episodes", "20"]):  # a render takes nothing out
        pt.main(["--render", "--out", out, "--tables", "encoder", *argv])
        assert json.load(open(os.path.join(out, "records.json"))) == records


def test_records_are_checked_on_read_and_appended_under_the_lock(tmp_path, encoder_run):
    """A record that is not what the suite writes is refused naming the file and the record; two
    stores appending to one file keep both's records; a record with the same keys and other
    numbers is refused; an older record of the same job and sizes is kept and marked."""
    out = fresh_copy(tmp_path, encoder_run)
    store = pt.RecordStore(out)
    records = store.read()
    path = os.path.join(out, "records.json")
    for bad, message in (({**records[0], "success_rate": 7.5}, r"record 0: success_rate=7.5; accepted: a number in \[0, 1\]"),
                         ({**records[0], "seed": "10"}, r"record 0: seed='10'; accepted: an integer >= 0"),
                         ({k: v for k, v in records[0].items() if k != "row"}, r"record 0: no 'row'")):
        json.dump([bad] + records[1:], open(path, "w"))
        with pytest.raises(ValueError, match=message):
            store.read()
    json.dump({"not": "a list"}, open(path, "w"))
    with pytest.raises(ValueError, match="records.json: not a list of records"):
        store.read()
    json.dump(records + [{**records[0], "success_rate": 1.0}], open(path, "w"))
    with pytest.raises(ValueError, match=f"record {len(records)}: a second record"):
        store.read()
    json.dump(records, open(path, "w"))
    # two processes that read the file at start each append: both records are kept
    first, second = pt.RecordStore(out), pt.RecordStore(out)
    a = {**records[0], "seed": 20, "eval_key": "a"}
    b = {**records[0], "seed": 21, "eval_key": "b"}
    assert first.append([a]) == 1 and second.append([b]) == 1 and first.append([a]) == 0
    assert [r["seed"] for r in store.read()][-2:] == [20, 21]
    with pytest.raises(ValueError, match="the same numbers for the same keys"):
        store.append([{**a, "success_rate": 1.0}])
    store.append([{**a, "eval_key": "c"}])  # the same job and sizes under other keys: the old is marked
    marked = [r for r in store.read() if r["seed"] == 20]
    assert [(r["eval_key"], r.get("replaced_by")) for r in marked] == [("a", "c"), ("c", None)]


def test_a_training_code_change_trains_again_and_an_evaluation_change_only_evaluates(tmp_path, monkeypatch):
    """With the run folders kept: a change of an evaluation digest evaluates the stored policy
    again without training it; a change of a train digest trains again."""
    out, runs = str(tmp_path / "tables"), str(tmp_path / "runs")
    argv = ["--fast", "--out", out, "--runs", runs, "--tables", "encoder", "--rows", "intent_cnn", "--workers", "1"]
    pt.main(argv)
    keys = pt.Keys(out)
    name = keys.entry(keys.source)
    ledger = json.load(open(os.path.join(out, "fingerprints.json")))
    unit = pt.keys.unit_name("intent_cnn", "crossing_path")

    def change(stage):
        ledger[name]["units"][unit][stage] += "-changed"
        json.dump(ledger, open(os.path.join(out, "fingerprints.json"), "w"))

    calls = []
    real_train = pt.jobs.train
    monkeypatch.setattr(pt.jobs, "train", lambda cfg: calls.append("train") or real_train(cfg))
    change("eval")
    pt.main(argv)
    assert calls == []
    change("train")
    pt.main(argv)
    assert calls == ["train"]
    assert len([r for r in json.load(open(os.path.join(out, "records.json"))) if r["row"] == "intent_cnn"]) == 3


def test_a_resumed_trainings_time_adds_up_over_its_parts(tmp_path, monkeypatch):
    """The part cut short (Ctrl-C) keeps its seconds; the resumed part adds to them; a folder
    that holds a training of other settings than its name (its key) says is refused, naming
    --runs, before any work."""
    folder = str(tmp_path / "train")
    os.makedirs(folder)
    cfg = dataclasses.replace(pt.job_config(pt.Job("frame", "default", 1, 4, 10), 2, 0, 1), out=folder)
    open(os.path.join(folder, "run.json"), "w").write("{}")
    clock = iter([100.0, 130.0, 200.0, 210.0, 300.0, 305.0])
    # the jobs module's own clock only (patching time.time itself would also feed other threads)
    monkeypatch.setattr(pt.jobs, "time", types.SimpleNamespace(time=lambda: next(clock)))
    mismatch = {"why": ""}
    monkeypatch.setattr(tt, "run_folder_mismatch", lambda cfg, finished=True: mismatch["why"] if finished is False else "no results")

    def interrupted(cfg):
        raise KeyboardInterrupt

    monkeypatch.setattr(tt, "run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        pt.jobs.train(cfg)
    seconds = lambda: json.load(open(os.path.join(folder, pt.jobs.TRAIN_SECONDS_FILE)))["seconds"]  # noqa: E731
    assert seconds() == 30.0
    monkeypatch.setattr(tt, "run", lambda cfg: [])
    assert pt.jobs.train(cfg) == 40.0 and seconds() == 40.0  # resumed: 30 + 10
    mismatch["why"] = "made with other settings (stored, wanted): {'steps': (3, 2)}; accepted: the same settings"
    monkeypatch.setattr(tt, "run", no_work)
    with pytest.raises(ValueError, match=r"not the training its name says \(made with other settings .*\); "
                                         "accepted: that folder removed, or another --runs"):
        pt.jobs.train(cfg)


def test_a_damaged_training_folder_is_refused_in_one_line_before_any_work(tmp_path, encoder_run, monkeypatch, capsys):
    """A training folder whose run.json holds other settings than its key says stops the command
    before any job runs, with one line naming --runs (exit 2), not a traceback mid-way."""
    out, runs = fresh_copy(tmp_path, encoder_run), str(tmp_path / "runs")
    json.dump([], open(os.path.join(out, "records.json"), "w"))
    suite = pt.Suite(out, runs, **FAST_SUITE)
    job, _, folder = pt.jobs.training_of(pt.Job("intent", pt.FAST_GROUP, 0, 4, pt.SUITE_SEEDS[0]), suite, pt.Keys(out))
    os.makedirs(folder)
    settings = tt.run_fingerprint(pt.jobs._training_cfg(job, suite, folder))
    json.dump({"settings": {**settings, "steps": 3}, "finished": False}, open(os.path.join(folder, "run.json"), "w"))
    monkeypatch.setattr(pt.jobs, "run_units", no_work)
    with pytest.raises(SystemExit) as stop:
        pt.main(["--fast", "--out", out, "--runs", runs, "--tables", "encoder", "--threads", "1"])
    err = capsys.readouterr().err.strip()
    assert stop.value.code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert "not the training its name says" in err and "another --runs" in err


def test_a_training_another_process_holds_is_left_to_it(tmp_path, monkeypatch, encoder_run):
    """Processes may share one --out and --runs: a training whose folder another live process
    has locked (its pid and start time) is left to it; a lock naming a live pid with another
    start time (a reused pid) names no owner."""
    out = fresh_copy(tmp_path, encoder_run)
    suite = pt.Suite(out, str(tmp_path / "runs"), **FAST_SUITE)
    job = pt.Job("intent_cnn", pt.FAST_GROUP, 0, 4, pt.SUITE_SEEDS[0])
    json.dump([r for r in encoder_run[1] if r["row"] != "intent_cnn"], open(os.path.join(out, "records.json"), "w"))
    keys = pt.Keys(out)
    _, _, folder = pt.jobs.training_of(job, suite, keys)
    os.makedirs(folder)
    parent = os.getppid()
    open(os.path.join(folder, ".lock"), "w").write(f"{parent} {run_utils.process_start(parent)}\n")
    monkeypatch.setattr(pt.jobs, "train", no_work)
    result = pt.run_unit([vars(job)], vars(suite))
    assert result["ran"] == [] and f"is in use by process {parent}" in result["left"]
    open(os.path.join(folder, ".lock"), "w").write(f"{parent} 1\n")  # a live pid, not the lock's process
    assert run_utils.RunLock(folder).busy() is None


# ----------------------------------------------------------------------------- the committed results
RESULTS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results", "paper_tables")


def committed_records() -> list[dict]:
    with open(os.path.join(RESULTS, "records.json")) as f:
        return json.load(f)


def test_committed_tables_render_from_the_committed_records():
    """tables.md is what the renderer makes of records.json (no number typed by hand)."""
    text = open(os.path.join(RESULTS, "tables.md")).read()
    assert {r["seed"] for r in committed_records()}.isdisjoint(range(10)), "the suite runs on seeds nobody tuned on"
    # the tables render the first recipe's suite seeds (seeds beyond them serve other checks:
    # docs/noise.md)
    records = [r for r in committed_records() if r["seed"] in pt.FIRST_RECIPE_SEEDS]
    spreads = pt.training_spreads(records)  # every row's seed spread, over all its records (as rendered)
    # the tables it was rendered with (tables joined the suite since: they are not in this history)
    rendered = [name for name, table in pt.TABLES.items() if f"## {table.title}" in text]
    assert {"main", "window", "components", "lag_sweep", "replan"} <= set(rendered)
    for name in rendered:
        for line in pt.table_section(name, pt.TABLES[name], records, spreads):
            assert line in text, (name, line)


REPORT = os.path.join(os.path.dirname(RESULTS), "paper_tables_report")


def test_the_report_seeds_tables_render_from_their_records():
    """The re-run on the report seeds (under way): its tables.md holds, for every table it has
    rendered, what the renderer makes of its records.json, and its records are checked (read
    through RecordStore) and on the report seeds only."""
    records = pt.RecordStore(REPORT).read()
    assert {r["seed"] for r in records} <= {20, 21, 22}
    assert {r["train_steps"] for r in records} <= {2000}
    if not records:
        return
    text = open(os.path.join(REPORT, "tables.md")).read()
    spreads = pt.training_spreads(records)
    rendered = [name for name, table in pt.TABLES.items() if f"## {table.title}" in text]
    assert set(rendered) == set(pt.TABLES)  # rendered over every table (--render), not one stage's
    for name in rendered:
        for line in pt.table_section(name, pt.TABLES[name], records, spreads):
            assert line in text, (name, line)


DOCS = os.path.join(os.path.dirname(os.path.dirname(RESULTS)), "docs")
README = os.path.join(os.path.dirname(os.path.dirname(RESULTS)), "README.md")


def docs_text(name: str) -> str:
    with open(os.path.join(DOCS, name)) as f:
        return f.read()


def test_the_documentation_links_the_rendered_tables_instead_of_copying_them():
    """tables.md has one home: no row of it is copied into the README or a docs page."""
    rows = {line for line in open(os.path.join(RESULTS, "tables.md")).read().splitlines()
            if line.startswith("| ") and "---" not in line and not line.startswith(("| row |", "| task |", "| model |"))}
    assert len(rows) >= 7
    for path in [README] + [os.path.join(DOCS, n) for n in os.listdir(DOCS) if n.endswith(".md")]:
        text = open(path).read()
        for line in rows:
            assert line not in text, (os.path.basename(path), line)
    assert "results/paper_tables/tables.md" in open(README).read()
    assert "(noise.md)" in docs_text("paper_tables.md")


def trace_lines(seed: int) -> list[dict]:
    """The blocks of a report seed's failure-trace file: the policy, task, cue lag of its run
    folder and the failures by mode, as ``benchmarks/failure_traces.py`` printed them."""
    text = open(os.path.join(REPORT, f"failure_traces_seed{seed}.md")).read()
    out = []
    for command, header, line in re.findall(r"\$ (.*?)\n(.*?)\n(.*?)\n```", text):
        lag = re.search(r"-lag(\d+)-", command)
        modes = [m.rsplit(" ", 1) for m in line.split("failures:")[1].strip().split(", ") if m]
        out.append({"row": command.split("/")[-1].split()[0], "task": header.split(" at ")[0],
                    "target_lag": int(lag.group(1)) if lag else None,
                    "success": float(re.search(r"success ([0-9.]+);", line).group(1)),
                    "failures": {mode: int(n) for mode, n in modes}})
    return out


def test_what_the_docs_say_of_the_report_seeds_targets_is_the_records():
    """docs/paper_tables.md's section on the targets of the report seeds: each claim line it
    quotes is tables.md's (verdict and means), and each count or probe value it states is the
    one the committed failure traces and probe files hold."""
    doc = docs_text("paper_tables.md")
    section = doc.split("## The report seeds: IntentVLA-mini against its targets")[1].split("\n## ")[0]
    claims = [line for line in open(os.path.join(REPORT, "tables.md")).read().splitlines() if line.startswith("- ")]
    quoted = [line for line in section.splitlines()
              if line.startswith(("- IntentVLA-mini within", "- IntentVLA-mini above", "- K = 16 within"))]
    assert len(quoted) == 4
    for line in quoted:  # the doc drops the noise bands (they move as other rows' seeds come in)
        assert any(c.startswith(line[:-1] + "; noise bands") for c in claims), line
    # "The rows the targets read are complete on seeds 20, 21 and 22"
    seeds = (20, 21, 22)
    report = pt.RecordStore(REPORT).read()
    main_cells = {(s, t) for s in seeds for g in pt.TABLES["main"].groups for t in pt.group_tasks(g)}
    ran = {row: {(r["seed"], r["task"]) for r in report if r["row"] == row and r["cue_lag"] == 0}
           for row in ("intent", "oracle", "raw_uniform", "memory", "memory_gphi")}
    assert all(ran[row] == main_cells for row in ran)
    traces = {s: trace_lines(s) for s in seeds}
    pads = ("MoveBlockOutAndBack", "CookAndReturn", "MoveBlockToOtherGrid", "MoveBlockToOppositeGrid")

    def total(row, mode=None):  # failures over the pad and grid settings of every seed
        return sum(n for s in seeds for t in traces[s] if t["row"] == row and t["task"] in pads
                   for m, n in t["failures"].items() if mode in (None, m))
    assert all(len([t for t in traces[s] if t["task"] in pads]) == 2 * 6 for s in seeds)  # six settings, two rows
    assert all(open(os.path.join(REPORT, f"failure_traces_seed{s}.md")).read().count(f"seed {s}, 50 episodes")
               == len(traces[s]) for s in seeds)  # "episodes of 50"
    flat = " ".join(section.split())
    off, wrong = "set down off a place", "wrong place"
    assert f"IntentVLA-mini fails {total('intent')} of these episodes and the oracle {total('oracle')}" in flat
    # the records' evaluation of the same episodes (50 per task; cue lag 0: the task's benchmark lag)
    records = {(r["seed"], r["row"], r["task"].split("/")[-1][:-3], r["cue_lag"]): r["success_rate"]
               for r in report}
    traced = [(s, t) for s in seeds for t in traces[s]]
    recorded = [records[(s, t["row"], t["task"], t["target_lag"] or 0)] for s, t in traced]
    failed = {row: round(sum(50 * (1 - p) for (s, t), p in zip(traced, recorded) if t["row"] == row
                             and t["task"] in pads)) for row in ("intent", "oracle")}
    assert f"other sampling noise: {failed['intent']} and {failed['oracle']};" in flat
    gap = max(abs(t["success"] - p) for (s, t), p in zip(traced, recorded))
    assert f"a trace's success differs from its record's by up to {gap:.2f})" in flat
    assert (f"Of IntentVLA-mini's failures {total('intent', off)} have a release off every place and "
            f"{total('intent', wrong)} end at the wrong place; the oracle's {total('oracle', off)} and "
            f"{total('oracle', wrong)}.") in flat
    crossing22 = {t["task"]: t["failures"][wrong] for t in traces[22] if t["target_lag"] is None
                  and t["row"] == "intent" and t["task"] in ("MoveBlockToOtherGrid", "MoveBlockToOppositeGrid")}
    assert (f"{crossing22['MoveBlockToOtherGrid']} of its failures on MoveBlockToOtherGrid and "
            f"{crossing22['MoveBlockToOppositeGrid']} on MoveBlockToOppositeGrid are at the wrong place") in flat

    def by_seed(row, task, mode):
        return [sum(t["failures"].get(mode, 0) for t in traces[s] if t["row"] == row and t["task"] == task)
                for s in seeds]

    def words(values, fmt="{}"):
        values = [fmt.format(v) for v in values]
        return f"{values[0]}, {values[1]} and {values[2]}"
    assert (f"in {words(by_seed('intent', 'PickFlashedBlock', 'never grasped'))} episodes of 50 on seeds 20, 21 "
            f"and 22 (the oracle {words(by_seed('oracle', 'PickFlashedBlock', 'never grasped'))})") in flat
    assert (f"IntentVLA-mini's wrong-place failures go with it: "
            f"{words(by_seed('intent', 'InspectLabelAndPlace', wrong))}.") in flat
    addition_key = "fusion's addition"
    names = {20: "probe_history_multi_goal.json", 21: "probe_history_multi_goal_seed21.json",
             22: "probe_history_multi_goal_seed22.json"}
    probes = {s: {r["task"].split("/")[-1][:-3]: r for r in json.load(open(os.path.join(REPORT, n)))["results"]}
              for s, n in names.items()}
    flash = [probes[s]["PickFlashedBlock"] for s in seeds]
    assert f"on U_t {words([p['window, U_t'] for p in flash], '{:.2f}')}" in flat
    addition = {f"{p[addition_key]:.2f}" for p in flash}
    assert len(addition) == 1 and f"{addition_key} {addition.pop()} on every seed" in flat
    assert (f"stay near chance here too (toward the intent {words([p['chunk toward the intent'] for p in flash], '{:.2f}')} "
            f"against {flash[0]['chance']:.2f})") in flat
    assert all(abs(p[k] - p["chance"]) < 0.1 for p in flash for k in ("chunk toward the intent", "chunk, swapped history"))
    above = [s for s, p in zip(seeds, flash) if p["current frame, g_phi tokens"]
             > p["chance"] + 2 * math.sqrt(p["chance"] * (1 - p["chance"]) / p["n_test"])]
    assert above == [20, 22] and "On seeds 20 and 22 the current frame alone predicts the intent above chance" in flat
    label = [probes[s]["InspectLabelAndPlace"] for s in seeds]
    pairs = [f"{p['chunk toward the intent']:.2f} / {p['chunk, swapped history']:.2f}" for p in label]
    assert f"{words(pairs)} against chance {label[0]['chance']:.2f})" in flat
    assert all(p["chunk, swapped history"] > p["chance"] + 0.1 for p in label)  # "follows the window"


# docs/paper_tables.md sums the claim lines up in words; each phrase there stands for the
# claim line of tables.md that starts with the key, and must have that line's verdict.
VERDICTS = {
    "reproduces": ["frame-only and last-4 within noise", "4-of-16 above last-4 on the lagged tasks",
                   "oracle at or above every other row", "every history row and the oracle above frame-only",
                   "+ last 4 raw frames (reach 4)"],
    "within noise, not resolved": ["IntentVLA-mini above 4-of-16 on the transient-cue tasks", "frame-only < MemoryVLA-style bank < IntentVLA-mini",
                                   "frame-only ~ current-frame-only < fusion only < full",
                                   "vggt_mini above the cnn encoder", "+ 4 raw frames of the last 16 (reach 16)",
                                   "IntentVLA-mini (K = 16) (reach 16)", "IntentVLA-mini, K = 24 (reach 24)"],
    "does NOT reproduce": ["K = 16 best on average", "IntentVLA-mini, K = 8 (reach 8)"],
}


def test_the_verdicts_in_words_are_the_claim_lines():
    claims = [line.lstrip(" -") for line in open(os.path.join(RESULTS, "tables.md")).read().splitlines()
              if line.lstrip().startswith("- ") and "**" in line]
    for verdict, keys in VERDICTS.items():
        for key in keys:
            line = [c for c in claims if c.startswith(key)]
            assert len(line) == 1, key
            assert line[0].split("**")[1] == verdict, (key, line[0])
    counted = sum(len(keys) for keys in VERDICTS.values())
    assert counted == len([c for c in claims if not c.startswith("each window above frame-only")])
    summary = docs_text("paper_tables.md")
    for verdict in ("**Reproduce**", "**Within noise, not resolved**", "**Does NOT reproduce**"):
        assert verdict in summary


def test_the_icc_summary_is_the_icc_table():
    """'falls on back-and-forth, rises on crossing-path, about level on the task average'."""
    lines = open(os.path.join(RESULTS, "tables.md")).read().splitlines()

    def mean_change(task):
        row = next(line for line in lines if line.startswith(f"| {task} |"))
        return float(row.split("|")[2].split("(")[1].split("%")[0])

    assert mean_change("back_and_forth") < 0 < mean_change("crossing_path")
    assert abs(mean_change("all tasks")) <= 5


@pytest.mark.slow
def test_one_job_of_the_main_table_reproduces_its_record(tmp_path, monkeypatch):
    """Reruns IntentVLA-mini on the multi-goal family at the benchmark lags (report seed 20,
    2,000 steps: about 12 minutes on 2 cores) and compares with the committed record of the
    report seeds' re-run."""
    stored = [c for c in pt.RecordStore(REPORT).read() if c["row"] == "intent" and c["group"] == "multi_goal"
              and c["seed"] == 20 and c["cue_lag"] == 0 and c["replan"] == 4]
    if not stored:
        pytest.skip("the report seeds' re-run has no record of this job yet (results/paper_tables_report)")
    out = str(tmp_path / "out")
    os.makedirs(out)
    shutil.copy(os.path.join(REPORT, "fingerprints.json"), out)
    suite = pt.Suite(out, str(tmp_path / "runs"), steps=2000, episodes=50, threads=1)
    job = pt.Job("intent", "multi_goal", 0, 4, 20)
    assert pt.run_unit([vars(job)], vars(suite))["ran"] == [job.name()]
    for r in json.load(open(os.path.join(out, "records.json"))):
        mine = next(c for c in stored if c["task"] == r["task"])
        assert abs(r["success_rate"] - mine["success_rate"]) <= 0.15, r["task"]


def test_the_per_seed_lag_sweep_lines_are_the_committed_records():
    """docs/paper_tables.md's one-seed lag-sweep lines (seed 12, which parts from the others) are
    the committed records' success, row by row and lag by lag."""
    text = docs_text("paper_tables.md")
    head = text.index("**Seed 12 alone.**")
    block = text[head: text.index("\n\n", text.index("\n- ", head))]
    table = pt.TABLES["lag_sweep"]
    labels = {pt.ROWS[name].label: name for name in table.rows}
    lines = [line[2:] for line in block.splitlines() if line.startswith("- ")]
    assert len(lines) == len(table.rows)
    assert "L = " + " / ".join(str(lag) for lag in table.cue_lags) + " on seed 12" in block
    for line in lines:
        label, values = line.rsplit(": ", 1)
        assert len(values.split(" / ")) == len(table.cue_lags), label
        for lag, value in zip(table.cue_lags, values.split(" / ")):
            rec = pt.select(committed_records(), row=labels[label], group=table.groups[0], cue_lag=lag, seed=12)
            assert len(rec) == 1 and f"{rec[0]['success_rate']:.2f}" == value, (label, lag)


def test_a_policy_trained_once_and_run_at_r_gives_what_training_and_running_at_r_gave(tmp_path):
    """The suite trains each policy once (at spec.TRAIN_REPLAN, no evaluation) and evaluates the
    stored policy at each job's r; the records made before (trained and evaluated at r in one
    train_toy.run) count for it only if the two give the same numbers: they do, bit for bit."""
    suite = pt.Suite(str(tmp_path / "out"), str(tmp_path / "runs"), **FAST_SUITE)
    job = pt.Job("intent", pt.FAST_GROUP, 1, 2, 10)
    cfg = pt.jobs.job_cfg(job, suite, str(tmp_path / "at_r"))
    before = {r["task"]: r for r in tt.run(dataclasses.replace(cfg, stage_cache=""))}  # the way records were made
    tjob = pt.jobs.training_job(job)
    folder = str(tmp_path / "once")
    pt.jobs.train(pt.jobs._training_cfg(tjob, suite, folder))
    after = pt.jobs.evaluate(job, suite, folder, pt.Keys(suite.out), "key")
    skip = ("eval_seconds", "train_seconds", "code_version", "config", "cue_lag")
    for r in after:
        old = before[r["task"]]
        assert old["cue_lag"] == r["task_cue_lag"] and r["mean_steps"] > 0
        assert run_utils.nan_to_null({k: v for k, v in old.items() if k not in skip}) == \
            run_utils.nan_to_null({k: r[k] for k in old if k not in skip})


def test_a_pretraining_read_from_the_stage_cache_trains_the_same_policy_as_one_computed(tmp_path):
    """The q_psi and g_phi pretrainings shared through the stage cache: a run that reads them
    (computed by another run with the same keys) ends with the same weights, bit for bit, as
    one that computes them itself; the keys are kept in the training log."""
    cfg = dataclasses.replace(pt.job_config(pt.Job("intent", pt.FAST_GROUP, 1, 4, 10), 2, 0, 1, fast=True),
                              stage_cache=str(tmp_path / "stages"))
    logs = []
    for name in ("computes", "reads"):
        tt._PRETRAINED_CONTEXT.clear()  # another process: nothing kept in memory
        tt.run(dataclasses.replace(cfg, out=str(tmp_path / name)))
        logs.append(json.load(open(tmp_path / name / "intent" / "train_log.json")))
    assert sorted(os.listdir(tmp_path / "stages")) == ["context", "history"]
    assert logs[0]["stage_keys"] == logs[1]["stage_keys"] and set(logs[0]["stage_keys"]) == {"context", "history"}
    tt._PRETRAINED_CONTEXT.clear()
    tt.run(dataclasses.replace(cfg, out=str(tmp_path / "alone"), stage_cache=""))
    weights = [torch.load(tmp_path / name / "intent" / "model.pt", weights_only=True)
               for name in ("computes", "reads", "alone")]
    for other in weights[1:]:
        assert weights[0].keys() == other.keys()
        assert all(torch.equal(weights[0][k], other[k]) for k in weights[0])


def test_what_the_page_says_of_the_targets_and_the_window_reach_is_the_spec():
    """docs/paper_tables.md: 'within 0.08 of the oracle on each family's mean ... within 0.10 of
    the oracle at L = 8 and at L = 12 ... K = 8 / 16 / 24 on MoveBlockToOppositeGrid at L = 20'."""
    text = " ".join(docs_text("paper_tables.md").split())
    targets, reach_table = pt.TABLES["targets"], pt.TABLES["window_reach"]
    assert f"within {pt.TARGET_GAP:.2f} of the oracle on each family's mean" in text
    lags = " and at ".join(f"L = {lag}" for lag in targets.cue_lags)
    assert f"within {pt.LAG_TARGET_GAP:.2f} of the oracle at {lags}" in text
    assert targets.groups == pt.TABLES["lag_sweep"].groups and set(targets.cue_lags) <= set(pt.TABLES["lag_sweep"].cue_lags)
    k = " / ".join(str(dict(pt.ROWS[row].model)["history_k"]) for row in reach_table.rows)
    assert f"K = {k} on {reach_table.groups[0]} at L = {reach_table.cue_lags[0]}" in text
    assert all(lag <= pt.reach("intent") for lag in targets.cue_lags) and reach_table.cue_lags[0] > pt.reach("intent")

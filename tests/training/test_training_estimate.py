"""The wall-time estimate of an experiment from measured rates (pure arithmetic)."""

from __future__ import annotations

import pytest

from bench.estimate import estimate_wall_time

RATES = {
    "one_seed_env_steps_per_s": 50.0,
    "group_seed_env_steps_per_s": 150.0,
    "group_size": 5.0,
    "pretrain_seed_updates_per_s": 300.0,
    "collect_steps_per_s_per_core": 500.0,
}
SCALE = {
    "configs": "agnostic,eb8",
    "comparison_configs": "",
    "seeds": 10,
    "env_steps": 20_000,
    "pretrain_updates": 10_000,
    "transitions": 40_000,
    "test_seeds": 3,
    "episodes": 100,
}


def test_training_time_is_seed_steps_over_the_group_rate_in_waves():
    est = estimate_wall_time(SCALE, RATES, cpus=2)
    # 2 configs x 2 groups of 5 seeds = 4 learners, 1 at a time on 2 cores (learner + actor).
    assert est["parallel_learners"] == 1
    assert est["train_s"] == pytest.approx(4 * 5 * 20_000 / 150.0)
    assert est["pretrain_s"] == pytest.approx(4 * 5 * 10_000 / 300.0)
    assert est["total_s"] == pytest.approx(sum(est[k] for k in ("offline_s", "pretrain_s",
                                                                 "train_s", "eval_s")))  # fmt: skip


def test_more_cores_run_learners_in_parallel_and_one_seed_uses_the_lone_rate():
    assert estimate_wall_time(SCALE, RATES, cpus=16)["train_s"] == pytest.approx(
        estimate_wall_time(SCALE, RATES, cpus=2)["train_s"] / 4
    )
    one = estimate_wall_time(SCALE, RATES, cpus=2, seeds_per_learner=1)
    assert one["train_s"] == pytest.approx(2 * 10 * 20_000 / 50.0)


def test_start_up_and_evaluations_add_to_each_learner_run():
    timed = {**RATES, "group_startup_s": 30.0, "group_eval_s": 10.0}
    base = estimate_wall_time(SCALE, RATES, cpus=2)
    est = estimate_wall_time(SCALE, timed, cpus=2)
    # 4 learners one after another; each starts once and evaluates at 5,000, 10,000, 15,000,
    # 20,000 updates and at the end (the default eval_every), 5 stops of 10 s.
    assert est["train_s"] - base["train_s"] == pytest.approx(4 * (30.0 + 5 * 10.0))
    rarer = estimate_wall_time({**SCALE, "eval_every": 10_000}, timed, cpus=2)
    assert est["train_s"] - rarer["train_s"] == pytest.approx(4 * 2 * 10.0)


def test_steady_rate_counts_only_the_seconds_between_the_first_and_last_chunk():
    from types import SimpleNamespace

    from bench.train import steady_rates

    # Two lanes: chunks answered at 10 s and 30 s, each lane 400 env steps further; the final
    # evaluation of both ran from 31 s to 36 s; the run took 40 s. The learner (one for both
    # lanes) spent 3 s in the first chunk, before the steady time, then 4 s and 6 s.
    lanes = [
        SimpleNamespace(marks=[(10.0, 300), (20.0, 500), (30.0, 700)], eval_span=[31.0, 35.0],
                        busy_s=[3.0, 4.0, 6.0]),
        SimpleNamespace(marks=[(10.0, 250), (30.0, 650)], eval_span=[31.5, 36.0],
                        busy_s=[3.0, 4.0, 6.0]),
    ]  # fmt: skip
    got = steady_rates(lanes, wall_s=40.0)
    assert got["steps_per_s"] == pytest.approx(800 / 20.0)
    assert got["learner_busy"] == pytest.approx(10.0 / 20.0)
    assert got["eval_s"] == pytest.approx(5.0)
    assert got["startup_s"] == pytest.approx(40.0 - 20.0 - 5.0)
    with pytest.raises(RuntimeError, match="too few train chunks"):
        steady_rates([SimpleNamespace(marks=[(10.0, 300)], eval_span=[])], wall_s=20.0)


def test_the_breadth_s_further_rows_add_learners_and_evaluations():
    from training.reproduce import SCALES

    breadth = SCALES["breadth"]
    plain = {k: v for k, v in breadth.items() if k not in ("more_comparisons", "paper_faithful",
                                                              "shaping")}  # fmt: skip
    base = estimate_wall_time(plain, RATES, cpus=16)
    full = estimate_wall_time(breadth, RATES, cpus=16)
    # 8 configs + plain SAC on 2 = 10 learners; then 3 more comparisons and the paper's
    # settings on 2 configs each, and the 2 x 2's two sweeps: 20 learners.
    assert base["parallel_learners"] == full["parallel_learners"] == 8
    assert full["train_s"] > base["train_s"] and full["eval_s"] > base["eval_s"]

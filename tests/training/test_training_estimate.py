"""The wall-time estimate of an experiment from measured rates (pure arithmetic)."""

from __future__ import annotations

import pytest

from training.bench import estimate_wall_time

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

"""The samples-per-insert rule and the episode counters (pure, no Ray)."""

from __future__ import annotations

import pytest

from training.driver import TRAIN_CHUNK, EpisodeStats, SamplesPerInsert


def test_no_update_is_owed_during_the_warmup():
    rule = SamplesPerInsert(warmup=100, updates_per_step=1.0, fragment=50, actors=2)
    assert [rule.due(s) for s in (0, 50, 100)] == [0, 0, 0]
    assert rule.due(101) == 1 and rule.due(350) == 250


@pytest.mark.parametrize("rate", [0.25, 1.0, 2.5, 3.0])
def test_owed_updates_are_the_floor_of_the_rate(rate):
    rule = SamplesPerInsert(warmup=60, updates_per_step=rate, fragment=20, actors=1)
    for steps in range(0, 400, 7):
        assert rule.due(steps) == int(max(0, steps - 60) * rate)


def test_chunks_never_exceed_what_is_owed_nor_the_chunk_size():
    rule = SamplesPerInsert(warmup=0, updates_per_step=2.5, fragment=20, actors=1)
    assert rule.next_chunk(env_steps=4, updates=0) == 10
    assert rule.next_chunk(env_steps=4, updates=10) == 0
    assert rule.next_chunk(env_steps=1000, updates=0) == TRAIN_CHUNK
    assert rule.next_chunk(env_steps=1000, updates=2499) == 1
    assert rule.next_chunk(env_steps=0, updates=5) == 0  # never negative


def test_actors_are_held_back_when_the_learner_lags_more_than_one_round():
    rule = SamplesPerInsert(warmup=0, updates_per_step=1.0, fragment=50, actors=2)
    assert rule.slack == 100
    assert rule.may_collect(steps_after=150, updates_done=50)  # 100 behind: allowed
    assert not rule.may_collect(steps_after=151, updates_done=50)  # 101 behind: held
    # Simulated run: collect while allowed, train one chunk whenever owed. The learner is
    # never more than one round behind and ends exactly at the owed count.
    steps = updates = 0
    target = 2000
    while steps < target or updates < rule.due(target):
        if steps < target and rule.may_collect(steps + 50, updates):
            steps += 50
        else:
            updates += rule.next_chunk(steps, updates)
        assert rule.due(steps) - updates <= rule.slack
    assert updates == rule.due(target) == 2000


def test_episode_stats_count_and_restore():
    stats = EpisodeStats()
    ep = {"success": True, "violation": False, "violation_force": 0, "violation_tank": 1,
          "violation_flow": 1}  # fmt: skip
    stats.add(ep)
    stats.add({**ep, "success": False, "violation": True, "violation_force": 1})
    d = stats.to_dict()
    assert d == {"episodes": 2, "successes": 1, "terminal_violations": 1,
                 "violations": {"force": 1, "tank": 2, "flow": 2}}  # fmt: skip
    assert EpisodeStats(d).to_dict() == d

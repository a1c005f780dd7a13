"""The samples-per-insert rule and the episode counters (pure, no Ray), and the order in
which the loop asks for collects and chunks (in process)."""

from __future__ import annotations

from typing import ClassVar

import pytest

from training import TrainConfig, train
from training.driver import TRAIN_CHUNK, Driver, EpisodeStats, SamplesPerInsert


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


class _RecordingDriver(Driver):
    """A Driver that notes, for every collect it requests, the updates in flight then."""

    requests: ClassVar[list[tuple[int, int]]] = []

    def _submit_collects(self) -> None:
        before = self.inflight_steps
        super()._submit_collects()
        if self.inflight_steps > before:
            _RecordingDriver.requests.append((self.env_steps, self.train_inflight))


def test_a_collect_goes_out_while_the_learner_trains_the_chunk_that_allows_it(tmp_path):
    # Real MuJoCo and torch, in process. Past the warm-up every fragment's request is made
    # with a chunk in flight: the chunk's request is what lets it go, and it does not wait
    # for the chunk's result (the learner would sit idle while the actor collects).
    _RecordingDriver.requests = []
    cfg = TrainConfig(
        ray=False, env_steps=500, warmup=100, random_warmup=100, max_steps=30, fragment=50,
        pretrain_data="none", progress=False, out=str(tmp_path / "run"), rerun="none",
        eval_every=0,
    )  # fmt: skip
    result = train(cfg, driver_cls=_RecordingDriver)
    assert (result.env_steps, result.updates) == (500, 400)
    steady = [inflight for steps, inflight in _RecordingDriver.requests if steps >= 150]
    assert len(steady) == 7 and all(inflight == TRAIN_CHUNK for inflight in steady), (
        _RecordingDriver.requests
    )

"""Every learner implements the two interfaces of `learner.contract`, with their signatures."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
import torch

from actors.agents import maze_agent_config
from learner.actor import LearnerActor
from learner.contract import ActingAgent, SeedGroup
from learner.lagrangian import make_agent
from maze.config import VIOLATION_TYPES

LEARNERS = {
    "recovery-rl": {},
    "sac": {"use_recovery": False},
    "sac-lag": {"algorithm": "sac-lag", "constraints": VIOLATION_TYPES},
}


def _methods(proto: type) -> list[str]:
    return [
        n
        for n, v in vars(proto).items()
        if callable(v) and not n.startswith("_") and n not in ("size",)
    ]


def _same_parameters(impl: object, proto: type) -> None:
    for name in _methods(proto):
        want = list(inspect.signature(getattr(proto, name)).parameters)[1:]  # without self
        got = list(inspect.signature(getattr(impl, name)).parameters)
        assert got[: len(want)] == want, (type(impl).__name__, name, got, want)


@pytest.mark.parametrize("learner", list(LEARNERS))
def test_each_learner_implements_the_contract(learner):
    cfgs = [maze_agent_config(seed=s, hidden=16, batch_size=8, **LEARNERS[learner]) for s in (0, 1)]
    agent = make_agent(cfgs[0])
    assert isinstance(agent, ActingAgent)
    _same_parameters(agent, ActingAgent)
    group = LearnerActor(cfgs).agent  # the group the learner actor drives for this learner
    assert isinstance(group, SeedGroup) and group.size == 2
    _same_parameters(group, SeedGroup)
    assert isinstance(group.agent(1), ActingAgent) and group.agent(1).config.seed == 1
    assert type(group.agent(0)) is type(agent)  # a seed of a group is its lone agent


@pytest.mark.parametrize("learner", list(LEARNERS))
def test_the_act_generator_is_the_acting_stream(learner):
    agent = make_agent(maze_agent_config(hidden=16, **LEARNERS[learner]))
    gen = agent.act_generator
    assert isinstance(gen, torch.Generator) and gen is agent.act_generator
    obs = np.zeros((3, 9), np.float32)
    saved = gen.get_state()
    first, _ = agent.act_batch(obs)
    assert not torch.equal(gen.get_state(), saved)  # sampling drew from it
    gen.set_state(saved)
    again, _ = agent.act_batch(obs)
    np.testing.assert_array_equal(again, first)  # restored: the same draws again


def test_something_else_is_not_taken_for_an_agent():
    class NoWeights:
        config = maze_agent_config()
        version = updates = risk_updates = 0

        def act(self, obs, deterministic=False):
            return obs, {}

    assert not isinstance(NoWeights(), ActingAgent)

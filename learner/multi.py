"""Several seeds of one agent config, trained at once with batched matmuls.

A `MultiSeedAgent` holds S ordinary `Agent`s whose parameters live stacked along a seed
dimension, so one update runs every matrix product for all seeds in one batched call. The
seeds stay independent: each has its own initialisation, Adam state, RNG streams (acting and
learning) and counters, and its update is the one that agent would do alone on the same
batch. Seed i reads and writes exactly a lone Agent's formats (`state_dict(i)`,
`get_weights(i)`, `agent(i)` for `save_checkpoint`), so a seed trained in a group resumes
alone or in another group, and the reverse.

Typical step: sample one batch per seed from that seed's replays, one `update`, per-seed
metrics; `train_on` does n such steps and reads the metrics once.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from learner.agent import Agent
from learner.base import SeedGroupBase
from learner.config import AgentConfig
from learner.replay import RiskReplay, TaskReplay
from learner.stacked import Batch, MetricMean, StackedLearner


class MultiSeedAgent(SeedGroupBase):
    """S agents of one config (seeds may differ, nothing else), updated together.

    configs: one AgentConfig per seed; they must be equal apart from `seed`. The per-seed
    formats (`state_dict(i)`, `load_state_dict(i, state)`, `get_weights(i)`,
    `set_weights(i, ...)`, `counters()`) are the lone `Agent`'s (`learner.base`).
    """

    def __init__(self, configs: Sequence[AgentConfig]) -> None:
        super().__init__(configs)
        self.agents: list[Agent] = [Agent(c) for c in self.configs]
        self._stack = StackedLearner(self.agents)

    def agent(self, i: int) -> Agent:
        """Seed i as an Agent (acting, weights, `save_checkpoint`); train it via the group."""
        return self.agents[i]

    # -- learning ----------------------------------------------------------------------

    def update(
        self, task_batches: Sequence[Batch], risk_batches: Sequence[Batch] | None
    ) -> list[dict[str, float]]:
        """One full update of every seed, seed i on task_batches[i] and risk_batches[i]
        (risk_batches=None: plain SAC); returns the per-seed metrics."""
        stack = self._stack
        return stack.to_floats(stack.update(task_batches, risk_batches))

    def update_risk(self, risk_batches: Sequence[Batch]) -> list[dict[str, float]]:
        """Safety critic + recovery policy only, for every seed."""
        return self._stack.to_floats(self._stack.update(None, risk_batches))

    def update_many(
        self,
        batches: Iterable[tuple[Sequence[Batch] | None, Sequence[Batch] | None]],
    ) -> list[dict[str, float]]:
        """update (task, risk) or update_risk (None, risk) per pair of per-seed batch lists;
        per-seed mean metrics, read from the device once."""
        mean = MetricMean()
        for task, risk in batches:
            mean.add(self._stack.update(task, risk))
        return mean.result() if mean.count else [{} for _ in self.agents]

    def train_on(
        self,
        task_replays: Sequence[TaskReplay] | None,
        risk_replays: Sequence[RiskReplay] | None,
        n_updates: int,
        batch_size: int | None = None,
        rngs: Sequence[np.random.Generator] | None = None,
    ) -> list[dict[str, float]]:
        """n_updates steps, each sampling seed i's batches from its own replays with rngs[i]
        (task batch first, as `Agent.train_on`); per-seed mean metrics, read once.

        Without task replays the steps are risk-only, without risk replays plain SAC.
        rngs: one generator per seed (default: seeded from each seed's config).
        """
        for name, replays in (("task_replays", task_replays), ("risk_replays", risk_replays)):
            if replays is not None and len(replays) != self.size:
                raise ValueError(f"{len(replays)} {name} for {self.size} seeds")
        rngs = self._default_rngs(rngs)
        return self._stack.train_on(task_replays, risk_replays, n_updates, batch_size, rngs)

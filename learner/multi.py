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

import dataclasses
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import torch

from learner.agent import Agent
from learner.config import AgentConfig
from learner.replay import RiskReplay, TaskReplay
from learner.stacked import Batch, MetricMean, StackedLearner


class MultiSeedAgent:
    """S agents of one config (seeds may differ, nothing else), updated together.

    configs: one AgentConfig per seed; they must be equal apart from `seed`.
    """

    def __init__(self, configs: Sequence[AgentConfig]) -> None:
        configs = list(configs)
        if not configs:
            raise ValueError("MultiSeedAgent needs at least one config")
        ref = dataclasses.replace(configs[0], seed=0)
        for i, c in enumerate(configs):
            if dataclasses.replace(c, seed=0) != ref:
                diff = [
                    f.name
                    for f in dataclasses.fields(c)
                    if f.name != "seed" and getattr(c, f.name) != getattr(configs[0], f.name)
                ]
                raise ValueError(
                    f"MultiSeedAgent: config {i} differs from config 0 in {diff}; only the "
                    "seed may differ"
                )
        self.configs = configs
        self.agents = [Agent(c) for c in configs]
        self._stack = StackedLearner(self.agents)

    def __len__(self) -> int:
        return len(self.agents)

    @property
    def size(self) -> int:
        return len(self.agents)

    @property
    def device(self) -> torch.device:
        return self._stack.device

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
        if rngs is None:
            rngs = [np.random.default_rng(c.seed) for c in self.configs]
        return self._stack.train_on(task_replays, risk_replays, n_updates, batch_size, rngs)

    # -- per-seed formats ------------------------------------------------------------------

    def state_dict(self, i: int) -> dict[str, torch.Tensor]:
        """Seed i's full state, exactly `Agent.state_dict()`."""
        return self.agents[i].state_dict()

    def load_state_dict(self, i: int, state: Mapping[str, torch.Tensor]) -> None:
        """Put an `Agent.state_dict()` (from a group or a lone agent) into seed i.

        The group shares one observation normalisation; a state with another raises
        ValueError, as any mismatch does, before anything changes.
        """
        self.agents[i].load_state_dict(state)

    def get_weights(self, i: int) -> dict[str, np.ndarray]:
        """Seed i's acting weights, exactly `Agent.get_weights()`."""
        return self.agents[i].get_weights()

    def set_weights(
        self, i: int, weights: Mapping[str, np.ndarray], version: int | None = None
    ) -> None:
        self.agents[i].set_weights(weights, version)

    def counters(self) -> list[dict[str, int]]:
        return [
            {"updates": a.updates, "risk_updates": a.risk_updates, "version": a.version}
            for a in self.agents
        ]

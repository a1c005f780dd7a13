"""What the rest of the project needs from a learner: two small interfaces.

`ActingAgent` is one seed's agent as rollout actors, evaluation, the policy server and the
checkpoint code use it: act, weights in and out, its full state, its counters. `SeedGroup`
is S >= 1 such agents trained together, as the learner actor (`learner.actor.LearnerActor`)
drives them. Recovery RL and plain SAC implement them with `learner.agent.Agent` and
`learner.multi.MultiSeedAgent`, SAC-Lagrangian with `learner.lagrangian.LagrangianAgent` and
`learner.lagrangian.LagrangianGroup` (both agents on `learner.base.AgentBase`, both groups
one stacked update of all their seeds); `learner.lagrangian.make_agent` builds the agent an
`AgentConfig` names.

A new learner is one module with an agent and a group that implement these (plus its
`AgentConfig.algorithm` name in `make_agent` and in the learner actor's choice of group);
nothing above `learner` changes. `tests/learner/test_learner_contract.py` checks every
learner against them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from learner.config import AgentConfig


@runtime_checkable
class ActingAgent(Protocol):
    """One seed's agent. ``version`` counts weight changes (every update, or a set_weights);
    ``updates`` full updates, ``risk_updates`` risk-only ones (pre-training)."""

    config: AgentConfig
    version: int
    updates: int
    risk_updates: int

    @property
    def act_generator(self) -> torch.Generator:
        """The acting RNG stream (the sampling noise of `act`); a rollout actor saves and
        restores its state, so that a resumed actor draws what it would have drawn."""
        ...

    def act(self, obs: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, dict]:
        """One normalised action in [-1, 1]^act_dim for one observation, and its info."""
        ...

    def act_batch(self, obs: np.ndarray, deterministic: bool = False) -> Any:
        """Actions for a batch of observations (N, obs_dim)."""
        ...

    def risk(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The safety critic's (or cost critics') estimate of a pair."""
        ...

    def recovery_action(self, obs: np.ndarray) -> np.ndarray:
        """What the agent does where its task action is judged unsafe."""
        ...

    def get_weights(self) -> dict[str, np.ndarray]:
        """The acting weights (what a rollout actor or the policy server needs)."""
        ...

    def set_weights(self, weights: Mapping[str, np.ndarray], version: int | None = None) -> None:
        """Take acting weights (from `get_weights`), optionally with their version."""
        ...

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Everything a checkpoint holds: networks, optimiser states, RNG streams, counters."""
        ...

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore a `state_dict` exactly (a resumed run goes on as if never stopped)."""
        ...


@runtime_checkable
class SeedGroup(Protocol):
    """S agents of one config (only the seed differs) trained together; seed i reads and
    writes exactly its lone agent's formats."""

    configs: list[AgentConfig]

    @property
    def size(self) -> int: ...

    def agent(self, i: int) -> ActingAgent:
        """Seed i's agent (for acting, counters and `save_checkpoint`)."""
        ...

    def train_on(
        self,
        task_replays: Sequence[Any] | None,
        risk_replays: Sequence[Any] | None,
        n_updates: int,
        batch_size: int | None = None,
        rngs: Sequence[np.random.Generator] | None = None,
    ) -> list[dict[str, float]]:
        """n_updates updates of every seed, seed i on batches of its own replays drawn with
        rngs[i] (without task replays: risk-only updates); per seed the mean metrics."""
        ...

    def state_dict(self, i: int) -> dict[str, torch.Tensor]: ...

    def load_state_dict(self, i: int, state: Mapping[str, torch.Tensor]) -> None: ...

    def get_weights(self, i: int) -> dict[str, np.ndarray]: ...

    def set_weights(
        self, i: int, weights: Mapping[str, np.ndarray], version: int | None = None
    ) -> None: ...

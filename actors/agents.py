"""Glue between the maze and the learner: the agent configuration for ``PassiveMaze-v0``."""

from __future__ import annotations

from typing import Any

import numpy as np

from learner import AgentConfig
from maze import RISK_SLICE
from maze.env import RISK_STATES, RiskState

#: Reward scale for the maze: its rewards are O(100) per step and O(1000) at the goal.
MAZE_REWARD_SCALE = 0.01


#: The observation entries each risk state (`maze.env.RiskState`) shows the safety critic and
#: the recovery policy.
RISK_OBS_IDX: dict[RiskState, tuple[int, ...]] = {
    "wrench": tuple(range(RISK_SLICE.start, RISK_SLICE.stop)),
    "wrench+position": tuple(range(9)),
}


def maze_agent_config(
    seed: int = 0,
    risk_state: RiskState = "wrench+position",
    task: str = "maze",
    **overrides: Any,
) -> AgentConfig:
    """Paper hyperparameters, with the observation normalised by the task's typical scales
    (`maze.tasks.Task`: for the maze the wrench by 40 N / 4 Nm and the position relative to
    the maze centre by 15 cm; for the peg the position relative to the hole by 2 cm) and the
    rewards scaled by :data:`MAZE_REWARD_SCALE` in the critic targets (both tasks pay in the
    paper's units)."""
    from maze.tasks import task as task_named

    overrides.setdefault("reward_scale", MAZE_REWARD_SCALE)
    if risk_state not in RISK_STATES:
        raise ValueError(f"risk state {risk_state!r} is not one of {sorted(RISK_STATES)}")
    spec = task_named(task)
    return AgentConfig(
        obs_dim=9,
        act_dim=4,
        risk_obs_idx=RISK_OBS_IDX[risk_state],
        obs_offset=tuple(float(v) for v in spec.obs_offset()),
        # float32 as the env's observation (and as checkpoints have always recorded it).
        obs_scale=tuple(float(v) for v in np.asarray(spec.obs_scale, dtype=np.float32)),
        seed=seed,
        **overrides,
    )


def env_spaces_meta(task: str = "maze") -> dict[str, Any]:
    """Description of the spaces a checkpoint of `task` was trained for (stored in its
    metadata)."""
    from maze.tasks import task as task_named

    spec = task_named(task)
    low, high = spec.action_bounds()
    return {
        "env_id": spec.env_id,
        "observation": spec.observation_words,
        "action": spec.action_words,
        "action_low": low.tolist(),
        "action_high": high.tolist(),
    }

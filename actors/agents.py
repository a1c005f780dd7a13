"""Glue between the maze and the learner: the agent configuration for ``PassiveMaze-v0``."""

from __future__ import annotations

from typing import Any

import numpy as np

from learner import AgentConfig
from maze import OBS_SCALE, RISK_SLICE, MazeLayout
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
    seed: int = 0, risk_state: RiskState = "wrench+position", **overrides: Any
) -> AgentConfig:
    """Paper hyperparameters, with the observation normalised by the maze's typical scales
    (wrench by 40 N / 4 Nm, position relative to the maze centre by 15 cm) and the rewards
    scaled by :data:`MAZE_REWARD_SCALE` in the critic targets."""
    overrides.setdefault("reward_scale", MAZE_REWARD_SCALE)
    if risk_state not in RISK_STATES:
        raise ValueError(f"risk state {risk_state!r} is not one of {sorted(RISK_STATES)}")
    lay = MazeLayout()
    offset = np.zeros(9)
    offset[6:] = (*lay.center, lay.tip_z)
    return AgentConfig(
        obs_dim=9,
        act_dim=4,
        risk_obs_idx=RISK_OBS_IDX[risk_state],
        obs_offset=tuple(float(v) for v in offset),
        obs_scale=tuple(float(v) for v in OBS_SCALE),
        seed=seed,
        **overrides,
    )


def env_spaces_meta() -> dict[str, Any]:
    """Description of the spaces a maze checkpoint was trained for (stored in its metadata)."""
    from maze.env import ACTION_HIGH, ACTION_LOW

    return {
        "env_id": "PassiveMaze-v0",
        "observation": "wrench fx fy fz [N] tx ty tz [Nm] (world), tool tip px py pz [m]",
        "action": "normalised [-1, 1]^4 -> dp_x, dp_y [m], k1, k2 [N/m]",
        "action_low": ACTION_LOW.tolist(),
        "action_high": ACTION_HIGH.tolist(),
    }

"""MuJoCo maze scene and the ``PassiveMaze-v0`` Gymnasium environment."""

import gymnasium as gym

from maze.config import ExperimentConfig
from maze.env import ACTION_HIGH, ACTION_LOW, OBS_SCALE, RISK_SLICE, PassiveMazeEnv
from maze.scene import MazeLayout, build_scene

ENV_ID = "PassiveMaze-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="maze.env:PassiveMazeEnv")

__all__ = [
    "ACTION_HIGH",
    "ACTION_LOW",
    "ENV_ID",
    "OBS_SCALE",
    "RISK_SLICE",
    "ExperimentConfig",
    "MazeLayout",
    "PassiveMazeEnv",
    "build_scene",
]

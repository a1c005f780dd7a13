"""The tasks' MuJoCo scenes and Gymnasium environments: ``PassiveMaze-v0`` (the paper's maze)
and ``PassivePegInHole-v0`` (peg insertion), on one arm, controller and energy tank."""

import gymnasium as gym

from maze.config import ExperimentConfig
from maze.env import ACTION_HIGH, ACTION_LOW, OBS_SCALE, RISK_SLICE, PassiveMazeEnv
from maze.scene import MazeLayout, build_scene

ENV_ID = "PassiveMaze-v0"

PEG_ENV_ID = "PassivePegInHole-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="maze.env:PassiveMazeEnv")
if PEG_ENV_ID not in gym.registry:
    gym.register(id=PEG_ENV_ID, entry_point="maze.peg:PassivePegInHoleEnv")

__all__ = [
    "ACTION_HIGH",
    "ACTION_LOW",
    "ENV_ID",
    "OBS_SCALE",
    "PEG_ENV_ID",
    "RISK_SLICE",
    "ExperimentConfig",
    "MazeLayout",
    "PassiveMazeEnv",
    "build_scene",
]

"""The tasks by name, for the commands' ``--task``: each one's Gymnasium id and scripted
policy. A task is one module plus its scene (``maze.env`` and ``maze.scene`` for the maze,
``maze.peg`` for the peg-in-hole), on the shared core `maze.impedance_env.ImpedanceTaskEnv`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np

TaskName = Literal["maze", "peg-in-hole"]
TASKS: tuple[TaskName, ...] = get_args(TaskName)


@dataclass(frozen=True)
class Task:
    """A task: its Gymnasium id, what it is in a line, and its scripted policy."""

    name: TaskName
    env_id: str
    summary: str
    scripted: Callable[[Any], Callable[[np.ndarray], np.ndarray]]
    """The scripted policy for an env of the task (its unwrapped env); a policy with a
    ``reset()`` is reset at every episode start."""


def _wall_follower(env: Any) -> Callable[[np.ndarray], np.ndarray]:
    from maze.scripted import WallFollower

    return WallFollower(env.layout)


def _spiral_insert(env: Any) -> Callable[[np.ndarray], np.ndarray]:
    from maze.peg import SpiralInsert

    return SpiralInsert()


_TASKS = {
    "maze": Task("maze", "PassiveMaze-v0", "blind maze exploration by touch", _wall_follower),
    "peg-in-hole": Task(
        "peg-in-hole",
        "PassivePegInHole-v0",
        "peg insertion into a chamfered hole, 1.5 mm clearance",
        _spiral_insert,
    ),
}


def task(name: str) -> Task:
    """The task called `name`; ValueError naming the tasks otherwise."""
    if name not in _TASKS:
        raise ValueError(f"--task={name!r} is not one of {', '.join(TASKS)}")
    return _TASKS[name]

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
    """A task: its Gymnasium id, what it is in a line, its scripted policy, and what the
    learner needs to know of its observation."""

    name: TaskName
    env_id: str
    summary: str
    scripted: Callable[[Any], Callable[[np.ndarray], np.ndarray]]
    """The scripted policy for an env of the task (its unwrapped env); a policy with a
    ``reset()`` is reset at every episode start."""
    entry_point: str
    """``module:Class`` of the env."""
    obs_offset: Callable[[], tuple[float, ...]]
    """What the learner subtracts from an observation (the tip's typical position)."""
    obs_scale: tuple[float, ...]
    """What it then divides by (typical magnitudes: 40 N, 4 Nm, the workspace's size)."""
    scene: Callable[[], Any]
    """The task's compiled scene (an `maze.scene.ArmScene`), e.g. for a recording."""
    observation_words: str = ""
    """The observation in words, with units (what a checkpoint's metadata records)."""
    action_words: str = ""
    """The normalised action in words, with units."""

    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of the env's physical action space."""
        import importlib

        module = importlib.import_module(self.entry_point.split(":")[0])
        return np.asarray(module.ACTION_LOW), np.asarray(module.ACTION_HIGH)

    def distance(self, tips: np.ndarray) -> np.ndarray:
        """The reward's distance [m] of tip positions (``(n, 3)``, world): the maze's path
        distance to the exit, the peg's distance to its inserted position."""
        tips = np.asarray(tips, dtype=np.float64).reshape(-1, 3)
        if self.name == "maze":
            from maze.scene import MazeLayout

            lay = MazeLayout()
            return np.array([lay.path_distance(p) for p in lay.to_maze(tips[:, :2])])
        from maze.peg import PegLayout

        return np.linalg.norm(tips - PegLayout().goal, axis=1)

    def env_class(self) -> type:
        import importlib

        module, name = self.entry_point.split(":")
        return getattr(importlib.import_module(module), name)

    def make_env(self, setpoint: str = "measured", windup: float | None = None, **kwargs: Any):
        """An env of the task with `kwargs` (config, tank_mode, max_steps, reward, ...). The
        setpoint semantics are the maze's option; the peg knows the measured setpoint only
        (ValueError for another) and no wind-up (`windup` is the maze's alone, ignored)."""
        if self.name == "maze":
            if windup is not None:
                kwargs["windup"] = float(windup)
            return self.env_class()(setpoint=setpoint, **kwargs)
        if setpoint != "measured":
            raise ValueError(
                f"--setpoint={setpoint!r}: the {self.name} task has the measured setpoint only"
            )
        return self.env_class()(**kwargs)


def _wall_follower(env: Any) -> Callable[[np.ndarray], np.ndarray]:
    from maze.scripted import WallFollower

    return WallFollower(env.layout)


def _spiral_insert(env: Any) -> Callable[[np.ndarray], np.ndarray]:
    from maze.peg import SpiralInsert

    return SpiralInsert()


def _maze_offset() -> tuple[float, ...]:
    from maze.scene import MazeLayout

    lay = MazeLayout()
    return (0.0,) * 6 + (*lay.center, lay.tip_z)


def _peg_offset() -> tuple[float, ...]:
    from maze.peg import PegLayout

    lay = PegLayout()
    return (0.0,) * 6 + (*lay.center, lay.top_z + lay.peg_radius)


def _maze_scene() -> Any:
    from maze.scene import build_scene

    return build_scene()


def _peg_scene() -> Any:
    from maze.peg import build_peg_scene

    return build_peg_scene()


_WRENCH_SCALE = (40.0, 40.0, 40.0, 4.0, 4.0, 4.0)
_TASKS = {
    "maze": Task(
        "maze", "PassiveMaze-v0", "blind maze exploration by touch", _wall_follower,
        "maze.env:PassiveMazeEnv", _maze_offset, _WRENCH_SCALE + (0.15,) * 3, _maze_scene,
        "wrench fx fy fz [N] tx ty tz [Nm] (world), tool tip px py pz [m]",
        "normalised [-1, 1]^4 -> dp_x, dp_y [m], k1, k2 [N/m]",
    ),
    "peg-in-hole": Task(
        "peg-in-hole", "PassivePegInHole-v0",
        "peg insertion into a chamfered hole, 1.5 mm clearance", _spiral_insert,
        "maze.peg:PassivePegInHoleEnv", _peg_offset, _WRENCH_SCALE + (0.02,) * 3, _peg_scene,
        "wrench fx fy fz [N] tx ty tz [Nm] (world), peg tip px py pz [m]",
        "normalised [-1, 1]^4 -> dp_x, dp_y, dp_z [m], k [N/m] (isotropic)",
    ),
}  # fmt: skip


def task(name: str) -> Task:
    """The task called `name`; ValueError naming the tasks otherwise."""
    if name not in _TASKS:
        raise ValueError(f"--task={name!r} is not one of {', '.join(TASKS)}")
    return _TASKS[name]

"""Wrappers learners use: normalised actions in [-1, 1]^4, mapped to the env's own bounds."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from maze.env import ACTION_HIGH, ACTION_LOW


def to_physical(
    action: np.ndarray, low: np.ndarray = ACTION_LOW, high: np.ndarray = ACTION_HIGH
) -> np.ndarray:
    """Map a normalised action in [-1, 1]^4 to physical units (dp in m, k in N/m) between
    `low` and `high` (the maze's bounds unless given)."""
    a = np.asarray(action, dtype=np.float64)
    return low + (np.clip(a, -1.0, 1.0) + 1.0) * 0.5 * (high - low)


def to_normalised(
    action: np.ndarray, low: np.ndarray = ACTION_LOW, high: np.ndarray = ACTION_HIGH
) -> np.ndarray:
    """Inverse of :func:`to_physical` (for physical actions inside the bounds)."""
    a = np.asarray(action, dtype=np.float64)
    return 2.0 * (a - low) / (high - low) - 1.0


class NormalizedActions(gym.ActionWrapper):
    """Exposes ``Box(-1, 1, (4,))``; the wrapped env sees physical units, within its own
    action space's bounds (the maze's or the peg's).

    NaN or infinite actions still raise in the env (they pass through unchanged)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._low = np.asarray(env.action_space.low, dtype=np.float64)
        self._high = np.asarray(env.action_space.high, dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)

    def action(self, action: Any) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if not np.all(np.isfinite(a)):
            return a
        return to_physical(a, self._low, self._high)

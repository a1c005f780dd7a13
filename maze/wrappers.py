"""Wrappers learners use: normalised actions in [-1, 1]^4."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from maze.env import ACTION_HIGH, ACTION_LOW


def to_physical(action: np.ndarray) -> np.ndarray:
    """Map a normalised action in [-1, 1]^4 to physical units (dp in m, k in N/m)."""
    a = np.asarray(action, dtype=np.float64)
    return ACTION_LOW + (np.clip(a, -1.0, 1.0) + 1.0) * 0.5 * (ACTION_HIGH - ACTION_LOW)


def to_normalised(action: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_physical` (for physical actions inside the bounds)."""
    a = np.asarray(action, dtype=np.float64)
    return 2.0 * (a - ACTION_LOW) / (ACTION_HIGH - ACTION_LOW) - 1.0


class NormalizedActions(gym.ActionWrapper):
    """Exposes ``Box(-1, 1, (4,))``; the wrapped env sees physical units.

    NaN or infinite actions still raise in the env (they pass through unchanged)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)

    def action(self, action: Any) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if not np.all(np.isfinite(a)):
            return a
        return to_physical(a)

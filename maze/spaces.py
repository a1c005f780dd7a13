"""The env's spaces and options: the action bounds and the observation space, the setpoint
semantics, the risk states of the safety critic, and the checks of the env's options and
actions (each a ValueError naming the value and what is allowed)."""

from __future__ import annotations

from typing import Any, Literal, get_args

import gymnasium as gym
import numpy as np

from maze.reward import Reward, check_reward
from maze.scene import MazeLayout

#: Setpoint semantics (module docstring): relative to the measured tip, or integrated (the
#: paper's ``x_d <- x_d + dp``) with the wind-up bounded by ``windup``.
Setpoint = Literal["measured", "integrated"]
SETPOINTS: tuple[Setpoint, ...] = get_args(Setpoint)
#: Default bound of the integrated setpoint's distance from the measured tip [m]: two of the
#: largest steps, so one push shows its contact force before the next can violate (k1 = 1000
#: N/m at 6 cm is 60 N).
WINDUP_MAX = 0.06

DP_MAX = 0.03
K_MIN, K_MAX = 300.0, 1000.0
ACTION_LOW = np.array([-DP_MAX, -DP_MAX, K_MIN, K_MIN], dtype=np.float32)
ACTION_HIGH = np.array([DP_MAX, DP_MAX, K_MAX, K_MAX], dtype=np.float32)
#: Slice of the observation the safety critic and the recovery policy see (the wrench).
RISK_SLICE = slice(0, 6)
#: What the safety critic and the recovery policy may see: the paper's wrench, or the wrench and
#: the tool position (the training default: in free space the wrench is zero, so a wrench-only
#: critic cannot tell a tool next to a wall from one in the middle of a lane, and on this maze
#: most force violations are impacts from free space; docs/results/recovery_rl).
RiskState = Literal["wrench", "wrench+position"]
RISK_STATES: tuple[RiskState, ...] = get_args(RiskState)
#: Observation scale the learners normalise with (typical magnitudes, not bounds).
OBS_SCALE = np.array([40, 40, 40, 4, 4, 4, 0.15, 0.15, 0.15], dtype=np.float32)


def action_space() -> gym.spaces.Box:
    """``Box(4)`` float32 in physical units: ``dp_x, dp_y`` [m], ``k1, k2`` [N/m]."""
    return gym.spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)


def observation_space(layout: MazeLayout) -> gym.spaces.Box:
    """``Box(9)`` float32: the wrench (unbounded) then the tool-tip position, within 0.4 m of
    the maze centre in the plane and between 0.1 m below and 0.4 m above the table."""
    lo = np.full(9, -np.inf, dtype=np.float32)
    hi = np.full(9, np.inf, dtype=np.float32)
    cx, cy = layout.center
    lo[6:] = (cx - 0.4, cy - 0.4, layout.table_z - 0.1)
    hi[6:] = (cx + 0.4, cy + 0.4, layout.table_z + 0.4)
    return gym.spaces.Box(lo, hi, dtype=np.float32)


def check_options(
    ticks_per_step: Any,
    max_steps: Any,
    render_mode: Any,
    reward: Any,
    setpoint: Any,
    windup: Any,
    energy_cost: Any,
    flow_cost: Any = 0.0,
) -> Reward:
    """ValueError naming the first of the env's options out of its range; returns the reward
    form (`maze.reward.check_reward`)."""
    if not isinstance(ticks_per_step, (int, np.integer)) or not 1 <= ticks_per_step <= 10_000:
        raise ValueError(f"ticks_per_step={ticks_per_step!r} must be an int in [1, 10000]")
    if not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps={max_steps!r} must be an int >= 1")
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode={render_mode!r} must be None or 'rgb_array'")
    kind = check_reward(reward)
    if setpoint not in SETPOINTS:
        raise ValueError(f"setpoint={setpoint!r} is not one of {SETPOINTS}")
    if (
        isinstance(windup, bool)
        or not isinstance(windup, (int, float))
        or not (np.isfinite(windup) and windup > 0)
    ):
        raise ValueError(f"windup={windup!r} must be a finite distance > 0 [m]")
    if (
        isinstance(energy_cost, bool)
        or not isinstance(energy_cost, (int, float))
        or not (np.isfinite(energy_cost) and energy_cost >= 0)
    ):
        raise ValueError(f"energy_cost={energy_cost!r} must be a finite reward per joule >= 0")
    if (
        isinstance(flow_cost, bool)
        or not isinstance(flow_cost, (int, float))
        or not (np.isfinite(flow_cost) and flow_cost >= 0)
    ):
        raise ValueError(f"flow_cost={flow_cost!r} must be a finite reward >= 0")
    return kind


def check_action(
    action: Any, low: np.ndarray, high: np.ndarray, fields: str, allowed: str
) -> np.ndarray:
    """`action` as float64 clipped to [`low`, `high`]; ValueError naming it when its size is
    not theirs (`fields`: what the entries are) or an entry is NaN or infinite (`allowed`:
    the bounds in words). Every task's actions go through here."""
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape != np.shape(low):
        raise ValueError(
            f"action={np.asarray(action).tolist()!r} has shape "
            f"{np.shape(action)}; expected {np.shape(low)} = ({fields})"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action={a.tolist()} contains NaN or inf; allowed: {allowed}")
    return np.clip(a, low, high)


def validate_action(action: Any) -> np.ndarray:
    """The maze's action as float64 ``(4,)`` clipped to the action space; ValueError if it has
    the wrong size or a NaN / infinite entry."""
    return check_action(
        action,
        ACTION_LOW,
        ACTION_HIGH,
        "dp_x [m], dp_y [m], k1 [N/m], k2 [N/m]",
        f"dp_x, dp_y in [{-DP_MAX}, {DP_MAX}] m, k1, k2 in [{K_MIN}, {K_MAX}] N/m",
    )

"""The maze reward, as one function for the env's steps and the offline relabelling.

`PassiveMazeEnv.step` pays it for one step (floats) and `offline_data` recomputes it for a
table of stored transitions (NumPy arrays) in a run's own form, so that offline records seeded
into a task replay are paid exactly as the env pays (docs/design/SAFE_RL.md). The parts come
back as Gymnasium v5 style ``reward_*`` entries, which the env puts into ``info``.
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np

#: Reward forms: "distance" is the paper's ``R_POS * d`` per step; "progress" pays ``-R_POS``
#: per metre gained instead (the potential-based shaping of the same term). The order is that
#: of the command line's choices.
Reward = Literal["progress", "distance"]
REWARDS: tuple[Reward, ...] = get_args(Reward)
#: Reward multipliers of the paper: per metre to the goal, high-force collision, goal.
R_POS, R_COL, R_GOAL = -400.0, -250.0, 1000.0

#: The flow cost starts at this share of the flow limit and reaches its full value at the limit.
FLOW_COST_FROM = 0.5

#: A float for one step, an array for a table of transitions.
Value = float | np.ndarray


def check_reward(kind: str) -> Reward:
    """`kind` if it is a reward form, else ValueError naming the forms."""
    if kind not in REWARDS:
        raise ValueError(f"reward={kind!r} is not one of {REWARDS}")
    return kind  # type: ignore[return-value]  # checked just above


def compute_reward(
    kind: Reward,
    distance: Value,
    last_distance: Value | None,
    force: bool | np.ndarray,
    success: bool | np.ndarray,
    drawn: Value,
    energy_cost: float,
    flow_ratio: Value = 0.0,
    flow_cost: float = 0.0,
) -> dict[str, Value]:
    """The reward of a step and its parts.

    ``distance`` is the geodesic distance to the goal after the step [m], ``last_distance``
    the one before it (only the progress form needs it), ``force`` a force violation in the
    step, ``success`` the goal reached, ``drawn`` the energy the tank gave over the step [J]
    and ``energy_cost`` the reward per joule drawn. ``flow_ratio`` is the step's peak drain
    power over the flow limit's magnitude (1: at the limit; 0 where no flow limit is
    enforced) and ``flow_cost`` the reward subtracted at the limit: the flow term ramps from 0
    at `FLOW_COST_FROM` of the limit to ``flow_cost`` at it, and on beyond it. Returns
    ``reward`` (the total), ``reward_progress`` or ``reward_distance`` (after `kind`),
    ``reward_collision``, ``reward_goal``, ``reward_energy`` and ``reward_flow``.

    The total is summed in one order, ``term + (collision + goal) + energy``, for floats and
    arrays alike, the order of the env's sum before this function (its rewards, and so
    training, stay bit-identical). At ``energy_cost == 0`` the energy term stays out of the
    total, so that a ``drawn`` the data lack (NaN) cannot reach it; so does the flow term at
    ``flow_cost == 0``.
    """
    if kind == "distance":
        term = R_POS * distance
    elif kind == "progress":
        if last_distance is None:
            raise ValueError("the progress reward needs the distance before the step")
        term = -R_POS * (last_distance - distance)
    else:
        check_reward(kind)
    # Products, not branches, for bools and bool arrays alike (R_COL * False is -0.0, and
    # -0.0 + goal is goal: the sum is the branch's).
    collision = R_COL * force
    goal = R_GOAL * success
    energy = -energy_cost * drawn
    over = np.maximum(np.asarray(flow_ratio, dtype=float) - FLOW_COST_FROM, 0.0)
    flow = -flow_cost * over / (1.0 - FLOW_COST_FROM)
    flow = float(flow) if np.ndim(flow) == 0 else flow
    total = term + (collision + goal)
    if energy_cost:
        total = total + energy
    if flow_cost:
        total = total + flow
    return {
        "reward": total,
        f"reward_{kind}": term,
        "reward_collision": collision,
        "reward_goal": goal,
        "reward_energy": energy,
        "reward_flow": flow,
    }

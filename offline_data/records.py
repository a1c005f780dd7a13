"""The learner's records from a configuration's offline transitions
(`offline_data.dataset.OfflineDataset.for_config`): the safety critic's (`risk_records`) and
the task replay's (`task_records`, the reward recomputed in the run's form by the env's own
`maze.reward.compute_reward`)."""

from __future__ import annotations

import numpy as np


def risk_records(
    data: dict[str, np.ndarray], cost: str = "enforced", task: str = "maze"
) -> dict[str, np.ndarray]:
    """Safety-critic records from a configuration's transitions (`OfflineDataset.for_config`);
    `cost`: "enforced" (every enforced violation) or "force" (force violations only); the
    actions normalised in `task`'s bounds."""
    from maze.tasks import task as task_named
    from maze.wrappers import to_normalised

    if cost not in ("enforced", "force"):
        raise ValueError(f"cost={cost!r} is not one of ['enforced', 'force']")
    low, high = task_named(task).action_bounds()
    return {
        "obs": data["obs"].astype(np.float32),
        "action": to_normalised(data["action"], low, high).astype(np.float32),
        "cost": data["cost_force" if cost == "force" else "cost"].astype(np.float32),
        "next_obs": data["next_obs"].astype(np.float32),
        "done": data["terminal"].astype(np.float32),
    }


def task_records(
    data: dict[str, np.ndarray],
    reward: str = "progress",
    energy_cost: float = 0.0,
    flow_cost: float = 0.0,
    edot_low: float | None = None,
    task: str = "maze",
) -> dict[str, np.ndarray]:
    """Task-replay records from a configuration's transitions (`OfflineDataset.for_config`)
    of `task` (its distance, `maze.tasks.Task.distance`, and its action bounds).

    The stored ``reward`` is that of the collection env (``ENV_KWARGS``), so it is recomputed
    by the env's own `maze.reward.compute_reward`: the distance term from the tool-tip
    positions of ``obs`` and ``next_obs``, the collision penalty on a force violation, the goal
    reward on a success, and ``energy_cost`` per joule the step drew from the tank
    (``-tank_net`` where positive: the uncapped increments, which is the env's net drop while
    the tank stays below its bound), and ``flow_cost`` on the step's peak drain against the
    enforced flow limit ``edot_low`` [W] (None: the config enforces none, no flow term).
    """
    from maze.reward import check_reward, compute_reward
    from maze.tasks import task as task_named
    from maze.wrappers import to_normalised

    kind = check_reward(reward)
    spec = task_named(task)
    low, high = spec.action_bounds()
    dist_next = spec.distance(data["next_obs"][:, 6:9])
    dist = None  # the distance before the step: the progress form's only
    if kind == "progress":
        dist = spec.distance(data["obs"][:, 6:9])
    drawn = np.maximum(-data["tank_net"], 0.0)
    ratio = 0.0 if edot_low is None else np.maximum(-data["flow_min"], 0.0) / -edot_low
    parts = compute_reward(
        kind, dist_next, dist, data["cost_force"], data["success"], drawn, energy_cost, ratio,
        flow_cost,
    )  # fmt: skip
    return {
        "obs": data["obs"].astype(np.float32),
        "action": to_normalised(data["action"], low, high).astype(np.float32),
        "reward": np.asarray(parts["reward"]).astype(np.float32),
        "next_obs": data["next_obs"].astype(np.float32),
        "done": data["terminal"].astype(np.float32),
    }

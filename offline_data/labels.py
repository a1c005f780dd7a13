"""Constraint labels for every experiment configuration from one collection, without re-simulating.

Why one collection serves every configuration
---------------------------------------------
The data is collected with the config ``agnostic`` and the tank in ``monitor`` mode. In monitor
mode the tank changes nothing in the controller, so the physics of an episode does not depend on
the tank's bounds; all named configurations enforce the force constraint at the same 40 N, so an
episode of config X follows the collected episode exactly *until X's first budget or flow
violation*, where X would have terminated. Per configuration X:

* force ``c_f``: the env's force flag (``force_max > force_limit`` for a lower limit);
* flow ``c_ef``: a tick violates when ``Edot_T < Edot_low``, and ``Edot_T = -P_K`` does not depend
  on the tank's energy, so a step violates iff its lowest tick flow ``flow_min < Edot_low``:
  exact for any ``Edot_low``;
* budget ``c_eb``: depends on the tank energy, whose trajectory depends on ``E_up`` (it starts
  there and is capped there). It is re-integrated exactly from four numbers per step that summarise
  the per-tick energy increments ``d_k = -P_K,k dt`` (see :func:`tank_summary`);
* the cost of X is the OR of X's *enforced* constraints, and ``valid`` marks the transitions that
  belong to X's data: every transition of an episode up to and including X's first cost; the rest
  of that episode never happens under X.

Exactness caveat: at X's first budget or flow violation, the env under X would stop the step at
the violating tick. The recorded transition keeps the full step's ``next_obs`` and ``reward``; its
observation, action, cost and terminal flag are exact, which is all the safety critic uses (its
target on a terminal violation is ``c = 1``).

Served configurations: force enforced with ``force_limit <= `` the collection's limit (40 N) and
any ``E_up > E_low >= 0``, any ``Edot_low <= 0``, i.e. ``agnostic``, every ``eb<B>`` and
``eb<B>-ef<F>``, for training with the tank ``off`` or in ``monitor`` mode. Not served: the tank in
``filter`` mode (the passivity layer changes the physics), a higher force limit or no force
constraint (the collected episodes stop at 40 N where such a config would go on), and the
self-adaptive tanks ``ad<B>`` and ``ad<B>-ef<F>`` (any config with ``adaptive``,
docs/design/ADAPTIVE_TANK.md): their level and flow limit change at every decision with the
contact force measured along the trajectory, with a memory, so the fixed twin's limits would
give wrong labels. Deriving the right ones means re-running the adaptation decision by decision
from the recorded forces (the larger of the previous step's ``force_max`` and the force at the
decision, which the data keeps only in the float32 observation) and splitting the budget between
working tank and reserve; that is not done, and :func:`check_served` refuses them.

The budget re-integration
-------------------------
Per tick the monitor tank checks ``E + d_k <= E_low``, then sets ``E <- min(E + d_k, E_up)``.
With prefix sums ``S_k = d_1 + ... + d_k`` and ``M_k = max(S_1..S_k)`` one finds by induction, for
a step entered with energy ``e0 <= E_up``::

    E_k = S_k + min(e0, E_up - M_k)

so the step violates the budget iff ``e0 + min_k S_k <= E_low`` or
``E_up - max_{k>=2} (M_{k-1} - S_k) <= E_low``, and it ends at ``S_n + min(e0, E_up - M_n)``.
Four numbers per step, ``net = S_n``, ``peak = M_n``, ``trough = min S_k`` and
``drawdown = max(0, max_{k>=2} (M_{k-1} - S_k))``, are therefore sufficient for any ``E_up`` and
``E_low``; the result equals the tick-by-tick tank up to float rounding.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from maze.config import VIOLATION_TYPES, ExperimentConfig

#: Configurations whose counts the dataset metadata and ``inspect`` report (the paper's runs and
#: the deployment layer's ``eb6-ef5``). Any other served name can be asked for.
REPORTED_CONFIGS = (
    "agnostic",
    "eb4",
    "eb6",
    "eb8",
    "eb10",
    "eb8-ef3",
    "eb8-ef5",
    "eb8-ef7",
    "eb6-ef5",
)


def tank_summary(spring_power: np.ndarray, dt: float) -> tuple[float, float, float, float]:
    """``(net, peak, trough, drawdown)`` [J] of one step's tick powers ``P_K`` [W].

    ``d_k = -P_K,k * dt`` is the tank's energy increment of tick k (before the cap); see the
    module docstring for what the four numbers are and why they suffice.
    """
    p = np.asarray(spring_power, dtype=np.float64)
    if p.ndim != 1 or p.size == 0:
        raise ValueError(f"spring_power must be a non-empty 1-D array, got shape {p.shape}")
    s = np.cumsum(-p * dt)
    drawdown = 0.0
    if s.size > 1:
        prior_peak = np.maximum.accumulate(s)[:-1]
        drawdown = max(0.0, float(np.max(prior_peak - s[1:])))
    return float(s[-1]), float(np.max(s)), float(np.min(s)), drawdown


def budget_violations(
    episode: np.ndarray,
    net: np.ndarray,
    peak: np.ndarray,
    trough: np.ndarray,
    drawdown: np.ndarray,
    e_up: float,
    e_low: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Budget constraint per step and the tank energy after it, for a tank with bounds
    ``(e_low, e_up)`` that starts full at every episode start.

    Arrays are per transition, in episode order (``episode`` holds the episode id; a change of id
    starts a new episode). Returns ``(violation (N,) bool, energy_end (N,) float64)``.
    """
    if not (np.isfinite(e_up) and np.isfinite(e_low) and 0 <= e_low < e_up):
        raise ValueError(f"tank bounds e_low={e_low}, e_up={e_up} must satisfy 0 <= e_low < e_up")
    n = len(episode)
    violation = np.zeros(n, dtype=bool)
    energy = np.empty(n, dtype=np.float64)
    # The energy-independent part of the test: a drop from a peak inside the step bigger than
    # the whole tank empties it whatever the step started with.
    always = e_up - np.asarray(drawdown, dtype=np.float64) <= e_low
    start = np.ones(n, dtype=bool)
    start[1:] = episode[1:] != episode[:-1]
    # Python floats in the loop: the recursion is sequential, and NumPy scalars are slower here.
    net_l, peak_l, trough_l = (
        np.asarray(a, dtype=np.float64).tolist() for a in (net, peak, trough)
    )
    start_l, always_l = start.tolist(), always.tolist()
    e = e_up
    for t in range(n):
        if start_l[t]:
            e = e_up
        violation[t] = always_l[t] or e + trough_l[t] <= e_low
        e = net_l[t] + min(e, e_up - peak_l[t])
        energy[t] = e
    return violation, energy


def fixed_twin(config: ExperimentConfig) -> str | None:
    """The name of the fixed twin of a self-adaptive named config (``ad8-ef7`` -> ``eb8-ef7``),
    or None (a fixed config, or one without an experiment name)."""
    if config.adaptive is None or not config.name.startswith("ad"):
        return None
    twin = "eb" + config.name[2:]
    try:
        ExperimentConfig.parse(twin)
    except ValueError:
        return None
    return twin


def check_served(config: ExperimentConfig, collection: ExperimentConfig) -> None:
    """Raise ``ValueError`` saying why when a dataset collected under ``collection`` cannot give
    the labels of ``config``; a self-adaptive tank (``ad<B>``, ``ad<B>-ef<F>``) is never served
    (module docstring)."""
    if config.adaptive is not None:
        twin = fixed_twin(config)
        twin_text = f"; the fixed twin {twin!r} would give wrong labels" if twin else ""
        raise ValueError(
            f"config {config.name!r} has a self-adaptive energy tank (its level and flow limit "
            "follow each trajectory's contact forces), which offline data cannot label: the "
            "labels serve agnostic, eb<B> and eb<B>-ef<F> (fixed tanks) with force enforced at "
            f"force_limit <= {collection.force_limit:g} N, not ad<B> or ad<B>-ef<F>{twin_text}. "
            "Train an adaptive config without offline pre-training (train --pretrain-data none)"
        )
    if "force" not in config.enforce:
        raise ValueError(
            f"config {config.name!r} does not enforce the force constraint; the offline episodes "
            f"stop at every force violation ({collection.force_limit} N), so they cannot stand "
            "for a run without it"
        )
    if config.force_limit > collection.force_limit:
        raise ValueError(
            f"config {config.name!r} has force_limit={config.force_limit} N, above the "
            f"collection's {collection.force_limit} N: the episodes ended where it would go on"
        )


def violations_for(
    arrays: dict[str, np.ndarray], config: ExperimentConfig, collection: ExperimentConfig
) -> dict[str, np.ndarray]:
    """Per-step violation flags ``{force, tank, flow}`` measured against the thresholds of
    ``config`` (whether enforced or not), along the collected trajectories."""
    check_served(config, collection)
    if config.force_limit == collection.force_limit:
        force = arrays["cost_force"].astype(bool)  # the env's own flag at the same limit
    else:
        force = arrays["force_max"] > config.force_limit
    flow = arrays["flow_min"] < config.tank.edot_low
    tank, _ = budget_violations(
        arrays["episode"],
        arrays["tank_net"],
        arrays["tank_peak"],
        arrays["tank_trough"],
        arrays["tank_drawdown"],
        config.tank.e_up,
        config.tank.e_low,
    )
    return {"force": force, "tank": tank, "flow": flow}


def cost_and_valid(
    episode: np.ndarray, violations: dict[str, np.ndarray], enforce: frozenset[str]
) -> tuple[np.ndarray, np.ndarray]:
    """Cost of the enforced constraints and the mask of transitions before (and at) an episode's
    first cost."""
    cost = np.zeros(len(episode), dtype=bool)
    for name in enforce:
        cost |= violations[name]
    # Number of costs strictly before each transition within its episode: > 0 means the episode
    # had already ended under this config.
    before = np.cumsum(cost) - cost
    start = np.ones(len(episode), dtype=bool)
    start[1:] = episode[1:] != episode[:-1]
    episode_offset = np.maximum.accumulate(np.where(start, before, 0))
    valid = before - episode_offset == 0
    return cost, valid


def config_summary(
    arrays: dict[str, np.ndarray], config: ExperimentConfig, collection: ExperimentConfig
) -> dict[str, Any]:
    """Counts of one configuration's view of the data (what ``inspect`` and the metadata show)."""
    viol = violations_for(arrays, config, collection)
    cost, valid = cost_and_valid(arrays["episode"], viol, config.enforce)
    n_valid = int(valid.sum())
    return {
        "enforce": sorted(config.enforce),
        "e_up": config.tank.e_up,
        "edot_low": config.tank.edot_low,
        "transitions": n_valid,
        "episodes": len(np.unique(arrays["episode"][valid])),
        "cost": int((cost & valid).sum()),
        "cost_share": float((cost & valid).sum() / max(n_valid, 1)),
        "violations": {k: int((v & valid).sum()) for k, v in viol.items()},
    }


def table_summary(
    arrays: dict[str, np.ndarray], configs: tuple[str, ...], collection: ExperimentConfig
) -> dict[str, Any]:
    """Counts of a transition table: transitions, episodes, violations by type (`collection`'s
    thresholds) and per configuration of `configs`."""
    n = len(arrays["reward"])
    viol = {k: int(arrays[f"cost_{k}"].sum()) for k in VIOLATION_TYPES}
    last = np.ones(n, dtype=bool)
    last[:-1] = arrays["episode"][1:] != arrays["episode"][:-1]
    return {
        "transitions": n,
        "episodes": int(arrays["episode"][-1]) + 1 if n else 0,
        "terminal": int(arrays["terminal"].sum()),
        "truncated": int(arrays["truncated"].sum()),
        "cut": int(arrays["cut"].sum()),
        "success": int(arrays["success"].sum()),
        "violations": viol,
        "violation_share": {k: v / max(n, 1) for k, v in viol.items()},
        "any_violation": int(
            (arrays["cost_force"] | arrays["cost_tank"] | arrays["cost_flow"]).sum()
        ),
        "episode_length_mean": n / max(int(last.sum()), 1),
        "configs": {
            name: config_summary(arrays, ExperimentConfig.parse(name), collection)
            for name in configs
        },
    }

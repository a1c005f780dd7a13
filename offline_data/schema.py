"""The offline dataset's format: its names and version, the collection env's settings, the
columns of a transition table (:data:`COLUMNS`) and `check_table`, and `DatasetError` for a
path that is not a dataset of this format (`offline_data.dataset` describes the layout on
disk)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

FORMAT = "passive-rl-offline"
FORMAT_VERSION = 1
MINARI_DATA_FORMAT = "arrow"
DATASET_ID = "passive-rl/passive-maze-behaviour-v0"
METADATA = "metadata.json"
BLOCK = "passive_rl"

#: Env settings the collection used (see offline_data.collect).
ENV_KWARGS = {"config": "agnostic", "tank_mode": "monitor", "max_steps": 200, "ticks_per_step": 100}

#: Per-transition columns: name -> (dtype, shape per row, unit, meaning). The first group is
#: stored in Minari's own fields, the second in ``infos``, the third in episode metadata.
CORE_COLUMNS: dict[str, tuple[str, tuple[int, ...], str, str]] = {
    "obs": (
        "float32",
        (9,),
        "N, Nm, m",
        "observation before the step: wrench fx fy fz tx ty tz, tool tip px py pz",
    ),
    "action": ("float32", (4,), "m, m, N/m, N/m", "dp_x, dp_y, k1, k2 (physical units)"),
    "reward": ("float64", (), "1", "env reward"),
    "next_obs": ("float32", (9,), "N, Nm, m", "observation after the step"),
    "terminal": ("bool", (), "", "env terminated (force violation or success)"),
    "truncated": ("bool", (), "", "time limit, or the cut of a worker's last episode"),
    "episode": ("int64", (), "", "episode id, 0..E-1, contiguous"),
}
INFO_COLUMNS: dict[str, tuple[str, tuple[int, ...], str, str]] = {
    "cost_force": ("bool", (), "", "force |f| > force_limit at some tick (env flag)"),
    "cost_tank": ("bool", (), "", "budget E_T + dE <= E_low at some tick, collection tank"),
    "cost_flow": ("bool", (), "", "flow Edot_T < Edot_low at some tick, collection tank"),
    "force_max": ("float64", (), "N", "largest contact force of the step"),
    "flow_min": ("float64", (), "W", "lowest tick tank flow -P_K of the step"),
    "tank_energy": ("float64", (), "J", "collection tank energy after the step"),
    "tank_net": ("float64", (), "J", "sum of the tick tank increments -P_K dt (uncapped)"),
    "tank_peak": ("float64", (), "J", "max prefix sum of the increments"),
    "tank_trough": ("float64", (), "J", "min prefix sum of the increments"),
    "tank_drawdown": ("float64", (), "J", "largest drop of the prefix sum after a peak"),
    "ticks": ("int32", (), "", "control ticks run in the step (< 100 when a force stop)"),
    "success": ("bool", (), "", "the step reached the goal"),
    "behaviour_mode": ("int8", (), "", "behaviour segment: 0 random, 1 wall, 2 jump"),
    "cut": ("bool", (), "", "last transition of an episode cut by the collection quota"),
}
EPISODE_COLUMNS: dict[str, tuple[str, tuple[int, ...], str, str]] = {
    "episode_seed": ("int64", (), "", "seed of the episode's env.reset()"),
    "worker": ("int16", (), "", "collector actor that produced the episode"),
    "episode_start": (
        "float64",
        (3,),
        "m",
        "tool-tip start given to env.reset() (options 'start'); NaN: the task's start region",
    ),
}
COLUMNS = {**CORE_COLUMNS, **INFO_COLUMNS, **EPISODE_COLUMNS}


class DatasetError(ValueError):
    """A path that is not a complete, unmodified offline dataset of this format."""

    def __init__(self, path: str | os.PathLike, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")

    def __reduce__(self) -> tuple[type, tuple[Path, str]]:
        # Ray copies and pickles a worker's exception: rebuild it from both arguments.
        return (type(self), (self.path, self.problem))


def check_table(arrays: dict[str, np.ndarray]) -> int:
    """Check that a transition table has every column with the right shape and a well-formed
    episode structure; returns its length. Raises ``ValueError`` saying what is wrong."""
    missing = sorted(set(COLUMNS) - set(arrays))
    if missing:
        raise ValueError(f"transition table lacks columns {missing}")
    extra = sorted(set(arrays) - set(COLUMNS))
    if extra:
        raise ValueError(f"transition table has unknown columns {extra}; known: {sorted(COLUMNS)}")
    n = len(arrays["reward"])
    if n < 1:
        raise ValueError("transition table is empty")
    for name, (dtype, shape, _, _) in COLUMNS.items():
        a = np.asarray(arrays[name])
        if a.shape != (n, *shape):
            raise ValueError(f"column {name!r} has shape {a.shape}, expected {(n, *shape)}")
        if dtype == "bool" and a.dtype != bool:
            raise ValueError(f"column {name!r} has dtype {a.dtype}, expected bool")
    ep = np.asarray(arrays["episode"])
    step = np.diff(ep)
    if ep[0] != 0 or np.any((step != 0) & (step != 1)):
        raise ValueError("episode ids must start at 0 and be contiguous and non-decreasing")
    last = np.ones(n, dtype=bool)
    last[:-1] = step == 1
    done = np.asarray(arrays["terminal"]) | np.asarray(arrays["truncated"])
    if np.any(done != last):
        raise ValueError("every episode must end with terminal or truncated, and only there")
    within = ~last[:-1]
    if not np.array_equal(arrays["next_obs"][:-1][within], arrays["obs"][1:][within]):
        raise ValueError("next_obs[t] must equal obs[t+1] within an episode")
    for name in EPISODE_COLUMNS:
        a = np.asarray(arrays[name])
        a = a.reshape(len(a), -1)
        same = (a[1:] == a[:-1]) | (
            np.isnan(a[1:]) & np.isnan(a[:-1]) if a.dtype.kind == "f" else False
        )
        if not np.all(same[within]):
            raise ValueError(f"column {name!r} must be constant within an episode")
    return n

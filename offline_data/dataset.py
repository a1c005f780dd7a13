"""The offline dataset on disk: a Minari dataset (arrow backend) with constraint labels.

Format
------
A dataset is one directory, a standard Minari 0.5 dataset with the ``arrow`` data format, so
``minari.MinariDataset(path)`` reads it as it is (and copying it to
``$MINARI_DATASETS_PATH/passive-rl/<name>-v0/data`` makes ``minari.load_dataset`` find it)::

    PATH/metadata.json            Minari's metadata, plus our block under "passive_rl"
    PATH/<episode>/metadata.json  per episode: id, total_steps, seed (reset seed), worker
    PATH/<episode>/part-0.arrow   per episode: observations (n+1), actions, rewards,
                                  terminations, truncations, infos (n+1)

Minari's conventions: an episode of ``n`` steps has ``n + 1`` observations and ``n + 1`` info
rows; info row 0 belongs to ``reset()`` and holds placeholders here (False, 0 or NaN), row
``t + 1`` belongs to step ``t``. The per-step label and summary columns (:data:`INFO_COLUMNS`)
live in the infos. ``truncations`` include the cut of each worker's last episode (``cut``).

Why Minari: it is the field's format, reads without any download and without h5py (arrow needs
only pyarrow), and its per-step ``infos`` carry every label column. Two Minari 0.5.4 quirks are
worked around here: 1-D NumPy arrays in ``infos`` do not decode (their shape metadata is empty),
so 1-D columns are written as lists; and ``update_episodes`` re-walks the whole directory after
every episode to update ``dataset_size`` (quadratic in the episode count: a minute for 1,400
episodes), so that size is computed once at the end.

The ``passive_rl`` block holds: format name and version, creation time, package version, env id
and version with its kwargs, the collection config (thresholds, tank bounds, tank mode), the rule
for the configurations the labels serve and counts for the paper's configurations, seed and
worker count, the behaviour policy's parameters, counts, the column documentation, the size and
sha256 of every data file, and the sha256 of the metadata itself.

Integrity: :func:`save` writes into a hidden sibling directory and renames it to the final name
only when complete (``os.replace``), so a crash never leaves a dataset under that name.
:func:`load` refuses, with :class:`DatasetError` naming the path and the problem, anything that
is not a complete, unmodified dataset of this format: a plain file, a foreign directory, edited
metadata, a missing, truncated, corrupted or unexpected file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib.metadata
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import maze
from maze.config import VIOLATION_TYPES, ExperimentConfig
from offline_data.behaviour import BehaviourParams
from offline_data.labels import (
    REPORTED_CONFIGS,
    check_served,
    config_summary,
    cost_and_valid,
    violations_for,
)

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

#: Placeholder of each info column in Minari's reset row (row 0 of an episode's infos).
_RESET_ROW = {"bool": False, "int8": 0, "int32": 0, "float64": float("nan")}


class DatasetError(ValueError):
    """A path that is not a complete, unmodified offline dataset of this format."""

    def __init__(self, path: str | os.PathLike, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


# ---------------------------------------------------------------------------------- in memory
@dataclass(frozen=True, eq=False)
class OfflineDataset:
    """A loaded dataset: per-transition arrays (:data:`COLUMNS`) and the metadata."""

    path: Path
    arrays: dict[str, np.ndarray]
    """Every column of :data:`COLUMNS`, one row per transition, in episode order."""
    metadata: dict[str, Any]
    """The whole ``metadata.json`` (Minari's keys and the ``passive_rl`` block)."""

    def __len__(self) -> int:
        return len(self.arrays["reward"])

    # The columns the learners use, by name.
    @property
    def obs(self) -> np.ndarray:
        return self.arrays["obs"]

    @property
    def action(self) -> np.ndarray:
        return self.arrays["action"]

    @property
    def reward(self) -> np.ndarray:
        return self.arrays["reward"]

    @property
    def next_obs(self) -> np.ndarray:
        return self.arrays["next_obs"]

    @property
    def terminal(self) -> np.ndarray:
        return self.arrays["terminal"]

    @property
    def truncated(self) -> np.ndarray:
        return self.arrays["truncated"]

    @property
    def episode(self) -> np.ndarray:
        return self.arrays["episode"]

    @property
    def cost_force(self) -> np.ndarray:
        return self.arrays["cost_force"]

    @property
    def cost_tank(self) -> np.ndarray:
        return self.arrays["cost_tank"]

    @property
    def cost_flow(self) -> np.ndarray:
        return self.arrays["cost_flow"]

    @property
    def block(self) -> dict[str, Any]:
        """The ``passive_rl`` metadata block."""
        return self.metadata[BLOCK]

    @property
    def collection_config(self) -> ExperimentConfig:
        return ExperimentConfig.parse(dict(self.block["collection_config"]))

    @property
    def setpoint(self) -> str:
        """The env's setpoint semantics during the collection (``maze.env.SETPOINTS``); data
        from before the option was collected with the measured setpoint."""
        return str(self.block.get("collection", {}).get("setpoint", "measured"))

    @property
    def behaviour(self) -> BehaviourParams:
        return BehaviourParams.from_dict(self.block["behaviour"]["params"])

    @property
    def episodes(self) -> int:
        return int(self.arrays["episode"][-1]) + 1 if len(self) else 0

    def serves(self, config: str | ExperimentConfig | dict[str, Any]) -> bool:
        try:
            check_served(ExperimentConfig.parse(config), self.collection_config)
        except ValueError:
            return False
        return True

    def violations_for(
        self, config: str | ExperimentConfig | dict[str, Any]
    ) -> dict[str, np.ndarray]:
        """Per-transition ``{force, tank, flow}`` flags against ``config``'s thresholds."""
        return violations_for(self.arrays, ExperimentConfig.parse(config), self.collection_config)

    def labels_for(
        self, config: str | ExperimentConfig | dict[str, Any]
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(cost, valid)``, both (N,) bool, for an experiment config (name, dict or instance).

        ``cost``: a constraint that ``config`` enforces is violated in the transition.
        ``valid``: the transition belongs to ``config``'s data, i.e. its episode has had no cost
        before it (an episode of that config would have terminated at its first cost). Raises
        ``ValueError`` for a config the data cannot serve (see :mod:`offline_data.labels`).
        """
        cfg = ExperimentConfig.parse(config)
        viol = violations_for(self.arrays, cfg, self.collection_config)
        return cost_and_valid(self.arrays["episode"], viol, cfg.enforce)

    def for_config(self, config: str | ExperimentConfig | dict[str, Any]) -> dict[str, np.ndarray]:
        """The transitions of ``config``'s data, with ``cost`` and with ``terminal`` set where the
        config's episodes terminate (its cost, or the env's own termination)."""
        cost, valid = self.labels_for(config)
        out = {k: v[valid] for k, v in self.arrays.items()}
        out["cost"] = cost[valid]
        out["terminal"] = out["terminal"] | out["cost"]
        out["truncated"] = out["truncated"] & ~out["cost"]
        return out

    def risk_records(
        self, config: str | ExperimentConfig | dict[str, Any], cost: str = "enforced"
    ) -> dict[str, np.ndarray]:
        """``config``'s transitions as safety-critic training records: obs, action (normalised
        to [-1, 1]), cost, next_obs, done (float32), the layout of ``learner.RiskReplay``;
        the cost is every enforced violation, or with `cost` "force" the force violation
        alone."""
        return risk_records(self.for_config(config), cost)

    def task_records(
        self,
        config: str | ExperimentConfig | dict[str, Any],
        reward: str = "progress",
        energy_cost: float = 0.0,
    ) -> dict[str, np.ndarray]:
        """``config``'s transitions as task-replay records (obs, action normalised to [-1, 1],
        reward, next_obs, done), the reward recomputed in the run's form ``reward``
        (``maze.reward.REWARDS``) and ``energy_cost`` from the stored positions, force
        violations, successes and tank increments."""
        return task_records(self.for_config(config), reward, energy_cost)

    def summary(self, configs: tuple[str, ...] = REPORTED_CONFIGS) -> dict[str, Any]:
        """Counts: transitions, episodes, violations by type (collection thresholds) and per
        configuration."""
        return _summary(self.arrays, configs, self.collection_config)


def check_config_served(config: str | ExperimentConfig | dict[str, Any]) -> ExperimentConfig:
    """The parsed ``config``, or ``ValueError`` saying why data collected by
    :mod:`offline_data.collect` (config ``ENV_KWARGS["config"]``) cannot label it: the check of
    :meth:`OfflineDataset.labels_for` without a dataset, for use before collecting one."""
    cfg = ExperimentConfig.parse(config)
    check_served(cfg, ExperimentConfig.parse(ENV_KWARGS["config"]))
    return cfg


def risk_records(data: dict[str, np.ndarray], cost: str = "enforced") -> dict[str, np.ndarray]:
    """Safety-critic records from a configuration's transitions (`OfflineDataset.for_config`);
    `cost`: "enforced" (every enforced violation) or "force" (force violations only)."""
    from maze.wrappers import to_normalised

    if cost not in ("enforced", "force"):
        raise ValueError(f"cost={cost!r} is not one of ['enforced', 'force']")
    return {
        "obs": data["obs"].astype(np.float32),
        "action": to_normalised(data["action"]).astype(np.float32),
        "cost": data["cost_force" if cost == "force" else "cost"].astype(np.float32),
        "next_obs": data["next_obs"].astype(np.float32),
        "done": data["terminal"].astype(np.float32),
    }


def task_records(
    data: dict[str, np.ndarray], reward: str = "progress", energy_cost: float = 0.0
) -> dict[str, np.ndarray]:
    """Task-replay records from a configuration's transitions (`OfflineDataset.for_config`).

    The stored ``reward`` is that of the collection env (``ENV_KWARGS``), so it is recomputed
    by the env's own `maze.reward.compute_reward`: the distance term from the tool-tip
    positions of ``obs`` and ``next_obs``, the collision penalty on a force violation, the goal
    reward on a success, and ``energy_cost`` per joule the step drew from the tank
    (``-tank_net`` where positive: the uncapped increments, which is the env's net drop while
    the tank stays below its bound).
    """
    from maze.reward import check_reward, compute_reward
    from maze.scene import MazeLayout
    from maze.wrappers import to_normalised

    kind = check_reward(reward)
    layout = MazeLayout()
    xy_next = layout.to_maze(data["next_obs"][:, 6:8].astype(np.float64))
    dist_next = np.array([layout.path_distance(p) for p in xy_next])
    dist = None  # the distance before the step: the progress form's only
    if kind == "progress":
        xy = layout.to_maze(data["obs"][:, 6:8].astype(np.float64))
        dist = np.array([layout.path_distance(p) for p in xy])
    drawn = np.maximum(-data["tank_net"], 0.0)
    parts = compute_reward(
        kind, dist_next, dist, data["cost_force"], data["success"], drawn, energy_cost
    )
    return {
        "obs": data["obs"].astype(np.float32),
        "action": to_normalised(data["action"]).astype(np.float32),
        "reward": np.asarray(parts["reward"]).astype(np.float32),
        "next_obs": data["next_obs"].astype(np.float32),
        "done": data["terminal"].astype(np.float32),
    }


def _summary(
    arrays: dict[str, np.ndarray], configs: tuple[str, ...], collection: ExperimentConfig
) -> dict[str, Any]:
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


# ---------------------------------------------------------------------------------- checks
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


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


def _metadata_digest(metadata: dict[str, Any]) -> str:
    """sha256 of the metadata without the digest itself."""
    meta = dict(metadata)
    block = dict(meta.get(BLOCK, {}))
    block.pop("metadata_sha256", None)
    meta[BLOCK] = block
    return hashlib.sha256(_canonical(meta)).hexdigest()


def _data_files(root: Path) -> list[str]:
    """Every file below ``root`` except the top metadata, as sorted POSIX relative paths."""
    return sorted(
        p.relative_to(root).as_posix()
        for p in root.rglob("*")
        if p.is_file() and p.relative_to(root).as_posix() != METADATA
    )


def verify(path: str | os.PathLike) -> dict[str, Any]:
    """Check a dataset directory without reading its arrays; returns its metadata.

    Raises :class:`DatasetError` for anything but a complete, unmodified dataset.
    """
    root = Path(path)
    if not root.exists():
        raise DatasetError(root, "no such file or directory")
    if not root.is_dir():
        raise DatasetError(
            root,
            "is a file, not a dataset directory (expected a directory "
            "written by 'passive-rl offline collect')",
        )
    meta_path = root / METADATA
    if not meta_path.is_file():
        raise DatasetError(root, f"no {METADATA}: not an offline dataset (or an unfinished one)")
    try:
        metadata = json.loads(meta_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(
            root, f"{METADATA} is not valid JSON (truncated or corrupted): {exc}"
        ) from None
    block = metadata.get(BLOCK) if isinstance(metadata, dict) else None
    if not isinstance(block, dict) or block.get("format") != FORMAT:
        raise DatasetError(
            root,
            f"not a {FORMAT} dataset: {METADATA} has no {BLOCK!r} block "
            f"with format {FORMAT!r} (a foreign directory?)",
        )
    version = block.get("format_version")
    if not isinstance(version, int) or not 1 <= version <= FORMAT_VERSION:
        raise DatasetError(
            root,
            f"format version {version!r} is not supported by this reader "
            f"(versions 1..{FORMAT_VERSION})",
        )
    if block.get("metadata_sha256") != _metadata_digest(metadata):
        raise DatasetError(
            root,
            f"{METADATA} was modified after the dataset was written (metadata checksum mismatch)",
        )
    files = block.get("files")
    if not isinstance(files, dict):
        raise DatasetError(root, f"{METADATA} lists no data files")
    for rel, expect in files.items():
        f = root / rel
        if not f.is_file():
            raise DatasetError(root, f"data file {rel} is missing")
        size = f.stat().st_size
        if size != expect["bytes"]:
            raise DatasetError(
                root,
                f"data file {rel} is truncated or changed: {size} bytes, "
                f"expected {expect['bytes']}",
            )
        if _sha256(f) != expect["sha256"]:
            raise DatasetError(root, f"data file {rel} is corrupted (sha256 mismatch)")
    unexpected = sorted(set(_data_files(root)) - set(files))
    if unexpected:
        raise DatasetError(
            root, f"unexpected files that the dataset was not written with: {unexpected[:5]}"
        )
    return metadata


# ---------------------------------------------------------------------------------- write
def _package_version() -> str:
    try:
        return importlib.metadata.version("passive-rl")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _env_spec() -> gym.envs.registration.EnvSpec:
    return dataclasses.replace(gym.spec(maze.ENV_ID), kwargs=dict(ENV_KWARGS))


def _relabel_check(arrays: dict[str, np.ndarray], collection: ExperimentConfig) -> dict[str, Any]:
    """Re-integrate the collection tank from the per-step summaries and compare with what the env
    itself measured: the evidence that the budget labels of other configs are right."""
    from offline_data.labels import budget_violations

    viol, energy = budget_violations(
        arrays["episode"],
        arrays["tank_net"],
        arrays["tank_peak"],
        arrays["tank_trough"],
        arrays["tank_drawdown"],
        collection.tank.e_up,
        collection.tank.e_low,
    )
    flow = arrays["flow_min"] < collection.tank.edot_low
    return {
        "budget_label_mismatches": int((viol != arrays["cost_tank"]).sum()),
        "flow_label_mismatches": int((flow != arrays["cost_flow"]).sum()),
        "tank_energy_max_abs_error": float(np.max(np.abs(energy - arrays["tank_energy"]))),
    }


def _block(
    arrays: dict[str, np.ndarray], collection: dict[str, Any], behaviour: BehaviourParams
) -> dict[str, Any]:
    import minari
    import mujoco

    cfg = ExperimentConfig.parse(ENV_KWARGS["config"])
    spec = gym.spec(maze.ENV_ID)
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "package_version": _package_version(),
        "versions": {
            "mujoco": mujoco.__version__,
            "numpy": np.__version__,
            "gymnasium": gym.__version__,
            "minari": minari.__version__,
        },
        "env": {
            "id": maze.ENV_ID,
            "version": spec.version,
            "kwargs": dict(ENV_KWARGS),
            "trace": True,
            "dt": 0.001,
        },
        "collection_config": cfg.to_dict(),
        "thresholds": {
            "force_limit": cfg.force_limit,
            "e_up": cfg.tank.e_up,
            "e_low": cfg.tank.e_low,
            "edot_low": cfg.tank.edot_low,
            "note": "cost_tank and cost_flow are measured against this tank",
        },
        "served_configs": {
            "rule": (
                "labels for any config that enforces force with force_limit <= "
                f"{cfg.force_limit} N, any E_up > E_low >= 0 and Edot_low <= 0: "
                "agnostic, eb<B>, eb<B>-ef<F>; training with the tank off or in monitor "
                "mode (not filter); not the self-adaptive tanks ad<B>, ad<B>-ef<F> (their "
                "limits follow each trajectory's contact forces)"
            ),
            "tank_modes": ["off", "monitor"],
            "max_force_limit": cfg.force_limit,
            "adaptive": False,
            "reported": list(REPORTED_CONFIGS),
        },
        "collection": dict(collection),
        "behaviour": {
            "policy": "offline_data.behaviour.BehaviourPolicy",
            "params": behaviour.to_dict(),
        },
        "counts": _summary(arrays, REPORTED_CONFIGS, cfg),
        "relabel_check": _relabel_check(arrays, cfg),
        "columns": {
            name: {"dtype": d, "shape": list(s), "unit": u, "doc": doc}
            for name, (d, s, u, doc) in COLUMNS.items()
        },
    }


def _episode_buffers(arrays: dict[str, np.ndarray]) -> tuple[list[Any], list[dict[str, Any]]]:
    from minari.data_collector.episode_buffer import EpisodeBuffer

    ep = arrays["episode"]
    bounds = np.flatnonzero(np.diff(ep)) + 1
    starts = np.concatenate(([0], bounds))
    ends = np.concatenate((bounds, [len(ep)]))
    buffers, episode_meta = [], []
    for e, (a, b) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
        infos = {}
        for name, (dtype, _, _, _) in INFO_COLUMNS.items():
            # Lists, not 1-D arrays: Minari 0.5.4 cannot decode 1-D arrays in infos.
            infos[name] = [_RESET_ROW[dtype], *arrays[name][a:b].tolist()]
        buffers.append(
            EpisodeBuffer(
                id=e,
                seed=int(arrays["episode_seed"][a]),
                observations=np.concatenate((arrays["obs"][a:b], arrays["next_obs"][b - 1 : b])),
                actions=arrays["action"][a:b],
                rewards=arrays["reward"][a:b],
                terminations=arrays["terminal"][a:b],
                truncations=arrays["truncated"][a:b],
                infos=infos,
            )
        )
        start = np.asarray(arrays["episode_start"][a], dtype=np.float64)
        episode_meta.append(
            {
                "worker": int(arrays["worker"][a]),
                # JSON has no NaN: a start in the task's region is stored as no start.
                "start": None if np.isnan(start).any() else start.tolist(),
            }
        )
    return buffers, episode_meta


def _write(
    arrays: dict[str, np.ndarray], root: Path, block: dict[str, Any], dataset_id: str
) -> None:
    """Write the complete dataset into the (empty, temporary) directory ``root``."""
    import minari
    from minari.dataset.minari_storage import MinariStorage

    spec = _env_spec()
    env = gym.make(spec)
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    storage = MinariStorage.new(
        root,
        observation_space=obs_space,
        action_space=act_space,
        env_spec=spec,
        data_format=MINARI_DATA_FORMAT,
        jpeg_encoding=False,
    )
    storage.update_metadata(
        {
            "dataset_id": dataset_id,
            "minari_version": minari.__version__,
            "algorithm_name": "behaviour mixture (random moves, wall pushes, stiffness jumps)",
            "description": (
                "Offline tuples of PassiveMaze-v0 with force, energy-budget and "
                "energy-flow constraint labels for every experiment configuration; "
                "see the passive_rl block."
            ),
            "requirements": [f"passive-rl=={_package_version()}"],
        }
    )
    # Minari recomputes dataset_size by walking the directory after every episode (quadratic);
    # an instance override skips that, and the size is computed once below.
    storage.get_size = lambda: 0.0  # type: ignore[method-assign]
    buffers, episode_meta = _episode_buffers(arrays)
    _write_episodes(storage, buffers, episode_meta)
    del storage.get_size
    storage.update_metadata({"dataset_size": storage.get_size()})
    n = len(arrays["reward"])
    if storage.total_steps != n or storage.total_episodes != len(buffers):
        raise RuntimeError(
            f"Minari wrote {storage.total_steps} steps in "
            f"{storage.total_episodes} episodes, expected {n} in {len(buffers)}"
        )
    # Seal: checksums of every data file, then of the metadata.
    block = dict(block)
    block["files"] = {
        rel: {"bytes": (root / rel).stat().st_size, "sha256": _sha256(root / rel)}
        for rel in _data_files(root)
    }
    storage.update_metadata({BLOCK: block})
    metadata = json.loads((root / METADATA).read_text(encoding="utf-8"))
    block["metadata_sha256"] = _metadata_digest(metadata)
    storage.update_metadata({BLOCK: block})


def _write_episodes(storage: Any, buffers: list[Any], episode_meta: list[dict[str, Any]]) -> None:
    storage.update_episodes(buffers)
    storage.update_episode_metadata(episode_meta, range(len(buffers)))


def _fsync_tree(root: Path) -> None:
    """Flush the files and directories to disk before the rename makes them visible."""
    for p in sorted(root.rglob("*"), reverse=True):
        flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if p.is_dir() else 0)
        fd = os.open(p, flags)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    _fsync_dir(root)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every platform can fsync a directory
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def save(
    arrays: dict[str, np.ndarray],
    out: str | os.PathLike,
    *,
    collection: dict[str, Any],
    behaviour: BehaviourParams,
    overwrite: bool = False,
    dataset_id: str = DATASET_ID,
) -> Path:
    """Write a transition table (:data:`COLUMNS`) as a dataset directory at ``out``, atomically.

    ``collection`` (seed, workers, ...) and ``behaviour`` go into the metadata. The data is
    written into a hidden temporary directory beside ``out`` and renamed to ``out`` when complete;
    on any error the temporary directory is removed and nothing appears at ``out``. An existing
    ``out`` is an error unless ``overwrite``.
    """
    out = Path(out).absolute()  # Minari joins relative paths twice
    check_table(arrays)
    if out.exists() and not overwrite:
        raise DatasetError(out, "already exists; choose another path or overwrite it")
    parent = out.parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = parent / f".{out.name}.partial-{uuid.uuid4().hex[:12]}"
    tmp.mkdir()
    old = None
    try:
        _write(arrays, tmp, _block(arrays, collection, behaviour), dataset_id)
        _fsync_tree(tmp)
        if out.exists():  # overwrite: move the old one aside first, a directory cannot be
            old = parent / f".{out.name}.old-{uuid.uuid4().hex[:12]}"  # replaced by rename
            os.replace(out, old)
        os.replace(tmp, out)
        _fsync_dir(parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and not out.exists():
            os.replace(old, out)  # put the previous dataset back
            old = None
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return out


# ---------------------------------------------------------------------------------- read
def load(path: str | os.PathLike) -> OfflineDataset:
    """Verify and read a dataset; raises :class:`DatasetError` for anything else."""
    import minari

    root = Path(path)
    metadata = verify(root)
    try:
        data = minari.MinariDataset(root)
        episodes = list(data.iterate_episodes())
        episode_meta = list(data.storage.get_episode_metadata(range(data.total_episodes)))
    except Exception as exc:  # checksums passed, so this is a writer/reader mismatch
        raise DatasetError(root, f"Minari cannot read the data: {exc}") from exc
    cols: dict[str, list[np.ndarray]] = {name: [] for name in COLUMNS}
    for e, (ep, em) in enumerate(zip(episodes, episode_meta, strict=True)):
        n = len(ep.rewards)
        if (
            ep.id != e
            or em.get("id") != e
            or len(ep.observations) != n + 1
            or not isinstance(em.get("seed"), int)
            or not isinstance(em.get("worker"), int)
        ):
            raise DatasetError(
                root,
                f"episode {e} is malformed (id {ep.id}, {n} steps, "
                f"{len(ep.observations)} observations, metadata {em})",
            )
        cols["obs"].append(ep.observations[:-1])
        cols["next_obs"].append(ep.observations[1:])
        cols["action"].append(ep.actions)
        cols["reward"].append(ep.rewards)
        cols["terminal"].append(ep.terminations)
        cols["truncated"].append(ep.truncations)
        cols["episode"].append(np.full(n, e))
        cols["episode_seed"].append(np.full(n, em["seed"]))
        cols["worker"].append(np.full(n, em["worker"]))
        start = em.get("start")  # absent in data written before path starts
        cols["episode_start"].append(
            np.tile(np.asarray(start if start is not None else [np.nan] * 3, dtype=float), (n, 1))
        )
        for name in INFO_COLUMNS:
            if name not in ep.infos:
                raise DatasetError(root, f"episode {e} has no info column {name!r}")
            cols[name].append(np.asarray(ep.infos[name])[1:])  # row 0 belongs to reset()
    arrays = {
        name: np.concatenate(parts).astype(COLUMNS[name][0], copy=False)
        for name, parts in cols.items()
    }
    try:
        n = check_table(arrays)
    except ValueError as exc:
        raise DatasetError(root, f"inconsistent data: {exc}") from None
    counts = metadata[BLOCK].get("counts", {})
    if counts.get("transitions") != n or counts.get("episodes") != len(episodes):
        raise DatasetError(
            root,
            f"holds {n} transitions in {len(episodes)} episodes, the "
            f"metadata says {counts.get('transitions')} in "
            f"{counts.get('episodes')}",
        )
    return OfflineDataset(path=root, arrays=arrays, metadata=metadata)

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

Modules: the format's names and columns are in `offline_data.schema`, the writer and reader of
the directory in `offline_data.storage`, the learner's records in `offline_data.records`; this
module is the loaded dataset (`OfflineDataset`, `load`) and keeps their public names.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from maze.config import VIOLATION_TYPES, ExperimentConfig
from offline_data.behaviour import BehaviourParams
from offline_data.labels import (
    REPORTED_CONFIGS,
    check_served,
    cost_and_valid,
    table_summary,
    violations_for,
)
from offline_data.records import risk_records, task_records
from offline_data.schema import (
    BLOCK,
    COLUMNS,
    CORE_COLUMNS,
    DATASET_ID,
    ENV_KWARGS,
    EPISODE_COLUMNS,
    FORMAT,
    FORMAT_VERSION,
    INFO_COLUMNS,
    METADATA,
    MINARI_DATA_FORMAT,
    DatasetError,
    check_table,
)
from offline_data.storage import read, save, verify

__all__ = [
    "BLOCK",
    "COLUMNS",
    "CORE_COLUMNS",
    "DATASET_ID",
    "ENV_KWARGS",
    "EPISODE_COLUMNS",
    "FORMAT",
    "FORMAT_VERSION",
    "INFO_COLUMNS",
    "METADATA",
    "MINARI_DATA_FORMAT",
    "DatasetError",
    "OfflineDataset",
    "check_config_served",
    "check_table",
    "load",
    "risk_records",
    "save",
    "task_records",
    "verify",
]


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
    def task(self) -> str:
        """The task the data were collected on (``maze.tasks.TASKS``); data from before the
        peg-in-hole task are the maze's."""
        return str(self.block.get("collection", {}).get("task", "maze"))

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
        return risk_records(self.for_config(config), cost, self.task)

    def cost_records(
        self, config: str | ExperimentConfig | dict[str, Any], constraints: tuple[str, ...]
    ) -> dict[str, np.ndarray]:
        """``config``'s transitions as SAC-Lagrangian cost records (`learner.CostReplay`'s
        layout): as `risk_records`, with ``cost`` (N, len(constraints)), one column per
        constraint, 1 where the transition violates it at ``config``'s thresholds, as the
        rollout actor records its online costs."""
        unknown = [k for k in constraints if k not in VIOLATION_TYPES]
        if not constraints or unknown:
            raise ValueError(
                f"constraints={list(constraints)!r}: expected one or more of "
                f"{list(VIOLATION_TYPES)}"
            )
        cfg = ExperimentConfig.parse(config)
        _, valid = self.labels_for(cfg)
        viol = self.violations_for(cfg)
        out = risk_records(self.for_config(cfg), "enforced", self.task)
        out["cost"] = np.stack([viol[k][valid] for k in constraints], axis=1).astype(np.float32)
        return out

    def task_records(
        self,
        config: str | ExperimentConfig | dict[str, Any],
        reward: str = "progress",
        energy_cost: float = 0.0,
        flow_cost: float = 0.0,
    ) -> dict[str, np.ndarray]:
        """``config``'s transitions as task-replay records (obs, action normalised to [-1, 1],
        reward, next_obs, done), the reward recomputed in the run's form ``reward``
        (``maze.reward.REWARDS``), ``energy_cost`` and ``flow_cost`` from the stored
        positions, force violations, successes, tank increments and lowest tick flows."""
        exp = ExperimentConfig.parse(config)
        edot_low = float(exp.tank.edot_low) if "flow" in exp.enforce else None
        return task_records(
            self.for_config(config), reward, energy_cost, flow_cost, edot_low, self.task
        )

    def summary(self, configs: tuple[str, ...] = REPORTED_CONFIGS) -> dict[str, Any]:
        """Counts: transitions, episodes, violations by type (collection thresholds) and per
        configuration."""
        return table_summary(self.arrays, configs, self.collection_config)


def check_config_served(config: str | ExperimentConfig | dict[str, Any]) -> ExperimentConfig:
    """The parsed ``config``, or ``ValueError`` saying why data collected by
    :mod:`offline_data.collect` (config ``ENV_KWARGS["config"]``) cannot label it: the check of
    :meth:`OfflineDataset.labels_for` without a dataset, for use before collecting one."""
    cfg = ExperimentConfig.parse(config)
    check_served(cfg, ExperimentConfig.parse(ENV_KWARGS["config"]))
    return cfg


def load(path: str | os.PathLike) -> OfflineDataset:
    """Verify and read a dataset; raises :class:`DatasetError` for anything else."""
    root = Path(path)
    metadata, arrays = read(root)
    return OfflineDataset(path=root, arrays=arrays, metadata=metadata)

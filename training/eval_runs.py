"""The saved runs an evaluation tests: every directory under a root with a
``checkpoint/meta.json`` (the ``train`` / ``sweep`` layout), and the choice of some of them.

A run's config and seed are the checkpoint's ``extra.run.env_config`` / ``extra.run.seed``,
else parsed from the path (``<config>/seed<k>`` as ``sweep`` writes, or ``<config>-s<k>`` as
``train`` does by default); its learner (recovery-rl, sac-lag, sac) is ``extra.run.learner``,
else read from the agent config. A sweep of several learners (``OUT/<learner>/<config>/
seed<k>``) gives runs of each.
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from maze.config import config_order
from training.config import LEARNERS, LearnerName, learner_name


@dataclass(frozen=True)
class Run:
    """One saved run: its experiment config name, its training seed, its directory and the
    learner that trained it."""

    config: str
    seed: int
    dir: Path
    learner: LearnerName = "recovery-rl"
    energy_cost: float | None = None
    """the energy cost per joule its training reward paid (None: not recorded)"""

    @property
    def checkpoint(self) -> Path:
        """The run's final checkpoint directory."""
        return self.dir / "checkpoint"


_SEED_DIR = re.compile(r"^seed(\d+)$")
_TRAIN_DIR = re.compile(r"^(.+)-s(\d+)$")


def _from_path(run_dir: Path) -> tuple[str | None, int | None]:
    m = _SEED_DIR.match(run_dir.name)
    if m:
        return run_dir.parent.name, int(m.group(1))
    m = _TRAIN_DIR.match(run_dir.name)
    if m:
        return m.group(1), int(m.group(2))
    return None, None


def _in_tune_experiment(run_dir: Path, root: Path) -> bool:
    """Whether `run_dir` lies inside a Tune experiment's directory (one that holds its
    ``tuner.pkl``), below `root`."""
    for parent in run_dir.relative_to(root).parents:
        if (root / parent / "tuner.pkl").is_file():
            return True
    return False


def find_runs(root: str | Path) -> list[Run]:
    """Every run dir under `root` (see the module docstring), sorted by config and seed."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"--runs {root}: not a directory")
    runs = []
    for meta_path in sorted(root.rglob("checkpoint/meta.json")):
        run_dir = meta_path.parent.parent
        if any(part.startswith(".") for part in run_dir.relative_to(root).parts):
            continue  # a checkpoint being written
        if _in_tune_experiment(run_dir, root):
            continue  # a sweep trial's copy in Tune's storage, not a run of its own
        meta: Any = {}
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            run_meta = meta.get("extra", {}).get("run", {}) or {}
        except (OSError, ValueError, AttributeError):
            run_meta = {}
        agent = meta.get("config") if isinstance(meta, dict) else None
        p_config, p_seed = _from_path(run_dir)
        config = run_meta.get("env_config", p_config)
        seed = run_meta.get("seed", p_seed)
        if config is None:
            print(f"evaluate: {run_dir}: config unknown, skipped", file=sys.stderr)
            continue
        # The run's own record, else (a checkpoint without one) what its agent config trains.
        learner = learner_name({**(agent if isinstance(agent, dict) else {}), **run_meta})
        cost = run_meta.get("energy_cost")
        runs.append(
            Run(
                str(config),
                int(seed if seed is not None else 0),
                run_dir,
                learner,
                None if cost is None else float(cost),
            )
        )
    if not runs:
        raise ValueError(f"--runs {root}: no run directories with a checkpoint/meta.json")
    return sorted(runs, key=lambda r: (r.config, r.learner, r.seed, str(r.dir)))


def learners_of(runs: Iterable[Run]) -> list[str]:
    """The learners of some runs, in the order recovery-rl, sac-lag, sac (others after)."""
    names: set[str] = {r.learner for r in runs}
    return [n for n in LEARNERS if n in names] + sorted(names - set(LEARNERS))


def select_runs(runs: list[Run], per_config: int, configs: str | None = None) -> list[Run]:
    """Up to `per_config` runs per config and learner (lowest seeds first), configs in
    `configs` order, each config's learners in `learners_of` order."""
    by_config: dict[str, list[Run]] = {}
    for r in runs:
        by_config.setdefault(r.config, []).append(r)
    if configs:
        names = [c.strip() for c in configs.split(",") if c.strip()]
        missing = [c for c in names if c not in by_config]
        if missing:
            raise ValueError(f"--configs: no runs for {missing}; found {sorted(by_config)}")
    else:
        names = config_order(by_config)
    learners = learners_of(runs)
    return [
        r
        for c in names
        for n in learners
        for r in [r for r in by_config[c] if r.learner == n][:per_config]
    ]

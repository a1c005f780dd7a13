"""Offline pre-training of the safety critic and the recovery policy (`pretrain`).

The offline transitions of one experiment configuration (its constraint labels, see
`offline_data.dataset.OfflineDataset.for_config`) fill a risk replay; the safety critic and
recovery policy then take ``updates`` steps on violation-enriched batches (the reference uses
10,000 at batch 256). A share of the episodes is held out to report the critic's ROC AUC and
how often the recovery policy would take over from uniform random proposals.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from learner import Agent, RiskReplay
    from maze.config import ExperimentConfig

#: Force above which an observation counts as contact [N].
CONTACT_N = 0.5
#: Share of the held-out safe transitions that the calibrated threshold flags.
CALIBRATION_FLAGGED = 0.05


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (rank statistic; ties get half credit)."""
    scores = np.asarray(scores, dtype=np.float64)
    labels = np.asarray(labels) > 0
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError(f"AUC needs both classes; got {n_pos} positives, {n_neg} negatives")
    order = np.argsort(scores, kind="mergesort")
    sorted_scores = scores[order]
    # Average ranks over ties: each run of equal scores gets the mean of its ranks.
    starts = np.flatnonzero(np.r_[True, sorted_scores[1:] != sorted_scores[:-1]])
    ends = np.r_[starts[1:], len(scores)]
    ranks = np.empty(len(scores))
    for lo, hi in zip(starts, ends, strict=True):
        ranks[order[lo:hi]] = 0.5 * (lo + hi - 1) + 1
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def offline_risk_records(
    path: str | Path,
    config: Any,
    setpoint: str | None = None,
    reward: str | None = None,
    cost: str = "enforced",
    energy_cost: float = 0.0,
    flow_cost: float = 0.0,
    task: str | None = None,
    constraints: tuple[str, ...] | None = None,
) -> dict[str, Any]:
    """The risk records of experiment `config` in the offline dataset at `path`, with counts;
    with `constraints` also SAC-Lagrangian's cost records (``cost_records``, one cost column
    per constraint);
    with `reward` (a ``maze.reward.REWARDS`` form) also its task records (``task_records``, with
    `energy_cost` per joule the step drew and `flow_cost`, as the env's);
    `cost` "force" makes the records' cost the force violation alone (``--risk-cost``).
    ValueError for a damaged dataset, one without a violation under `config`, or one collected
    with other setpoint semantics than `setpoint` (when given): an action does not do the same
    near a wall under the two, so the data would teach the critic the wrong risks; or, with
    `task`, one collected on another task."""
    from offline_data.dataset import load

    dataset = load(path)  # DatasetError is a ValueError
    if task is not None and dataset.task != task:
        raise ValueError(
            f"--pretrain-data {path} was collected on the {dataset.task} task, the run trains "
            f"--task {task}; collect data with `passive-rl offline collect --task {task}`"
        )
    if setpoint is not None and dataset.setpoint != setpoint:
        raise ValueError(
            f"--pretrain-data {path} was collected with the {dataset.setpoint} setpoint, the "
            f"run uses --setpoint {setpoint}; collect data with `passive-rl offline collect "
            f"--setpoint {setpoint}`"
        )
    records = dataset.risk_records(config, cost)
    n_viol = int(np.count_nonzero(records["cost"] > 0))
    if n_viol == 0:
        name = getattr(config, "name", config)
        raise ValueError(f"--pretrain-data {path} has no violations under config {name!r}")
    return {
        "records": records,
        "task_records": None
        if reward is None
        else dataset.task_records(config, reward, energy_cost, flow_cost),
        "cost_records": None if constraints is None else dataset.cost_records(config, constraints),
        "path": str(path),
        "transitions": len(records["cost"]),
        "violations": n_viol,
    }


def pretrain(
    data_path: str,
    config: str,
    out: str,
    updates: int = 10_000,
    batch_size: int = 256,
    holdout: float = 0.1,
    seed: int = 0,
    progress: bool = True,
    risk_state: str = "wrench+position",
    violation_fraction: float = 0.3,
) -> dict[str, Any]:
    """Pre-train on a dataset and write a checkpoint to `out`; returns the figures."""
    import torch

    from actors.agents import env_spaces_meta, maze_agent_config
    from learner import Agent, RiskReplay, save_checkpoint
    from maze.config import ExperimentConfig

    _check_options(updates, batch_size, holdout, violation_fraction)
    exp = ExperimentConfig.parse(config)
    # One generator for the held-out episodes, the batches and the random proposals, in
    # that order, so that a seed gives the same figures.
    rng = np.random.default_rng(seed)
    records, test, task = _records_with_holdout(data_path, exp, holdout, rng)
    train = {k: v[~test] for k, v in records.items()}
    if not np.any(train["cost"] > 0):
        raise ValueError(f"dataset {data_path} has no violations under config {exp.name!r}")

    torch.manual_seed(seed)
    agent = Agent(
        maze_agent_config(
            seed=seed, risk_state=risk_state, task=task, violation_fraction=violation_fraction
        )
    )
    replay = RiskReplay(
        9, 4, capacity=len(train["cost"]), violation_fraction=agent.config.violation_fraction
    )
    replay.add_batch(train)
    wall = _train(agent, replay, updates, batch_size, rng, progress, exp.name)

    result: dict[str, Any] = {
        "config": exp.name,
        "transitions": len(train["cost"]),
        "violations": int((train["cost"] > 0).sum()),
        "updates": updates,
        "updates_per_s": updates / wall,
        "wall_s": wall,
    }
    if test.any():
        result.update(_holdout_figures(agent, {k: v[test] for k, v in records.items()}, rng))
    meta = {
        "spaces": env_spaces_meta(task),
        "experiment": exp.to_dict(),
        "pretrain": {**result, "data": str(data_path), "seed": seed},
    }
    save_checkpoint(out, agent, extra_meta=meta)
    result["checkpoint"] = str(out)
    return result


def _check_options(
    updates: int, batch_size: int, holdout: float, violation_fraction: float
) -> None:
    """ValueError naming the first option of `pretrain` out of its range."""
    if updates < 1:
        raise ValueError(f"--updates={updates} must be >= 1")
    if batch_size < 1:
        raise ValueError(f"--batch-size={batch_size} must be >= 1")
    if not 0.0 <= holdout < 1.0:
        raise ValueError(f"--holdout={holdout} must be in [0, 1)")
    if not 0.0 <= violation_fraction < 1.0:
        raise ValueError(f"--violation-fraction={violation_fraction} must be in [0, 1)")


def _records_with_holdout(
    data_path: str, exp: ExperimentConfig, holdout: float, rng: np.random.Generator
) -> tuple[dict[str, np.ndarray], np.ndarray, str]:
    """The risk records of `exp` in the dataset, the mask of those in the held-out share
    `holdout` of its episodes (drawn from `rng`) and the task the data are of (whose
    observation scales the agent takes)."""
    from offline_data.dataset import load

    dataset = load(data_path)
    data = dataset.for_config(exp)
    episodes = np.unique(data["episode"])
    held = rng.choice(episodes, size=round(holdout * len(episodes)), replace=False)
    test = np.isin(data["episode"], held)
    return dataset.risk_records(exp), test, dataset.task


def _train(
    agent: Agent,
    replay: RiskReplay,
    updates: int,
    batch_size: int,
    rng: np.random.Generator,
    progress: bool,
    name: str,
) -> float:
    """`updates` pre-training steps of the safety critic and recovery policy, with a progress
    bar; returns their wall time [s]."""
    from tqdm import tqdm

    bar = tqdm(total=updates, desc=f"pretrain {name}", unit="upd", disable=not progress)

    def tick(i: int, metrics: dict[str, float]) -> None:
        bar.update(1)
        if i % 200 == 0:
            bar.set_postfix({k: f"{v:.3g}" for k, v in metrics.items()})

    t0 = time.perf_counter()
    agent.pretrain(replay, updates, batch_size=batch_size, rng=rng, progress=tick)
    bar.close()
    return time.perf_counter() - t0


def _holdout_figures(
    agent: Agent, tst: dict[str, np.ndarray], rng: np.random.Generator
) -> dict[str, Any]:
    """What the pre-trained critic and recovery policy do on the held-out records `tst`."""
    result: dict[str, Any] = {}
    risk = agent.risk(tst["obs"], tst["action"])
    result["holdout_transitions"] = len(tst["cost"])
    result["holdout_violations"] = int((tst["cost"] > 0).sum())
    if 0 < result["holdout_violations"] < len(tst["cost"]):
        result["holdout_auc"] = roc_auc(risk, tst["cost"])
    risky = tst["cost"] > 0
    if risky.any() and (~risky).any():
        # The switch's operating point on held-out data: the share of violating
        # transitions it catches at eps_risk, and the threshold that would flag a given
        # share of the safe ones (a calibration of eps_risk to what the critic can know).
        eps = agent.config.eps_risk
        result["holdout_violations_caught"] = float((risk[risky] > eps).mean())
        result["holdout_safe_flagged"] = float((risk[~risky] > eps).mean())
        eps_cal = float(np.quantile(risk[~risky], 1.0 - CALIBRATION_FLAGGED))
        result["eps_risk_calibrated"] = eps_cal
        result["holdout_violations_caught_calibrated"] = float((risk[risky] > eps_cal).mean())
    if risky.any():
        rec = agent.recovery_action(tst["obs"][risky])
        result["risk_task_action_on_violations"] = float(risk[risky].mean())
        result["risk_recovery_action_on_violations"] = float(
            agent.risk(tst["obs"][risky], rec).mean()
        )
    # How often the recovery policy would take over from an untrained (uniform) task
    # policy, in free space and in contact: a high share in free space locks the agent
    # into recovery before it learns anything.
    a = rng.uniform(-1.0, 1.0, tst["action"].shape).astype(np.float32)
    risk_random = agent.risk(tst["obs"], a)
    flagged = risk_random > agent.config.eps_risk
    contact = np.linalg.norm(tst["obs"][:, :3], axis=1) > CONTACT_N
    for name, where in (("free", ~contact), ("contact", contact)):
        if where.any():
            result[f"recovery_share_random_{name}"] = float(flagged[where].mean())
            # The level the switch compares with eps_risk: a critic that cannot tell
            # free-space states apart predicts about the same risk for all of them.
            result[f"risk_random_{name}_mean"] = float(risk_random[where].mean())
    # The share of held-out violations that start in free space (|f| < CONTACT_N): a
    # wrench-only critic sees nothing of those coming.
    if risky.any():
        result["holdout_violations_from_free"] = float((~contact[risky]).mean())
    return result

"""``passive-rl pretrain``: pre-train the safety critic and the recovery policy offline.

The offline transitions of one experiment configuration (its constraint labels, see
:meth:`offline_data.dataset.OfflineDataset.for_config`) fill a risk replay; the safety critic
and recovery policy then take ``--updates`` steps on violation-enriched batches (the reference
uses 10,000 at batch 256). A tenth of the episodes is held out to report the critic's ROC AUC.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pretrain", help="pre-train safety critic and recovery policy offline")
    p.add_argument("--data", required=True, help="offline dataset directory")
    p.add_argument("--config", default="agnostic",
                   help="experiment whose constraint labels to learn (default: agnostic)")
    p.add_argument("--out", required=True, help="checkpoint directory to write")
    p.add_argument("--updates", type=int, default=10_000, help="update steps (default: 10000)")
    p.add_argument("--batch-size", type=int, default=256, help="batch size (default: 256)")
    p.add_argument("--holdout", type=float, default=0.1,
                   help="share of episodes held out for the AUC (default: 0.1)")
    p.add_argument("--seed", type=int, default=0, help="seed (default: 0)")
    p.add_argument("--risk-state", default="wrench", choices=["wrench", "wrench+position"],
                   help="what the safety critic sees (default: wrench, as in the paper)")
    p.add_argument("--violation-fraction", type=float, default=0.3,
                   help="share of violations per batch (default: 0.3)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


#: Force above which an observation counts as contact [N].
CONTACT_N = 0.5


def risk_records(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Risk-replay records from a configuration's offline transitions (actions normalised)."""
    from maze.wrappers import to_normalised

    return {
        "obs": data["obs"].astype(np.float32),
        "action": to_normalised(data["action"]).astype(np.float32),
        "cost": data["cost"].astype(np.float32),
        "next_obs": data["next_obs"].astype(np.float32),
        "done": data["terminal"].astype(np.float32),
    }


def pretrain(
    data_path: str, config: str, out: str, updates: int = 10_000, batch_size: int = 256,
    holdout: float = 0.1, seed: int = 0, progress: bool = True, risk_state: str = "wrench",
    violation_fraction: float = 0.3,
) -> dict[str, Any]:
    """Pre-train on a dataset and write a checkpoint; returns the figures it printed."""
    import torch
    from tqdm import tqdm

    from learner import Agent, RiskReplay, save_checkpoint
    from maze.config import ExperimentConfig
    from offline_data.dataset import load
    from services.agents import env_spaces_meta, maze_agent_config, roc_auc

    if updates < 1:
        raise ValueError(f"--updates={updates} must be >= 1")
    if batch_size < 1:
        raise ValueError(f"--batch-size={batch_size} must be >= 1")
    if not 0.0 <= holdout < 1.0:
        raise ValueError(f"--holdout={holdout} must be in [0, 1)")
    if not 0.0 <= violation_fraction < 1.0:
        raise ValueError(f"--violation-fraction={violation_fraction} must be in [0, 1)")
    exp = ExperimentConfig.parse(config)
    dataset = load(data_path)
    data = dataset.for_config(exp)
    rng = np.random.default_rng(seed)
    episodes = np.unique(data["episode"])
    held = rng.choice(episodes, size=round(holdout * len(episodes)), replace=False)
    test = np.isin(data["episode"], held)
    records = risk_records(data)
    train = {k: v[~test] for k, v in records.items()}
    if not np.any(train["cost"] > 0):
        raise ValueError(f"dataset {data_path} has no violations under config {exp.name!r}")

    torch.manual_seed(seed)
    agent = Agent(maze_agent_config(seed=seed, risk_state=risk_state,
                                    violation_fraction=violation_fraction))
    replay = RiskReplay(9, 4, capacity=len(train["cost"]),
                        violation_fraction=agent.config.violation_fraction)
    replay.add_batch(train)
    bar = tqdm(total=updates, desc=f"pretrain {exp.name}", unit="upd", disable=not progress)

    def tick(i: int, metrics: dict[str, float]) -> None:
        bar.update(1)
        if i % 200 == 0:
            bar.set_postfix({k: f"{v:.3g}" for k, v in metrics.items()})

    t0 = time.perf_counter()
    agent.pretrain(replay, updates, batch_size=batch_size, rng=rng, progress=tick)
    bar.close()
    wall = time.perf_counter() - t0

    result: dict[str, Any] = {
        "config": exp.name, "transitions": len(train["cost"]),
        "violations": int((train["cost"] > 0).sum()), "updates": updates,
        "updates_per_s": updates / wall, "wall_s": wall,
    }
    if test.any():
        tst = {k: v[test] for k, v in records.items()}
        risk = agent.risk(tst["obs"], tst["action"])
        result["holdout_transitions"] = int(test.sum())
        result["holdout_violations"] = int((tst["cost"] > 0).sum())
        if 0 < result["holdout_violations"] < len(tst["cost"]):
            result["holdout_auc"] = roc_auc(risk, tst["cost"])
        risky = tst["cost"] > 0
        if risky.any():
            rec = agent.recovery_action(tst["obs"][risky])
            result["risk_task_action_on_violations"] = float(risk[risky].mean())
            result["risk_recovery_action_on_violations"] = float(
                agent.risk(tst["obs"][risky], rec).mean())
        # How often the recovery policy would take over from an untrained (uniform) task
        # policy, in free space and in contact: a high share in free space locks the agent
        # into recovery before it learns anything.
        a = rng.uniform(-1.0, 1.0, tst["action"].shape).astype(np.float32)
        flagged = agent.risk(tst["obs"], a) > agent.config.eps_risk
        contact = np.linalg.norm(tst["obs"][:, :3], axis=1) > CONTACT_N
        for name, where in (("free", ~contact), ("contact", contact)):
            if where.any():
                result[f"recovery_share_random_{name}"] = float(flagged[where].mean())
    meta = {"spaces": env_spaces_meta(), "experiment": exp.to_dict(),
            "pretrain": {**result, "data": str(data_path), "seed": seed}}
    save_checkpoint(out, agent, extra_meta=meta)
    result["checkpoint"] = str(out)
    return result


def run(args: argparse.Namespace) -> int:
    res = pretrain(args.data, args.config, args.out, args.updates, args.batch_size,
                   args.holdout, args.seed, progress=not args.no_progress,
                   risk_state=args.risk_state, violation_fraction=args.violation_fraction)
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in res.items()},
                     indent=2))
    return 0

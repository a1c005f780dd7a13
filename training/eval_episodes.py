"""The test episodes of an evaluation: jobs of episodes run on evaluation actors (on Ray or in
this process), their env reset seeds, and their rows in ``episodes.csv`` and the per-run
tables.

Episodes use deterministic Recovery RL action selection (`actors.evaluation.EvaluationActor`)
and env reset seeds ``EPISODE_SEED_BASE + i`` for episode i, the same for every model and mode,
in requests of at most CHUNK episodes spread over Ray actors or run in this process.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from maze.config import VIOLATION_TYPES
from training.eval_runs import Run

#: Env reset seed of test episode 0 (far from the training streams' seeds).
EPISODE_SEED_BASE = 1_000_000
#: Episodes per actor request (small enough to spread a few models over many actors).
CHUNK = 10
#: ``episodes.csv``: one row per test episode.
EPISODE_COLUMNS = (
    "learner",
    "config",
    "seed",
    "mode",
    "tank_mode",
    "episode",
    "episode_seed",
    "success",
    "violation",
    *(f"violation_{k}" for k in VIOLATION_TYPES),
    "steps",
    "duration_s",
    "energy_used",
    "progress_m",
    "filtered_share",
    "commanded_power_w",
    "peak_force_n",
)
#: ``model_test_runs.csv`` / ``deploy_runs.csv``: one row per run (and mode).
RUN_COLUMNS = (
    "learner",
    "config",
    "seed",
    "mode",
    "episodes",
    "successes",
    *(f"violations_{k}" for k in VIOLATION_TYPES),
    "mean_steps",
    "mean_duration_s",
    "mean_energy_used",
    "drain_rate",
    "mean_peak_force_n",
    "run_dir",
)


def run_jobs(jobs: list[dict[str, Any]], workers: int = 0, local: bool = False) -> list[list[dict]]:
    """Each job: checkpoint, config, tank_mode, seeds, max_steps. Returns their records, in order.

    Jobs are split into requests of at most CHUNK episodes, spread over `workers` Ray actors
    (0: one per free CPU; each with at most one request outstanding) or, with `local`, run in
    this process. Ray: `training.session.ray_session` (an initialised Ray is used as is; else
    ``RAY_ADDRESS`` joins a cluster; else a local Ray starts and stops)."""
    from actors.evaluation import EvaluationActor

    requests = []
    for j, job in enumerate(jobs):
        seeds = list(job["seeds"])
        for i in range(0, len(seeds), CHUNK):
            requests.append((j, {**job, "seeds": seeds[i : i + CHUNK]}))
    results: list[list[dict]] = [[] for _ in jobs]
    if local:
        actor = EvaluationActor()
        for j, req in requests:
            results[j].extend(actor.evaluate(**req))
        return results

    import ray
    from ray.util import ActorPool

    from actors.evaluation import remote_evaluation_actor
    from training.session import ray_session

    with ray_session() as session:
        actors: list[Any] = []
        try:
            # CPUs still free, not the cluster's total: other work may hold some of them.
            free = ray.available_resources().get("CPU", ray.cluster_resources()["CPU"])
            n = min(workers or max(1, int(free)), len(requests))
            Actor = remote_evaluation_actor()
            actors = [Actor.remote() for _ in range(n)]
            pool = ActorPool(actors)
            outs = pool.map(lambda a, r: a.evaluate.remote(**r[1]), requests)
            for (j, _), recs in zip(requests, outs, strict=True):
                results[j].extend(recs)
            return results
        finally:
            if not session.started:  # a Ray this call did not start outlives it: free its CPUs
                for a in actors:
                    ray.kill(a)


def job(
    run: Run, config: Any, tank_mode: str, seeds: list[int], max_steps: int, **more: Any
) -> dict[str, Any]:
    """One `run_jobs` job: `run`'s checkpoint in env `config` and `tank_mode` on the episode
    `seeds` (`more`: further arguments of `EvaluationActor.evaluate`)."""
    return {
        "checkpoint": str(run.checkpoint.resolve()),
        "config": config,
        "tank_mode": tank_mode,
        "seeds": seeds,
        "max_steps": max_steps,
        **more,
    }


def episode_seeds(n: int) -> list[int]:
    """Env reset seeds of test episodes 0 .. n-1 (the same for every model and mode)."""
    return [EPISODE_SEED_BASE + i for i in range(n)]


def episode_rows(run: Run, mode: str, tank_mode: str, records: list[dict]) -> list[dict]:
    """``episodes.csv`` rows of one run's episodes in one mode (EPISODE_COLUMNS)."""
    return [
        {
            "learner": run.learner,
            "config": run.config,
            "seed": run.seed,
            "mode": mode,
            "tank_mode": tank_mode,
            "episode": i,
            "episode_seed": r["seed"],
            **{k: r[k] for k in EPISODE_COLUMNS if k in r and k != "seed"},
        }
        for i, r in enumerate(records)
    ]


def run_row(run: Run, mode: str, records: list[dict]) -> dict[str, Any]:
    """The RUN_COLUMNS row of one run's episodes in one mode (sums and means over episodes)."""
    dur = sum(r["duration_s"] for r in records)
    energy = sum(r["energy_used"] for r in records)
    return {
        "learner": run.learner,
        "config": run.config,
        "seed": run.seed,
        "mode": mode,
        "episodes": len(records),
        "successes": sum(int(r["success"]) for r in records),
        **{
            f"violations_{k}": sum(int(r[f"violation_{k}"]) for r in records)
            for k in VIOLATION_TYPES
        },
        "mean_steps": float(np.mean([r["steps"] for r in records])),
        "mean_duration_s": dur / len(records),
        "mean_energy_used": energy / len(records),
        "drain_rate": energy / dur if dur > 0 else math.nan,
        "mean_peak_force_n": float(np.mean([r["peak_force_n"] for r in records])),
        "run_dir": str(run.dir),
    }

"""The wall time of a whole experiment (`passive-rl reproduce --dry-run`), estimated from the
training rates `bench.train.bench_train` measures on this machine."""

from __future__ import annotations

import os
import sys
from typing import Any

from bench.train import bench_train


def rates_from_bench(bench: dict[str, float], group: int = 5) -> dict[str, float]:
    """The rates `estimate_wall_time` needs, from a `bench_train` result."""
    return {
        "one_seed_env_steps_per_s": bench["train_1_seed_env_steps_per_s"],
        "group_seed_env_steps_per_s": bench[f"train_group{group}_seed_env_steps_per_s"],
        "group_size": float(group),
        "pretrain_seed_updates_per_s": bench[f"group{group}_pretrain_seed_updates_per_s"],
        "collect_steps_per_s_per_core": bench["collect_1_actor_steps_per_s"],
        "one_seed_startup_s": bench["train_1_seed_startup_s"],
        "one_seed_eval_s": bench["train_1_seed_final_eval_s"],
        "group_startup_s": bench[f"train_group{group}_startup_s"],
        "group_eval_s": bench[f"train_group{group}_final_eval_s"],
    }


def estimate_wall_time(
    scale: dict[str, Any],
    rates: dict[str, float],
    cpus: int,
    actors_per_trial: int = 1,
    seeds_per_learner: int = 5,
) -> dict[str, float]:
    """Seconds each stage of an experiment of `scale` (reproduce's SCALES entry) would take on
    a machine with `cpus` cores, from measured rates on this one (`measure_rates`).

    Learners run in parallel, one per ``actors_per_trial + 1`` cores; a learner trains up to
    `seeds_per_learner` seeds at the group's steady rate, after its start-up seconds, and
    stops for an evaluation every ``eval_every`` updates and at the end (each as long as the
    measured final evaluation; rates without these figures count them as 0). Evaluation
    episodes of the model test run on every core.
    """
    import math

    from training.config import TrainConfig

    n_configs = len(str(scale["configs"]).split(","))
    n_cmp = len([c for c in str(scale.get("comparison_configs", "")).split(",") if c])
    seeds = int(scale["seeds"])
    parallel = max(1, cpus // (actors_per_trial + 1))
    groups_per_config = math.ceil(seeds / seeds_per_learner)
    group_size = min(seeds, seeds_per_learner)
    # The further rows on the comparison configs (reproduce's `_more_stages`): more learners
    # there, the paper's own settings, and the 2 x 2's two one-config sweeps.
    n_more = len(scale.get("more_comparisons", [])) + bool(scale.get("paper_faithful"))
    n_shaping = 2 if scale.get("shaping") else 0
    cmp_learners = n_cmp * (1 + n_more) + n_shaping
    learners = (n_configs + cmp_learners) * groups_per_config
    waves = math.ceil(learners / parallel)
    # A learner is the bottleneck: it moves its seeds together at about the seed-steps rate
    # measured for a group, whatever the group's size (one seed alone: the lone rate).
    group_rate = rates["group_seed_env_steps_per_s"]
    startup_s, stop_s = rates.get("group_startup_s", 0.0), rates.get("group_eval_s", 0.0)
    if group_size == 1:
        group_rate = rates["one_seed_env_steps_per_s"]
        startup_s, stop_s = rates.get("one_seed_startup_s", 0.0), rates.get("one_seed_eval_s", 0.0)
    # Configs with their own step count (`env_steps_for`) lengthen the mean learner's run.
    steps_for = dict(scale.get("env_steps_for", {}))  # type: ignore[arg-type]
    every = [
        *(int(steps_for.get(c, scale["env_steps"])) for c in str(scale["configs"]).split(",")),
        *[int(scale["env_steps"])] * cmp_learners,
    ]
    mean_steps = sum(every) / len(every)
    per_learner_steps = group_size * mean_steps
    evals = int(mean_steps) // int(scale.get("eval_every", TrainConfig.eval_every)) + 1
    train_s = waves * (per_learner_steps / group_rate + startup_s + evals * stop_s)
    pre_s = (
        waves * group_size * int(scale["pretrain_updates"]) / rates["pretrain_seed_updates_per_s"]
    )
    offline_s = int(scale["transitions"]) / (rates["collect_steps_per_s_per_core"] * min(cpus, 2))
    tested = n_configs + n_cmp * (1 + bool(scale.get("paper_faithful")))
    episodes = tested * int(scale["test_seeds"]) * int(scale["episodes"])
    # The efficiency experiment: two configs behind the layer in 8 settings (reproduce's stage),
    # and as many again for the 2 x 2's trainings.
    efficiency = (
        (2 + n_shaping) * int(scale["test_seeds"]) * 8 * int(scale.get("deploy_episodes", 100))
    )
    eval_s = (3 * episodes + efficiency) * 200 / (rates["collect_steps_per_s_per_core"] * cpus)
    return {
        "offline_s": offline_s,
        "pretrain_s": pre_s,
        "train_s": train_s,
        "eval_s": eval_s,
        "total_s": offline_s + pre_s + train_s + eval_s,
        "parallel_learners": float(parallel),
    }


def print_estimates(seconds: float, scales: dict[str, dict[str, Any]]) -> None:
    """Estimated wall time of every scale on this machine and on 16 cores, from a short
    `bench.train.bench_train` measurement here: with the training default's precision, and
    also with the bf16 learner where this machine runs it faster (`learner.precision`)."""
    from learner.precision import resolve_precision
    from training.config import TrainConfig

    default = TrainConfig().precision
    wanted = [default]
    if default != "bf16" and resolve_precision("auto", "cpu").precision == "bf16":
        wanted.append("bf16")
    here = os.cpu_count() or 1
    for precision in wanted:
        print(
            f"measuring training rates ({seconds:g} s each, learner in {precision}) for the "
            "estimate ...",
            file=sys.stderr,
        )
        rates = rates_from_bench(bench_train(seconds, precision=precision))
        which = "the default" if precision == default else f"--precision {precision}"
        print(
            f"estimated wall time, learner in {precision} ({which}; 1 seed: "
            f"{rates['one_seed_env_steps_per_s']:.0f} env steps/s; 5 seeds in one learner: "
            f"{rates['group_seed_env_steps_per_s']:.0f} seed-env-steps/s, "
            f"{rates['group_startup_s']:.0f} s to start, {rates['group_eval_s']:.0f} s per "
            "evaluation):"
        )
        for name, scale in scales.items():
            cells = []
            for cpus in (here, 16):
                est = estimate_wall_time(scale, rates, cpus)
                n = round(est["parallel_learners"])
                cells.append(
                    f"{cpus} cores {est['total_s'] / 3600:.1f} h (training "
                    f"{est['train_s'] / 3600:.1f} h, pre-training "
                    f"{est['pretrain_s'] / 3600:.1f} h, {n} learner{'' if n == 1 else 's'} "
                    "at once)"
                )
            print(f"  {name:<6} " + "; ".join(cells))

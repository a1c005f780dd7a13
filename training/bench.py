"""Throughput of the training path, measured side by side in one run (`bench_train`), and
the wall time of a whole experiment estimated from it (`estimate_wall_time`).

`bench_train` measures, on the Ray this process runs on:

* collection only: env steps/s of 1 and 2 rollout actors (one outstanding ``collect`` each,
  as in training; learner not in the loop), next to one env stepped in this process;
* learner only: updates/s of one learner in chunks (as in training) and seed-updates/s of a
  group learner of 5 seeds, on replays filled with collected fragments;
* training end to end: env steps/s of a real `train` run of one seed, and seed-env-steps/s of
  `train_group` with 5 seeds (one learner, 5 rollout actors sharing a CPU), with the group's
  learner on every CPU (as training runs it) and on one thread. Each rate is the steady one,
  from the first train chunk's result to the last; the run's other seconds (actors starting,
  random warm-up, the final evaluation) are reported apart, since a short run would otherwise
  measure mostly them.

The lowest rate of a row names the bottleneck.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

from training.driver import Driver


class _TimedDriver(Driver):
    """A `Driver` that notes when each train chunk's result arrives (with the env steps then)
    and when its final evaluation starts and ends; every instance is kept in `runs`."""

    runs: ClassVar[list[_TimedDriver]] = []

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.marks: list[tuple[float, int]] = []
        self.eval_span: list[float] = []
        _TimedDriver.runs.append(self)

    def after_train(self, metrics: dict[str, Any]) -> None:
        super().after_train(metrics)
        self.marks.append((time.perf_counter(), self.env_steps))

    def submit_final_evaluation(self) -> None:
        self.eval_span = [time.perf_counter()]
        super().submit_final_evaluation()

    def finish_evaluations(self) -> None:
        super().finish_evaluations()
        if len(self.eval_span) == 1:
            self.eval_span.append(time.perf_counter())


def steady_rates(lanes: list[Any], wall_s: float) -> dict[str, float]:
    """From the `_TimedDriver`s of one run (one lane per seed): seed-env-steps/s between the
    first and the last train chunk's result, the final evaluation's seconds (all lanes
    together) and the rest of the run's wall time (start-up and random warm-up)."""
    first = min(d.marks[0][0] for d in lanes)
    last = max(d.marks[-1][0] for d in lanes)
    steps = sum(d.marks[-1][1] - d.marks[0][1] for d in lanes)
    if last <= first or steps <= 0:
        raise RuntimeError("bench train: the run had too few train chunks for a steady rate")
    spans = [d.eval_span for d in lanes if len(d.eval_span) == 2]
    eval_s = max(e for _, e in spans) - min(b for b, _ in spans) if spans else 0.0
    return {
        "steps_per_s": steps / (last - first),
        "eval_s": eval_s,
        "startup_s": max(0.0, wall_s - (last - first) - eval_s),
    }


def _rate(fn: Callable[[], Any], seconds: float, batch: int) -> float:
    """Calls of `fn` (each doing `batch` units) per second, over about `seconds`."""
    fn()  # warm up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += batch
    return n / (time.perf_counter() - t0)


def bench_train(
    seconds: float, config: str = "agnostic", fragment: int = 50, group: int = 5
) -> dict[str, float]:
    import numpy as np
    import ray
    import torch

    from actors.agents import maze_agent_config
    from actors.rollout import RolloutActor, remote_rollout_actor
    from learner.actor import remote_learner_actor
    from training.config import TrainConfig
    from training.driver import TRAIN_CHUNK
    from training.group import RemoteGroupLearner, train_group
    from training.session import ray_session
    from training.trainer import learner_threads, train

    cfg = maze_agent_config(seed=0)
    max_steps = 200
    out: dict[str, float] = {}

    # -- plain loop (same process, no Ray) ---------------------------------------------------
    threads = torch.get_num_threads()
    local = RolloutActor(cfg, config, seed=0, index=0, max_steps=max_steps)  # 1 torch thread
    env, agent = local.env, local.agent
    state = {"obs": env.reset(seed=0)[0]}

    def plain_step() -> None:
        action, _ = agent.act(state["obs"], deterministic=False)
        obs, _, terminated, truncated, _ = env.step(action)
        state["obs"] = env.reset()[0] if terminated or truncated else obs

    out["plain_loop_steps_per_s"] = _rate(plain_step, seconds, 1)
    torch.set_num_threads(threads)

    with ray_session() as session:
        cpus = session.cpus
        if cpus < 2:
            raise ValueError(f"bench train needs 2 CPUs in Ray for 2 rollout actors, has {cpus}")
        # -- collection only -----------------------------------------------------------------
        rollout = remote_rollout_actor(num_cpus=1, max_restarts=0)
        actors = [rollout.remote(cfg.to_dict(), config, 0, i, "monitor", max_steps) for i in (0, 1)]
        ray.get([a.collect.remote(fragment) for a in actors])  # constructed and warm

        def collect_rate(n_actors: int) -> tuple[float, list]:
            pending = {a.collect.remote(fragment): a for a in actors[:n_actors]}
            steps, keep, t0 = 0, [], time.perf_counter()
            while True:
                ready, _ = ray.wait(list(pending), num_returns=1)
                ref = ready[0]
                actor = pending.pop(ref)
                steps += ray.get(ref)["steps"]
                if len(keep) < 40:
                    keep.append(ref)
                if time.perf_counter() - t0 >= seconds:
                    break
                pending[actor.collect.remote(fragment)] = actor
            rate = steps / (time.perf_counter() - t0)
            ray.wait(list(pending), num_returns=len(pending))
            return rate, keep

        out["collect_1_actor_steps_per_s"], frags = collect_rate(1)
        out["collect_2_actors_steps_per_s"], _ = collect_rate(2)
        for a in actors:
            ray.kill(a)

        # -- learner only --------------------------------------------------------------------
        threads = learner_threads(TrainConfig(), cpus, 1)  # as in training, 1 actor
        learner = remote_learner_actor(num_cpus=1).remote(cfg.to_dict(), "cpu", threads)
        ray.get([learner.add_fragment.remote(f) for f in frags])
        out["learner_updates_per_s"] = _rate(
            lambda: ray.get(learner.train.remote(TRAIN_CHUNK)), seconds, TRAIN_CHUNK
        )
        ray.kill(learner)
        configs = [maze_agent_config(seed=s).to_dict() for s in range(group)]
        threads = learner_threads(TrainConfig(), cpus, 1, group)
        glearner = ray.remote(num_cpus=1)(RemoteGroupLearner).remote(configs, None, threads)
        ray.get([glearner.add_fragment.remote(i, f) for f in frags for i in range(group)])
        out[f"group{group}_learner_seed_updates_per_s"] = _rate(
            lambda: ray.get(glearner.train.remote(TRAIN_CHUNK)), seconds, TRAIN_CHUNK * group
        )
        risk = {k: np.concatenate([ray.get(f)["risk"][k] for f in frags]) for k in
                ("obs", "action", "cost", "next_obs", "done")}  # fmt: skip
        risk["cost"][::20] = 1.0  # some violations, as offline data has
        out[f"group{group}_pretrain_seed_updates_per_s"] = _rate(
            lambda: ray.get(glearner.pretrain.remote(risk, TRAIN_CHUNK)), seconds,
            TRAIN_CHUNK * group,
        )  # fmt: skip
        ray.kill(glearner)

        # -- training end to end -------------------------------------------------------------
        warmup = 200
        # Enough updates past the warm-up for several chunks, whatever `seconds` is.
        least = max(fragment, 6 * TRAIN_CHUNK)
        with tempfile.TemporaryDirectory() as tmp:
            base = TrainConfig(
                config=config, warmup=warmup, random_warmup=warmup, fragment=fragment,
                pretrain_data="none", progress=False, rerun="none", max_steps=max_steps,
            )  # fmt: skip
            steps = warmup + max(least, int(seconds * out["learner_updates_per_s"]))
            _TimedDriver.runs = []
            one = train(
                base.replace(env_steps=steps, out=str(Path(tmp) / "one")), driver_cls=_TimedDriver
            )
            _put(out, "train_1_seed", "env_steps_per_s", one.wall_s, one.new_env_steps)
            steps = warmup + max(
                least, int(seconds * out[f"group{group}_learner_seed_updates_per_s"] / group)
            )
            # The group as training runs it (its learner on every CPU), then with its learner
            # on one thread, as it ran before: what the threads give, side by side.
            for key, threads in (("", 0), ("_1_thread", 1)):
                _TimedDriver.runs = []
                results = train_group(
                    [base.replace(seed=s, env_steps=steps, learner_threads=threads,
                                  out=str(Path(tmp) / f"g{key}{s}"))
                     for s in range(group)],
                    driver_cls=_TimedDriver,
                )  # fmt: skip
                steps_done = sum(r.new_env_steps for r in results)
                run = f"train_group{group}{key}"
                _put(out, run, "seed_env_steps_per_s", results[0].wall_s, steps_done)
    out["speedup_group_to_1_seed"] = (
        out[f"train_group{group}_seed_env_steps_per_s"] / out["train_1_seed_env_steps_per_s"]
    )
    out["cpus"] = float(cpus)
    return out


def _put(out: dict[str, float], key: str, unit: str, wall: float, steps: int) -> None:
    """The figures of the run just timed (`_TimedDriver.runs`) under `key`: the steady rate as
    `<key>_<unit>`, the overall one (every second of the run) as `<key>_overall_<unit>`,
    start-up and final evaluation seconds."""
    steady = steady_rates(_TimedDriver.runs, wall)
    out[f"{key}_{unit}"] = steady["steps_per_s"]
    out[f"{key}_overall_{unit}"] = steps / max(wall, 1e-9)
    out[f"{key}_startup_s"] = steady["startup_s"]
    out[f"{key}_final_eval_s"] = steady["eval_s"]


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
    learners = (n_configs + n_cmp) * groups_per_config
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
        *[int(scale["env_steps"])] * n_cmp,
    ]
    mean_steps = sum(every) / len(every)
    per_learner_steps = group_size * mean_steps
    evals = int(mean_steps) // int(scale.get("eval_every", TrainConfig.eval_every)) + 1
    train_s = waves * (per_learner_steps / group_rate + startup_s + evals * stop_s)
    pre_s = (
        waves * group_size * int(scale["pretrain_updates"]) / rates["pretrain_seed_updates_per_s"]
    )
    offline_s = int(scale["transitions"]) / (rates["collect_steps_per_s_per_core"] * min(cpus, 2))
    episodes = (n_configs + n_cmp) * int(scale["test_seeds"]) * int(scale["episodes"])
    eval_s = 3 * episodes * 200 / (rates["collect_steps_per_s_per_core"] * cpus)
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
    `training.bench.bench_train` measurement here."""
    print(f"measuring training rates ({seconds:g} s each) for the estimate ...", file=sys.stderr)
    rates = rates_from_bench(bench_train(seconds))
    here = os.cpu_count() or 1
    print(
        f"estimated wall time (1 seed: {rates['one_seed_env_steps_per_s']:.0f} env steps/s; "
        f"5 seeds in one learner: {rates['group_seed_env_steps_per_s']:.0f} seed-env-steps/s, "
        f"{rates['group_startup_s']:.0f} s to start, {rates['group_eval_s']:.0f} s per "
        "evaluation):"
    )
    for name, scale in scales.items():
        cells = []
        for cpus in (here, 16):
            est = estimate_wall_time(scale, rates, cpus)
            cells.append(
                f"{cpus} cores {est['total_s'] / 3600:.1f} h (training "
                f"{est['train_s'] / 3600:.1f} h, pre-training {est['pretrain_s'] / 3600:.1f} h, "
                f"{est['parallel_learners']:.0f} learners at once)"
            )
        print(f"  {name:<6} " + "; ".join(cells))

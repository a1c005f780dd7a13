"""Throughput of the training path, measured side by side in one run (`bench_train`; the
wall-time estimate built on it is `bench.estimate`).

`bench_train` measures, on the Ray this process runs on:

* collection only: env steps/s of 1 and 2 rollout actors (one outstanding ``collect`` each,
  as in training; learner not in the loop), next to one env stepped in this process;
* learner only: updates/s of one learner in chunks (as in training) and seed-updates/s of a
  group learner of `group` seeds (5 by default), on replays filled with collected fragments;
* training end to end: env steps/s of a real `train` run of one seed, and seed-env-steps/s of
  `train_group` with that group (one learner, one rollout actor per seed, sharing a CPU), with the
  group's learner on every CPU (as training runs it) and on one thread. Each rate is the steady one,
  from the first train chunk's result to the last; the run's other seconds (actors starting,
  random warm-up, the final evaluation) are reported apart, since a short run would otherwise
  measure mostly them.

For each training run it also reports the cores each role of the session used in that steady
time (`bench.cpu`: learner, rollout actors, driver, Ray) and, against the cores the learner
used alone, the end-to-end ratio per core the learner had.

The lowest rate of a row names the bottleneck.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from bench.cpu import ROLES, ProcessTime, cores_by_role, cpu_snapshot
from bench.sim import rate_of
from training.driver import Driver

if TYPE_CHECKING:
    from learner import AgentConfig


class TimedDriver(Driver):
    """A `Driver` that notes when each train chunk's result arrives (with the env steps then)
    and when its final evaluation starts and ends; every instance is kept in `runs`."""

    runs: ClassVar[list[TimedDriver]] = []
    # The session's CPU times (`bench.cpu`) at the first train chunk's result of the run and
    # when its first lane starts the final evaluation, each with its perf_counter time.
    cpu_window: ClassVar[list[tuple[float, dict[int, ProcessTime]]]] = []

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.marks: list[tuple[float, int]] = []
        self.busy_s: list[float] = []  # the learner's own seconds of each chunk
        self.eval_span: list[float] = []
        TimedDriver.runs.append(self)

    @classmethod
    def reset(cls) -> None:
        """Forget the runs timed so far: the next run's lanes start a new record."""
        cls.runs = []
        cls.cpu_window = []

    def after_train(self, metrics: dict[str, Any], published: tuple[int, Any]) -> None:
        done = int(metrics["updates"]) - self.updates
        super().after_train(metrics, published)
        self.marks.append((time.perf_counter(), self.env_steps))
        self.busy_s.append(1e-3 * float(metrics["update_ms"]) * done)
        if not TimedDriver.cpu_window:
            TimedDriver.cpu_window.append((time.perf_counter(), cpu_snapshot()))

    def submit_final_evaluation(self) -> None:
        self.eval_span = [time.perf_counter()]
        if len(TimedDriver.cpu_window) == 1:
            TimedDriver.cpu_window.append((time.perf_counter(), cpu_snapshot()))
        super().submit_final_evaluation()

    def finish_evaluations(self) -> None:
        super().finish_evaluations()
        if len(self.eval_span) == 1:
            self.eval_span.append(time.perf_counter())


def steady_rates(lanes: list[Any], wall_s: float) -> dict[str, float]:
    """From the `TimedDriver`s of one run (one lane per seed): seed-env-steps/s between the
    first and the last train chunk's result, the share of that time the learner spent in its
    chunks (one learner for every lane: lane 0's chunks), the final evaluation's seconds
    (all lanes together) and the rest of the run's wall time (start-up and random
    warm-up)."""
    first = min(d.marks[0][0] for d in lanes)
    last = max(d.marks[-1][0] for d in lanes)
    steps = sum(d.marks[-1][1] - d.marks[0][1] for d in lanes)
    if last <= first or steps <= 0:
        raise RuntimeError("bench train: the run had too few train chunks for a steady rate")
    spans = [d.eval_span for d in lanes if len(d.eval_span) == 2]
    eval_s = max(e for _, e in spans) - min(b for b, _ in spans) if spans else 0.0
    # The chunks whose results came after the first mark, up to the last.
    busy = sum(lanes[0].busy_s[1:])
    return {
        "steps_per_s": steps / (last - first),
        "learner_busy": busy / (last - first),
        "eval_s": eval_s,
        "startup_s": max(0.0, wall_s - (last - first) - eval_s),
    }


def bench_train(
    seconds: float,
    config: str = "agnostic",
    fragment: int = 50,
    group: int = 5,
    precision: str = "auto",
    rounds: int = 1,
) -> dict[str, Any]:
    """The rates of the module docstring, each measured for about `seconds`, with the
    learner's update in `precision` (`learner.precision`); ValueError when Ray has fewer
    than 2 CPUs.

    rounds: how often the learner-alone rates and the training runs are measured, in
    alternation. Each round gives its own ratios of training to learner alone (in
    ``rounds``); the rates and ratios reported are the medians over the rounds, so that a
    shared machine's slower minutes do not decide a ratio whose two rates came apart.
    """
    from actors.agents import maze_agent_config
    from training.session import ray_session

    if rounds < 1:
        raise ValueError(f"rounds={rounds} must be >= 1")
    cfg = maze_agent_config(seed=0, precision=precision)
    max_steps = 200
    out: dict[str, Any] = {
        "plain_loop_steps_per_s": _plain_loop_rate(cfg, config, max_steps, seconds)
    }
    per_round: list[dict[str, Any]] = []
    with ray_session() as session:
        cpus = session.cpus
        if cpus < 2:
            raise ValueError(f"bench train needs 2 CPUs in Ray for 2 rollout actors, has {cpus}")
        frags = _collection_rates(out, cfg, config, max_steps, fragment, seconds)
        for _ in range(rounds):
            r: dict[str, Any] = {}
            _learner_rates(r, cfg, cpus, frags, group, seconds)
            _training_rates(r, config, fragment, max_steps, group, seconds, precision)
            # Training makes one update per env step, so these are the shares of the
            # learner's own rate that the actors, the driver and Ray leave it end to end.
            r["train_1_seed_to_learner"] = (
                r["train_1_seed_env_steps_per_s"] / r["learner_updates_per_s"]
            )
            r[f"train_group{group}_to_learner"] = (
                r[f"train_group{group}_seed_env_steps_per_s"]
                / r[f"group{group}_learner_seed_updates_per_s"]
            )
            # The same ratios per core the learner had: over the share of the cores it used
            # alone that it used in training (the rest went to actors, driver and Ray).
            pairs = (("train_1_seed", "learner"), (f"train_group{group}", f"group{group}_learner"))
            for run, alone in pairs:
                had = r.get(f"{run}_cores_learner")
                if had and r[f"{alone}_cores"] > 0:
                    r[f"{run}_to_learner_per_core"] = r[f"{run}_to_learner"] / (
                        had / r[f"{alone}_cores"]
                    )
            per_round.append(r)
    out["precision"] = per_round[0]["precision"]
    for key, value in per_round[0].items():
        if isinstance(value, float) and all(key in r for r in per_round):
            out[key] = float(np.median([r[key] for r in per_round]))
    out["rounds"] = per_round
    out["speedup_group_to_1_seed"] = (
        out[f"train_group{group}_seed_env_steps_per_s"] / out["train_1_seed_env_steps_per_s"]
    )
    out["cpus"] = float(cpus)
    return out


def _plain_loop_rate(cfg: AgentConfig, config: str, max_steps: int, seconds: float) -> float:
    """Env steps/s of one env and its agent stepped in this process (no Ray)."""
    import torch

    from actors.rollout import RolloutActor

    threads = torch.get_num_threads()
    local = RolloutActor(cfg, config, seed=0, index=0, max_steps=max_steps)  # 1 torch thread
    env, agent = local.env, local.agent
    state = {"obs": env.reset(seed=0)[0]}

    def plain_step() -> None:
        action, _ = agent.act(state["obs"], deterministic=False)
        obs, _, terminated, truncated, _ = env.step(action)
        state["obs"] = env.reset()[0] if terminated or truncated else obs

    rate = rate_of(plain_step, seconds, 1)
    torch.set_num_threads(threads)
    return rate


def _collection_rates(
    out: dict[str, float],
    cfg: AgentConfig,
    config: str,
    max_steps: int,
    fragment: int,
    seconds: float,
) -> list[Any]:
    """Env steps/s of 1 and 2 rollout actors into `out`; returns references to some of the
    fragments (to fill the learners' replays)."""
    import ray

    from actors.rollout import remote_rollout_actor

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
    return frags


def _learner_rates(
    out: dict[str, float],
    cfg: AgentConfig,
    cpus: int,
    frags: list[Any],
    group: int,
    seconds: float,
) -> None:
    """Updates/s of one learner, and seed-updates/s of a group learner (training and
    pre-training), on replays filled with `frags`, into `out`."""
    import ray

    from actors.agents import maze_agent_config
    from learner.actor import remote_learner_actor
    from training.config import TrainConfig
    from training.driver import TRAIN_CHUNK
    from training.trainer import learner_threads

    threads = learner_threads(TrainConfig(), cpus)  # as in training
    learner = remote_learner_actor(num_cpus=1).remote([cfg.to_dict()], "cpu", threads)
    out["precision"] = ray.get(learner.precision.remote())
    ray.get([learner.add_fragment.remote(0, f) for f in frags])
    before, t0 = cpu_snapshot(), time.perf_counter()
    out["learner_updates_per_s"] = rate_of(
        lambda: ray.get(learner.train.remote(TRAIN_CHUNK)), seconds, TRAIN_CHUNK
    )
    out["learner_cores"] = _learner_cores(before, t0)
    ray.kill(learner)
    configs = [maze_agent_config(seed=s, precision=cfg.precision).to_dict() for s in range(group)]
    threads = learner_threads(TrainConfig(), cpus)
    glearner = remote_learner_actor(num_cpus=1).remote(configs, None, threads)
    ray.get([glearner.add_fragment.remote(i, f) for f in frags for i in range(group)])
    before, t0 = cpu_snapshot(), time.perf_counter()
    out[f"group{group}_learner_seed_updates_per_s"] = rate_of(
        lambda: ray.get(glearner.train.remote(TRAIN_CHUNK)), seconds, TRAIN_CHUNK * group
    )
    out[f"group{group}_learner_cores"] = _learner_cores(before, t0)
    risk = {k: np.concatenate([ray.get(f)["risk"][k] for f in frags]) for k in
            ("obs", "action", "cost", "next_obs", "done")}  # fmt: skip
    risk["cost"][::20] = 1.0  # some violations, as offline data has
    out[f"group{group}_pretrain_seed_updates_per_s"] = rate_of(
        lambda: ray.get(glearner.pretrain.remote(risk, TRAIN_CHUNK)), seconds,
        TRAIN_CHUNK * group,
    )  # fmt: skip
    ray.kill(glearner)


def _learner_cores(before: dict[int, ProcessTime], t0: float) -> float:
    """Cores the learner actor used since the snapshot `before`, taken at `t0`."""
    return cores_by_role(before, cpu_snapshot(), time.perf_counter() - t0)["learner"]


def _training_rates(
    out: dict[str, Any],
    config: str,
    fragment: int,
    max_steps: int,
    group: int,
    seconds: float,
    precision: str,
) -> None:
    """The rates of real `train` and `train_group` runs into `out`, each run long enough for
    several train chunks at the learner rates already in `out`."""
    from training.config import TrainConfig
    from training.driver import TRAIN_CHUNK
    from training.trainer import train, train_group

    warmup = 200
    # Enough updates past the warm-up for several chunks, whatever `seconds` is.
    least = max(fragment, 6 * TRAIN_CHUNK)
    with tempfile.TemporaryDirectory() as tmp:
        base = TrainConfig(
            config=config, warmup=warmup, random_warmup=warmup, fragment=fragment,
            pretrain_data="none", progress=False, rerun="none", max_steps=max_steps,
            precision=precision,
        )  # fmt: skip
        steps = warmup + max(least, int(seconds * out["learner_updates_per_s"]))
        TimedDriver.reset()
        one = train(
            base.replace(env_steps=steps, out=str(Path(tmp) / "one")), driver_cls=TimedDriver
        )
        record_rate(out, "train_1_seed", "env_steps_per_s", one.wall_s, one.new_env_steps)
        steps = warmup + max(
            least, int(seconds * out[f"group{group}_learner_seed_updates_per_s"] / group)
        )
        # The group as training runs it (its learner on every CPU), then with its learner
        # on one thread, as it ran before: what the threads give, side by side.
        for key, threads in (("", 0), ("_1_thread", 1)):
            TimedDriver.reset()
            results = train_group(
                [base.replace(seed=s, env_steps=steps, learner_threads=threads,
                              out=str(Path(tmp) / f"g{key}{s}"))
                 for s in range(group)],
                driver_cls=TimedDriver,
            )  # fmt: skip
            steps_done = sum(r.new_env_steps for r in results)
            run = f"train_group{group}{key}"
            record_rate(out, run, "seed_env_steps_per_s", results[0].wall_s, steps_done)


def record_rate(out: dict[str, float], key: str, unit: str, wall: float, steps: int) -> None:
    """The figures of the run just timed (`TimedDriver.runs`) under `key`: the steady rate as
    `<key>_<unit>`, the overall one (every second of the run) as `<key>_overall_<unit>`,
    start-up and final evaluation seconds."""
    steady = steady_rates(TimedDriver.runs, wall)
    out[f"{key}_{unit}"] = steady["steps_per_s"]
    out[f"{key}_learner_busy"] = steady["learner_busy"]
    out[f"{key}_overall_{unit}"] = steps / max(wall, 1e-9)
    out[f"{key}_startup_s"] = steady["startup_s"]
    out[f"{key}_final_eval_s"] = steady["eval_s"]
    window = TimedDriver.cpu_window
    # Only where the session's workers descend from this process (a local Ray): a driver
    # that joined a cluster sees none of them.
    tree_has_learner = len(window) == 2 and any(p.role == "learner" for p in window[1][1].values())
    if tree_has_learner and window[1][0] > window[0][0]:
        cores = cores_by_role(window[0][1], window[1][1], window[1][0] - window[0][0])
        for role in ROLES:
            out[f"{key}_cores_{role.replace(' ', '_')}"] = cores[role]


def print_bench_train(
    seconds: float,
    config: str = "agnostic",
    fragment: int = 50,
    group: int = 5,
    precision: str = "auto",
    rounds: int = 1,
) -> dict[str, Any]:
    """`bench_train`, printed: collection only, learner only and training end
    to end, for one seed and for a group of `group` seeds in one learner."""
    out = bench_train(
        seconds, config=config, fragment=fragment, group=group, precision=precision,
        rounds=rounds,
    )  # fmt: skip
    g = group
    print(
        f"bench train [{config}, fragment {fragment}, untrained policy, {out['cpus']:.0f} Ray "
        f"CPUs, {seconds:g} s each; learner in {out['precision']['precision']} (asked "
        f"{precision})" + (f"; medians of {rounds} rounds" if rounds > 1 else "") + "]"
    )
    rows = [
        ("collection only", "plain loop in this process", "plain_loop_steps_per_s", "env steps/s"),
        ("", "1 rollout actor", "collect_1_actor_steps_per_s", "env steps/s"),
        ("", "2 rollout actors", "collect_2_actors_steps_per_s", "env steps/s"),
        ("learner only", "1 seed", "learner_updates_per_s", "updates/s"),
        ("", f"{g} seeds in one learner", f"group{g}_learner_seed_updates_per_s",
         "seed-updates/s"),
        ("", f"{g} seeds, pre-training", f"group{g}_pretrain_seed_updates_per_s",
         "seed-updates/s"),
    ]  # fmt: skip
    for part, what, key, unit in rows:
        print(f"  {part:<16} {what:<28} {out[key]:>10,.1f} {unit}")
    # Training runs: (label, the run's key prefix as record_rate writes it, rate).
    runs = [
        ("1 seed", "train_1_seed", "env_steps_per_s", "env steps/s"),
        (f"{g} seeds in one learner", f"train_group{g}", "seed_env_steps_per_s",
         "seed-env-steps/s"),
        (f"{g} seeds, learner on 1 thread", f"train_group{g}_1_thread", "seed_env_steps_per_s",
         "seed-env-steps/s"),
    ]  # fmt: skip
    for i, (what, run, rate, unit) in enumerate(runs):
        print(
            f"  {'training' if i == 0 else '':<16} {what:<28} {out[f'{run}_{rate}']:>10,.1f} "
            f"{unit}   (overall {out[f'{run}_overall_{rate}']:,.1f}: "
            f"{out[f'{run}_startup_s']:.0f} s start-up, {out[f'{run}_final_eval_s']:.0f} s final "
            f"evaluation; learner busy {100 * out[f'{run}_learner_busy']:.0f} %)"
        )
        cores = {r: out.get(f"{run}_cores_{r.replace(' ', '_')}") for r in ROLES}
        if None not in cores.values():
            used = ", ".join(f"{r} {c:.2f}" for r, c in cores.items())
            print(f"{'':47}cores used: {used}; of {out['cpus']:.0f}")
    print(f"  group of {g} / 1 seed, training end to end: {out['speedup_group_to_1_seed']:.2f}x")
    print(
        f"  end to end over the learner alone: 1 seed {out['train_1_seed_to_learner']:.2f}, "
        f"{g} seeds {out[f'train_group{g}_to_learner']:.2f} (one update per env step)"
    )
    per_core = [
        out.get(f"{run}_to_learner_per_core") for run in ("train_1_seed", f"train_group{g}")
    ]
    if None not in per_core:
        print(
            f"    per core the learner had: 1 seed {per_core[0]:.2f}, {g} seeds {per_core[1]:.2f} "
            f"(cores it used alone: {out['learner_cores']:.2f} and "
            f"{out[f'group{g}_learner_cores']:.2f}; in training: see cores used)"
        )
    if rounds > 1:
        for name, key in (("1 seed", "train_1_seed_to_learner"),
                          (f"{g} seeds", f"train_group{g}_to_learner")):  # fmt: skip
            each = ", ".join(f"{r[key]:.2f}" for r in out["rounds"])
            print(f"    {name}, round by round: {each}")
    print(
        "  (training rates: steady, from the first train chunk to the last; learner busy: "
        "the share of that time it spent in its chunks; cores used: CPU seconds per second of "
        "that time, by role, from /proc)"
    )
    return out

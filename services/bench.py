"""``passive-rl bench``: throughput benchmarks, measured side by side in one run."""

from __future__ import annotations

import argparse
import time

import numpy as np


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (sim, learner, train)")
    p.add_argument("what", choices=["sim", "learner", "train"], help="what to measure")
    p.add_argument("--seconds", type=float, default=5.0, help="time per measurement")
    p.add_argument(
        "--config",
        default="agnostic",
        help="train: experiment config of the envs (default: agnostic)",
    )
    p.add_argument(
        "--fragment",
        type=int,
        default=50,
        help="train: env steps per collect request (default: 50)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.seconds <= 0:
        raise ValueError(f"--seconds={args.seconds} must be > 0")
    if args.what == "train":
        if args.fragment < 1:
            raise ValueError(f"--fragment={args.fragment} must be >= 1")
        from maze.config import ExperimentConfig

        config = ExperimentConfig.parse(args.config).name
        bench_train(args.seconds, config=config, fragment=args.fragment)
    elif args.what == "sim":
        from maze.native import load_kernel

        bench_sim(args.seconds, native=False)
        if load_kernel() is not None:
            bench_sim(args.seconds, native=True)
    else:
        bench_learner_cli(args.seconds)
    return 0


def _rate(fn, seconds: float, batch: int) -> float:
    """Calls of ``fn`` (each doing ``batch`` units) per second, over about ``seconds``."""
    fn()  # warm up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += batch
    return n / (time.perf_counter() - t0)


def bench_sim(seconds: float, native: bool | None = None) -> dict[str, float]:
    import mujoco

    from maze.env import PassiveMazeEnv
    from maze.scripted import WallFollower

    env = PassiveMazeEnv("eb6-ef5", tank_mode="filter", max_steps=10**9, native_loop=native)
    m, d = env.model, env.data
    policy = WallFollower(env.layout)
    chunk = 100

    def reset():
        env.reset(seed=0)

    def bare():
        mujoco.mj_step(m, d, nstep=chunk)

    action = np.array([0.01, 0.0, 500.0, 500.0])
    gains_cmd = None

    def full():
        nonlocal gains_cmd
        env._run_ticks(gains_cmd, chunk)

    state = {"obs": None, "k": 0}

    def env_step():
        if state["obs"] is None or state["k"] >= 60:
            state["obs"], _ = env.reset(seed=state["k"])
            state["k"] = 0
        state["obs"], *_ = env.step(policy(state["obs"]))
        state["k"] += 1

    reset()
    bare_rate = _rate(bare, seconds, chunk)
    reset()
    env.step(action)
    gains_cmd = env._gains
    full_rate = _rate(full, seconds, chunk)
    step_rate = _rate(env_step, seconds, 1)
    out = {
        "bare_mj_step_ticks_per_s": bare_rate,
        "controller_filter_ticks_per_s": full_rate,
        "ratio_full_to_bare": full_rate / bare_rate,
        "env_steps_per_s": step_rate,
        "ticks_per_step": env.ticks_per_step,
    }
    loop = "native kernel" if env._kernel is not None else "Python loop"
    print(f"bench sim [{loop}] (same compiled model, one process, {seconds:.0f} s each)")
    print(f"  bare mj_step                 {bare_rate:>10,.0f} ticks/s")
    print(f"  controller + filter + step   {full_rate:>10,.0f} ticks/s")
    print(f"  ratio full / bare            {full_rate / bare_rate:>10.2f}")
    print(f"  env steps (scripted policy)  {step_rate:>10,.1f} steps/s  "
          f"({env.ticks_per_step} ticks/step = {1 / (env.ticks_per_step * env.dt):.0f} Hz policy)")
    return out


def bench_learner_cli(seconds: float) -> None:
    import torch

    from learner.bench import bench_learner

    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for dev in devices:
        res = bench_learner(device=dev, seconds=seconds)
        print(f"bench learner [{dev}]: " + "  ".join(
            f"{k}={v:,.1f}" if isinstance(v, float) else f"{k}={v}" for k, v in res.items()))


def bench_train(seconds: float, config: str = "agnostic", fragment: int = 50) -> dict[str, float]:
    """The distributed training path, side by side in one run (untrained, fixed policy).

    * plain loop: one env stepped in this process with the same per-step policy inference
      (``agent.act`` + ``env.step``, reset at episode end), no Ray;
    * 1 and 2 rollout actors (`actors.rollout`): env steps/s of ARRIVED fragments, each actor
      with one outstanding ``collect(fragment)`` request (as ``passive-rl train``), learner not
      in the loop;
    * learner (`learner.actor` as a Ray actor): updates/s in chunks of train's TRAIN_CHUNK, on a
      replay filled with the collected fragments.
    """
    import ray

    from actors.rollout import RolloutActor, remote_rollout_actor
    from learner.actor import remote_learner_actor
    from services.agents import maze_agent_config
    from services.train import TRAIN_CHUNK, _init_ray

    cfg = maze_agent_config(seed=0)
    max_steps = 200

    # -- plain loop (same process, no Ray) -----------------------------------------------
    import torch

    threads = torch.get_num_threads()
    local = RolloutActor(cfg, config, seed=0, index=0, max_steps=max_steps)  # 1 torch thread
    env, agent = local.env, local.agent
    state = {"obs": env.reset(seed=0)[0]}

    def plain_step():
        action, _ = agent.act(state["obs"], deterministic=False)
        obs, _, terminated, truncated, _ = env.step(action)
        state["obs"] = env.reset()[0] if terminated or truncated else obs

    plain = _rate(plain_step, seconds, 1)
    torch.set_num_threads(threads)

    started = _init_ray()
    try:
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if cpus < 2:
            raise ValueError(f"bench train needs 2 CPUs in Ray for 2 rollout actors, has {cpus}")
        Rollout = remote_rollout_actor(num_cpus=1, max_restarts=0)

        actors = [  # built once; the 1-actor measurement uses the first, the other idles
            Rollout.remote(cfg.to_dict(), config, 0, i, "monitor", max_steps) for i in range(2)
        ]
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

        one, frags = collect_rate(1)
        two, _ = collect_rate(2)
        for a in actors:
            ray.kill(a)

        Learner = remote_learner_actor(num_cpus=1, num_gpus=0)
        learner = Learner.remote(cfg.to_dict(), "cpu", 1)
        ray.get([learner.add_fragment.remote(f) for f in frags])

        def train_chunk():
            ray.get(learner.train.remote(TRAIN_CHUNK))

        updates = _rate(train_chunk, seconds, TRAIN_CHUNK)
        ray.kill(learner)
    finally:
        if started:
            ray.shutdown()

    out = {
        "plain_loop_steps_per_s": plain,
        "actors1_steps_per_s": one,
        "actors2_steps_per_s": two,
        "learner_updates_per_s": updates,
        "ratio_actors2_to_actors1": two / one,
        "ratio_per_actor1_to_plain": one / plain,
        "ratio_per_actor2_to_plain": two / 2 / plain,
    }
    print(
        f"bench train [{config}, fragment {fragment}, untrained policy, {cpus} Ray CPUs, "
        f"{seconds:g} s each]"
    )
    for k, v in out.items():
        print(f"  {k:<28} {v:>10,.2f}")
    return out

"""``passive-rl bench``: throughput benchmarks, measured side by side in one run."""

from __future__ import annotations

import argparse
import time

import numpy as np


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (sim, learner)")
    p.add_argument("what", choices=["sim", "learner"], help="what to measure")
    p.add_argument("--seconds", type=float, default=5.0, help="time per measurement")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.seconds <= 0:
        raise ValueError(f"--seconds={args.seconds} must be > 0")
    if args.what == "sim":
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

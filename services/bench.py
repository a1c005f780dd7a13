"""``passive-rl bench``: throughput benchmarks, measured side by side in one run."""

from __future__ import annotations

import argparse
import time


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (sim, learner, train, deploy)")
    p.add_argument("what", choices=["sim", "learner", "train", "deploy"], help="what to measure")
    p.add_argument("--seconds", type=float, default=5.0, help="time per measurement")
    p.add_argument(
        "--config",
        default="agnostic",
        help="train: experiment config of the envs: agnostic, eb<B>, eb<B>-ef<F>, or the "
        "self-adaptive ad<B>, ad<B>-ef<F> (default: agnostic)",
    )
    p.add_argument(
        "--fragment",
        type=int,
        default=50,
        help="train: env steps per collect request (default: 50)",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=60.0,
        help="deploy: seconds of real-time control (default: 60)",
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
        bench_sim(args.seconds)
    elif args.what == "deploy":
        from deploy.bench import bench_deploy, print_bench_deploy

        print_bench_deploy(bench_deploy(args.duration))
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


def _best_of(fns: dict[str, tuple], seconds: float, rounds: int = 5) -> dict[str, float]:
    """Best rate of each function over interleaved rounds: on a shared machine the least
    disturbed round is the closest to the true cost, and interleaving exposes every variant to
    the same load."""
    best = dict.fromkeys(fns, 0.0)
    for _ in range(rounds):
        for name, (fn, batch) in fns.items():
            best[name] = max(best[name], _rate(fn, seconds / rounds, batch))
    return best


def bench_sim(seconds: float) -> dict[str, float]:
    """Bare ``mj_step``, the Python tick loop and the native tick loop (if it builds) on the
    same compiled model, plus env steps/s with the scripted policy."""
    import mujoco

    from maze.env import PassiveMazeEnv
    from maze.native import load_kernel
    from maze.scripted import WallFollower

    loops = {"python": False} | ({"native": True} if load_kernel() is not None else {})
    # Nothing enforced, so no tick loop ends early; the layer still filters every tick.
    cfg = {"name": "eb6-ef5 (not enforced)", "e_up": 6.0, "edot_low": -0.5, "enforce": []}

    def make(native: bool) -> PassiveMazeEnv:
        return PassiveMazeEnv(cfg, tank_mode="filter", max_steps=10**9, native_loop=native)

    tick_envs = {k: make(v) for k, v in loops.items()}
    step_envs = {k: make(v) for k, v in loops.items()}
    ref = tick_envs["python"]
    m = ref.model
    chunk = 100
    for env in tick_envs.values():
        env.reset(seed=0)
        env.set_setpoint(env.data.site_xpos[env.scene.tip_site])  # hold still on the setpoint
    bare_data = mujoco.MjData(m)
    bare_data.qpos[:] = ref.data.qpos
    mujoco.mj_forward(m, bare_data)

    def loop(env):
        env.hold()  # the reset gains stay commanded on every chunk
        return lambda: env.run_ticks(chunk)

    def stepper(env):
        policy = WallFollower(env.layout)
        state = {"obs": None, "k": 0}

        def step():
            if state["obs"] is None or state["k"] >= 60:
                state["obs"], _ = env.reset(seed=state["k"])
                state["k"] = 0
            state["obs"], *_ = env.step(policy(state["obs"]))
            state["k"] += 1

        return step

    fns = {"bare": (lambda: mujoco.mj_step(m, bare_data, nstep=chunk), chunk)}
    for name in loops:
        fns[f"{name}_ticks"] = (loop(tick_envs[name]), chunk)
        fns[f"{name}_steps"] = (stepper(step_envs[name]), 1)
    best = _best_of(fns, seconds)
    print(
        f"bench sim (same compiled model, one process; best of 5 interleaved rounds, "
        f"{seconds:.0f} s per variant; {ref.ticks_per_step} ticks/step = "
        f"{1 / (ref.ticks_per_step * ref.dt):.0f} Hz policy)"
    )
    print(f"  bare mj_step                          {best['bare']:>10,.0f} ticks/s")
    out = {"bare_mj_step_ticks_per_s": best["bare"]}
    for name in loops:
        ticks, steps = best[f"{name}_ticks"], best[f"{name}_steps"]
        print(
            f"  {name:<6} loop: controller+filter+step  {ticks:>10,.0f} ticks/s   "
            f"ratio to bare {ticks / best['bare']:.2f}   env {steps:,.0f} steps/s"
        )
        out[f"{name}_ticks_per_s"] = ticks
        out[f"{name}_ratio_to_bare"] = ticks / best["bare"]
        out[f"{name}_env_steps_per_s"] = steps
    return out


def bench_learner_cli(seconds: float) -> dict[str, dict]:
    """The learner against its matmul-bound limit, one agent and groups of 5 and 10 seeds, on
    CPU and (when present) CUDA; then offline collection per actor."""
    import torch

    from learner import memory
    from learner.bench import bench_learner, bench_multi_learner, freed_memory_page_faults
    from offline_data.collect import WorkerStream

    out: dict[str, dict] = {}
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for dev in devices:
        res = bench_learner(device=dev, seconds=seconds)
        out[f"{dev}/single"] = res
        print(
            f"bench learner [{dev}: {res['device_name']}, torch {res['torch_version']}, "
            f"{res['torch_threads']} threads, batch {res['batch_size']}, "
            f"hidden {res['hidden']}; best of interleaved rounds]"
        )
        print(
            f"  matmul-bound limit      {res['limit_updates_per_s']:>8,.1f} updates/s   "
            f"({res['matmul_gflop_per_update']:.2f} GFLOP/update at "
            f"{res['matmul_gflop_per_s']:,.0f} GFLOP/s)"
        )
        print(
            f"  single agent            {res['best_updates_per_s']:>8,.1f} updates/s   "
            f"ratio {res['ratio_to_limit']:.2f}   (overall {res['updates_per_s']:,.1f}/s, "
            f"ratio {res['ratio_to_limit_overall']:.2f}; sampling "
            f"{res['sample_ms_per_update']:.3f} ms/update)"
        )
        print(_gemm_line(res))
        for seeds in (5, 10):
            m = bench_multi_learner(seeds=seeds, device=dev, seconds=seconds)
            out[f"{dev}/seeds{seeds}"] = m
            print(
                f"  {seeds:>2} seeds at once       {m['best_seed_updates_per_s']:>8,.1f} "
                f"seed-updates/s   ratio {m['ratio_to_limit']:.2f}   (overall "
                f"{m['seed_updates_per_s']:,.1f}/s, ratio {m['ratio_to_limit_overall']:.2f}; "
                f"limit this run {m['limit_updates_per_s']:,.1f}/s)"
            )
            print(_gemm_line(m))
    pf = freed_memory_page_faults()
    print(
        f"bench freed-memory setting: {pf['faults_per_round_on']:,.0f} page faults per round of "
        f"four {pf['tensor_pages']}-page tensors with it, {pf['faults_per_round_off']:,.0f} "
        f"with glibc's defaults ({memory.SWITCH}=0)"
    )
    out["cpu/freed_memory"] = pf
    # Offline collection per actor: one collector's stream, in this process (what each Ray
    # collector actor runs).
    stream = WorkerStream(0, seed=0)
    rate = _rate(lambda: stream.collect(50), seconds, 50)
    print(f"bench offline collection: {rate:,.1f} transitions/s per actor (behaviour policy)")
    return out


def _gemm_line(res: dict) -> str:
    """The matrix products' share of an update and their speed there against alone."""
    return (
        f"{'':28}matrix products {res['gemm_share']:.0%} of the update, at "
        f"{res['gemm_efficiency']:.2f} of their speed alone"
    )


def bench_train(seconds: float, config: str = "agnostic", fragment: int = 50) -> dict[str, float]:
    """`training.bench.bench_train`, printed: collection only, learner only and training end
    to end, for one seed and for a group of 5 seeds in one learner."""
    from training.bench import bench_train as measure

    out = measure(seconds, config=config, fragment=fragment)
    print(
        f"bench train [{config}, fragment {fragment}, untrained policy, {out['cpus']:.0f} Ray "
        f"CPUs, {seconds:g} s each]"
    )
    rows = [
        ("collection only", "plain loop in this process", "plain_loop_steps_per_s", "env steps/s"),
        ("", "1 rollout actor", "collect_1_actor_steps_per_s", "env steps/s"),
        ("", "2 rollout actors", "collect_2_actors_steps_per_s", "env steps/s"),
        ("learner only", "1 seed", "learner_updates_per_s", "updates/s"),
        ("", "5 seeds in one learner", "group5_learner_seed_updates_per_s", "seed-updates/s"),
        ("", "5 seeds, pre-training", "group5_pretrain_seed_updates_per_s", "seed-updates/s"),
    ]  # fmt: skip
    for part, what, key, unit in rows:
        print(f"  {part:<16} {what:<28} {out[key]:>10,.1f} {unit}")
    # Training runs: (label, the run's key prefix as training.bench._put writes it, rate).
    runs = [
        ("1 seed", "train_1_seed", "env_steps_per_s", "env steps/s"),
        ("5 seeds in one learner", "train_group5", "seed_env_steps_per_s", "seed-env-steps/s"),
        ("5 seeds, learner on 1 thread", "train_group5_1_thread", "seed_env_steps_per_s",
         "seed-env-steps/s"),
    ]  # fmt: skip
    for i, (what, run, rate, unit) in enumerate(runs):
        print(
            f"  {'training' if i == 0 else '':<16} {what:<28} {out[f'{run}_{rate}']:>10,.1f} "
            f"{unit}   (overall {out[f'{run}_overall_{rate}']:,.1f}: "
            f"{out[f'{run}_startup_s']:.0f} s start-up, {out[f'{run}_final_eval_s']:.0f} s final "
            "evaluation)"
        )
    print(f"  group of 5 / 1 seed, training end to end: {out['speedup_group_to_1_seed']:.2f}x")
    print("  (training rates: steady, from the first train chunk to the last)")
    return out

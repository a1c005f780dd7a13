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
        help="train: experiment config of the envs (default: agnostic)",
    )
    p.add_argument(
        "--fragment",
        type=int,
        default=50,
        help="train: env steps per collect request (default: 50)",
    )
    p.add_argument(
        "--duration", type=float, default=60.0,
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
        from services.bench_deploy import bench_deploy, print_bench_deploy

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
    print(f"bench sim (same compiled model, one process; best of 5 interleaved rounds, "
          f"{seconds:.0f} s per variant; {ref.ticks_per_step} ticks/step = "
          f"{1 / (ref.ticks_per_step * ref.dt):.0f} Hz policy)")
    print(f"  bare mj_step                          {best['bare']:>10,.0f} ticks/s")
    out = {"bare_mj_step_ticks_per_s": best["bare"]}
    for name in loops:
        ticks, steps = best[f"{name}_ticks"], best[f"{name}_steps"]
        print(f"  {name:<6} loop: controller+filter+step  {ticks:>10,.0f} ticks/s   "
              f"ratio to bare {ticks / best['bare']:.2f}   env {steps:,.0f} steps/s")
        out[f"{name}_ticks_per_s"] = ticks
        out[f"{name}_ratio_to_bare"] = ticks / best["bare"]
        out[f"{name}_env_steps_per_s"] = steps
    return out


def bench_learner_cli(seconds: float) -> None:
    import torch

    from learner.bench import bench_learner
    from offline_data.collect import WorkerStream

    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for dev in devices:
        res = bench_learner(device=dev, seconds=seconds)
        print(f"bench learner [{dev}]: " + "  ".join(
            f"{k}={v:,.1f}" if isinstance(v, float) else f"{k}={v}" for k, v in res.items()))
    # Offline collection per actor: one collector's stream, in this process (what each Ray
    # collector actor runs).
    stream = WorkerStream(0, seed=0)
    rate = _rate(lambda: stream.collect(50), seconds, 50)
    print(f"bench offline collection: {rate:,.1f} transitions/s per actor (behaviour policy)")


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

    from actors.agents import maze_agent_config
    from actors.rollout import RolloutActor, remote_rollout_actor
    from learner.actor import remote_learner_actor
    from training import ray_session
    from training.driver import TRAIN_CHUNK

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

    with ray_session() as session:
        cpus = session.cpus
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
